"""Splitting a grasp database across processes (JAX's multi-process runtime)."""

from __future__ import annotations

import dataclasses
import os

import jax

#: how the score command decides whether to start ``jax.distributed``
DISTRIBUTED_MODES = ("auto", "on", "off")
#: the variables of a SLURM step that ``jax.distributed.initialize`` reads by itself
_SLURM = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID",
          "SLURM_LOCALID")
#: the variable of an Open MPI launch (mpirun) that ``jax.distributed.initialize`` detects
_OMPI = "OMPI_MCA_orte_hnp_uri"
#: a barrier waits for the slowest process's part; a dead process is noticed by the
#: runtime's heartbeats long before this
BARRIER_TIMEOUT_S = 7 * 24 * 3600


def process_shard(n: int, process_index: int | None = None, process_count: int | None = None):
    """Return the ``slice`` of n items that this process scores.

    Contiguous, balanced blocks (the first ``n % count`` processes get one more item), in
    process order, so concatenating every process's results in process order gives the
    results of one process scoring everything. Defaults to ``jax.process_index()`` and
    ``jax.process_count()``, i.e. to the processes of ``jax.distributed.initialize``.

    Example:
      >>> import jaxgrasp
      >>> jaxgrasp.process_shard(10, 1, 3)
      slice(4, 7, None)
    """
    if int(n) != n or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    count = jax.process_count() if process_count is None else int(process_count)
    index = jax.process_index() if process_index is None else int(process_index)
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"process_index: expected 0 <= index < count, got {index}, {count}")
    base, extra = divmod(int(n), count)
    start = index * base + min(index, extra)
    return slice(start, start + base + (1 if index < extra else 0))


@dataclasses.dataclass(frozen=True)
class Launch:
    """How one process of a command joins the multi-process runtime.

    ``distributed`` False: a plain single-process run. Otherwise the arguments of
    ``jax.distributed.initialize``; a None is detected by JAX from the cluster's
    environment (SLURM, Open MPI, ...).
    """

    distributed: bool
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None


def cluster_tasks(environ=None) -> int | None:
    """The number of tasks of the SLURM step or Open MPI launch this process runs in, or
    None outside one (the environments ``jax.distributed.initialize()`` detects)."""
    environ = os.environ if environ is None else environ
    try:
        if all(v in environ for v in _SLURM):
            return int(environ["SLURM_NTASKS"])
        if _OMPI in environ:
            return int(environ.get("OMPI_COMM_WORLD_SIZE", "1"))
    except ValueError:
        return None
    return None


def _parse_count(text, option, minimum):
    if text is None:
        return None
    try:
        value = int(str(text), 10)
    except ValueError:
        value = None
    if value is None or value < minimum:
        kind = "a positive" if minimum > 0 else "a non-negative"
        raise ValueError(f"{option}: expected {kind} integer, got {text!r}")
    return value


def _parse_coordinator(text):
    if text is None:
        return None
    host, sep, port = str(text).rpartition(":")
    if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
        raise ValueError(f"--coordinator: expected HOST:PORT (e.g. node001:12345), got {text!r}")
    return f"{host}:{int(port)}"


def launch_options(mode="auto", coordinator=None, num_processes=None, process_id=None,
                   environ=None) -> Launch:
    """Check the options of a multi-process run; starts nothing.

    Args:
      mode: "auto" (the runtime starts when ``--coordinator`` / ``--num-processes`` /
        ``--process-id`` are given or the process is one of several tasks of a SLURM step or
        an Open MPI launch), "on" (always; JAX detects what is not given) or "off".
      coordinator: "HOST:PORT" of process 0's coordination service.
      num_processes, process_id: integers (or their text, as typed).
      environ: the environment to detect a cluster in (default ``os.environ``).

    Returns:
      A :class:`Launch`; one process in all gives a plain run.

    Raises:
      ValueError naming the option, for a malformed value or a contradiction.
    """
    if mode not in DISTRIBUTED_MODES:
        raise ValueError(f"--distributed: expected one of {DISTRIBUTED_MODES}, got {mode!r}")
    address = _parse_coordinator(coordinator)
    count = _parse_count(num_processes, "--num-processes", 1)
    index = _parse_count(process_id, "--process-id", 0)
    if count is not None and index is not None and index >= count:
        raise ValueError(f"--process-id: expected an integer in [0, {count - 1}] for "
                         f"--num-processes {count}, got {index}")
    given = {"--coordinator": address, "--num-processes": count, "--process-id": index}
    named = [k for k, v in given.items() if v is not None]
    if mode == "off":
        if named:
            raise ValueError(f"--distributed off: contradicts {', '.join(named)}")
        return Launch(False)
    tasks = cluster_tasks(environ)
    if mode == "auto" and named and len(named) < 3 and tasks is None:
        missing = [k for k, v in given.items() if v is None]
        raise ValueError(f"{', '.join(missing)}: missing (give --coordinator, --num-processes "
                         "and --process-id together, or run under srun / mpirun, whose "
                         "environment supplies them)")
    if count == 1 or (mode == "auto" and not named and (tasks or 1) <= 1):
        return Launch(False)
    return Launch(True, address, count, index)


def initialize(launch: Launch) -> None:
    """Start this process's part of ``jax.distributed`` (before anything else uses JAX)."""
    try:
        jax.distributed.initialize(coordinator_address=launch.coordinator,
                                   num_processes=launch.num_processes,
                                   process_id=launch.process_id)
    except ValueError as err:  # nothing given and no cluster detected
        raise ValueError(f"--distributed: cannot start jax.distributed ({err}); pass "
                         "--coordinator, --num-processes and --process-id") from err


def barrier(name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process of ``jax.distributed`` has called ``barrier(name)``.

    The coordination service's barrier: no device computation, so nothing is compiled and
    no cross-process collectives are needed (CPU processes have none by default). Does
    nothing in a single process.
    """
    from jax._src import distributed

    client = distributed.global_state.client
    if client is not None and jax.process_count() > 1:
        client.wait_at_barrier(name, int(timeout_s * 1000))


def shutdown() -> None:
    """Leave ``jax.distributed`` (waits for the other processes to leave too)."""
    jax.distributed.shutdown()
