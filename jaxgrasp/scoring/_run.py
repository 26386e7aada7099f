"""Scoring a database chunk by chunk into a results file, resumably."""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import sys
import time

import numpy as np

from jaxgrasp._checks import check_h, check_method, n_devices
from jaxgrasp._params import DEFAULTS, check_param_rules
from jaxgrasp.scoring._files import (
    MEASURE_METHODS, OTHER_METHODS, OutputExistsError, ResumeError, ScoreInterrupted,
    checkpoint_of, create, has_counts,
    has_states, is_table, output_path, part_attr, run_key, write_csv, write_parquet,
)
from jaxgrasp.scoring._stop import ctrl_c, in_background

#: a database of fewer grasps than a chunk is scored in one chunk of the power of two at or
#: above its size (at least this many grasps): the padding rows are computed like the real
#: ones, so a full chunk for 3 grasps cost a full chunk's search on every run, and a few
#: size classes keep the programs of small databases few (each compiled and stored once)
SMALL_CHUNK = 8
#: chunks a run must score for a steady rate: the first one compiles, and one later chunk
#: is too little to call a rate steady
STEADY_MIN_CHUNKS = 3


def chunk_for(chunk: int, n: int) -> int:
    """The grasps per chunk of a run over ``n`` grasps asked for ``chunk``: ``chunk``, or
    for fewer grasps the power of two at or above ``n`` (at least :data:`SMALL_CHUNK`, at
    most ``chunk``). Each grasp's result is its own, whatever the chunk, to the last bits
    (the programs of other batch sizes round differently)."""
    if n >= chunk:
        return chunk
    return min(chunk, max(SMALL_CHUNK, 1 << max(n - 1, 0).bit_length()))


@dataclasses.dataclass(frozen=True)
class _Job:
    """A database and the options that fix every result of scoring it."""

    db_path: str
    data: object  # jaxgrasp.db.GraspDB
    method: str
    h: int
    convention: str
    chunk: int  # chunk_for of the chunk asked for
    defaults: dict
    lam: bool

    @property
    def n(self) -> int:
        return self.data.n

    @property
    def nc(self) -> int:
        return self.data.nc

    @property
    def n_chunks(self) -> int:
        return -(-self.n // self.chunk)

    @property
    def key(self) -> str:
        return run_key(self.db_path, self.n, self.nc, self.method, self.h, self.convention,
                        self.chunk, self.defaults, self.lam)

    @property
    def label(self) -> str:
        """The measure in words, as the demo names it."""
        if self.method == "pcr":
            return "PCR"
        if self.method in MEASURE_METHODS:
            return self.method
        return f"PGR {self.method}" + (f" (h={self.h})" if self.method == "h2" else "")


def checked_defaults(params) -> dict:
    """mu / fmin / fmax / k of the run (``params`` over :data:`DEFAULTS`), checked."""
    defaults = {**DEFAULTS, **(params or {})}
    unknown = sorted(set(defaults) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"params: expected names from {tuple(DEFAULTS)}, got {unknown[0]!r}")
    check_param_rules(defaults)
    return defaults


def job_of(db_path, method, h, convention, chunk, params, lam) -> _Job:
    """Read the database and check what depends on it (the method's contact limit, h, the
    stored per-grasp parameters)."""
    from jaxgrasp import db as dbmod

    defaults = checked_defaults(params)
    data = dbmod.read(db_path)
    # no allow_large here: its message offers only the heuristics
    check_method(method, data.nc, allow_large=None, others=OTHER_METHODS)
    if method == "h2":
        check_h(h, data.nc)
    stored = data.params()
    if stored:
        # per-grasp values of the database, where it has them: row by row
        per = {k: np.broadcast_to(stored.get(k, defaults[k]), (data.n,)) for k in defaults}
        check_param_rules(per, index="row", label=lambda name: (
            f"{db_path}: dataset {name!r}" if name in stored else
            f"{db_path}: {name} (not stored: {defaults[name]:g} for every row)"))
    return _Job(str(db_path), data, method, h, convention, chunk_for(int(chunk), data.n),
                defaults, bool(lam))


def open_results(path, job, resume, rows, part=None):
    """Check a results file of ``job`` to resume, or create it for database rows ``rows``."""
    import h5py

    if path.exists() and resume:
        with h5py.File(path, "r") as f:
            if f.attrs.get("run") != job.key or part_attr(f) != part:
                raise ResumeError(f"out: {path} was written by another run (other database, "
                                  "options or number of processes)")
    else:
        object_id = job.data.object_id
        create(path, job.key, rows.stop - rows.start, job.nc,
                -(-(rows.stop - rows.start) // job.chunk), job.lam,
                None if object_id is None else object_id[rows], part)


@dataclasses.dataclass(frozen=True)
class _Inputs:
    """One chunk's grasps, read from the database and padded to ``job.chunk`` rows."""

    index: int
    lo: int  # the results file's rows lo .. hi - 1
    hi: int
    grasps: object  # Grasp, batch (job.chunk,)
    params: object  # QualityParams, (job.chunk, 1) leaves
    mask: np.ndarray  # (job.chunk, nc) the real contacts


@dataclasses.dataclass(frozen=True)
class _Chunk:
    """One chunk scored, its results on the host."""

    index: int
    lo: int
    hi: int
    result: object  # QualityResult of numpy arrays: job.chunk rows, the padding last
    mask: np.ndarray  # (job.chunk, nc)
    seconds: float  # since the previous chunk's results (the first: since the start)


def _chunk_inputs(job, start, n, c) -> _Inputs:
    """Chunk ``c`` of a results file of ``n`` rows, the database rows ``start + ...``."""
    import jax.numpy as jnp

    import jaxgrasp

    chunk, data = job.chunk, job.data
    lo, hi = c * chunk, min(n, (c + 1) * chunk)
    # padded with copies of the last row: one compiled program for every chunk
    rows = start + np.arange(lo, lo + chunk).clip(max=hi - 1)
    stored = data.params(rows)
    params = jaxgrasp.QualityParams(**{
        k: jnp.asarray(np.broadcast_to(stored.get(k, job.defaults[k]), (chunk,))[:, None],
                       jnp.float64) for k in DEFAULTS})
    return _Inputs(c, lo, hi, data.grasps(rows), params, data.mask[rows])


def _launch(job, x: _Inputs, devices):
    """Start scoring a chunk (JAX returns before the results are computed)."""
    import jax.numpy as jnp

    import jaxgrasp

    m = jnp.asarray(x.mask)
    if job.method in MEASURE_METHODS:
        return measure_result(job.method, x.grasps, np.asarray(x.params.mu)[:, 0], x.mask,
                              job.lam)
    if job.method == "pcr":
        return jaxgrasp.pcr(x.grasps, x.params, convention=job.convention, devices=devices,
                            contact_mask=m)
    return jaxgrasp.pgr(x.grasps, x.params, method=job.method, h=job.h,
                        convention=job.convention, devices=devices, contact_mask=m)


@dataclasses.dataclass(frozen=True)
class MeasureResult:
    """A chunk of a closed-form measure, in the fields a results file stores: the value, a
    status (CONVERGED: computed; INFEASIBLE: 0, no force closure or rank G < 6; NONFINITE: a
    non-finite input), no states, no counts, no forces (NaN)."""

    value: np.ndarray
    status: np.ndarray
    states: np.ndarray
    n_configurations: np.ndarray
    n_solved: np.ndarray
    lam: np.ndarray


def measure_result(method, grasps, mu, mask, lam: bool) -> MeasureResult:
    """``method`` of :data:`MEASURE_METHODS` over a chunk's grasps (``mu`` per grasp for
    the Ferrari-Canny epsilon, with its default 8 cone edges)."""
    from jaxgrasp import measures
    from jaxgrasp._result import Status

    if method == "fc_l1":
        value = np.asarray(measures.ferrari_canny(grasps, mu, norm="L1", contact_mask=mask),
                           float)
    elif method == "sigma_min_G":
        value = np.asarray(measures.sigma_min_G(grasps, contact_mask=mask), float)
    else:
        value = np.asarray(measures.isotropy_index(grasps, contact_mask=mask), float)
    finite = np.isfinite(value) & np.all(np.isfinite(np.asarray(grasps.points)), axis=(-2, -1))
    status = np.where(~finite, Status.NONFINITE,
                      np.where(value > 0, Status.CONVERGED, Status.INFEASIBLE)).astype(np.int32)
    n, nc = mask.shape
    zeros = np.zeros(n, np.int64)
    return MeasureResult(np.where(finite, value, np.nan), status, np.zeros((n, nc), np.int8),
                         zeros, zeros, np.full((n, 3 * nc), np.nan))


def _scored_chunks(job, start, n, todo, devices, stop):
    """Yield chunks ``todo`` scored, in order, each chunk's grasps read while the one before
    computes; once ``stop.requested``, the chunk being scored is the last. Each chunk's
    seconds run from the previous chunk's results to its own, so they add up to the run and
    each holds its own chunk's search."""
    import jax

    t = time.perf_counter()
    ready = _chunk_inputs(job, start, n, todo[0])
    for k in range(len(todo)):
        x, running = ready, _launch(job, ready, devices)
        more = k + 1 < len(todo) and not stop.requested
        ready = _chunk_inputs(job, start, n, todo[k + 1]) if more else None
        r = jax.device_get(running)
        now = time.perf_counter()
        yield _Chunk(x.index, x.lo, x.hi, r, x.mask, now - t)
        t = now
        if ready is None or stop.requested:
            return


def _commit(f, item: _Chunk, lam: bool) -> None:
    """Write a chunk's rows, then (flushed) its flag: a chunk counts once its flag is set."""
    r, lo, hi = item.result, item.lo, item.hi
    m = hi - lo
    status = r.status[:m]
    f["value"][lo:hi] = r.value[:m]
    f["status"][lo:hi] = status
    # 0: a padded contact, or a row without states
    f["states"][lo:hi] = np.where(item.mask[:m] & has_states(status)[:, None], r.states[:m], 0)
    counted = has_counts(status)
    f["n_configurations"][lo:hi] = np.where(counted, r.n_configurations[:m], 0)
    f["n_solved"][lo:hi] = np.where(counted, r.n_solved[:m], 0)
    if lam:
        f["lam"][lo:hi] = r.lam[:m]
    f["seconds"][item.index] = item.seconds
    f.flush()
    f["committed"][item.index] = True
    f.flush()


class _FirstChunk:
    """Says on stderr what the first chunk compiles (or reads from the compilation cache),
    and how long it took, as ``jaxgrasp demo`` does."""

    def __init__(self, job, show: bool):
        import jax

        from jaxgrasp._cache import count_compilations

        self._stack = contextlib.ExitStack()
        self.show = show
        if not show:
            return
        self._seen = self._stack.enter_context(count_compilations())
        cached = (bool(jax.config.jax_compilation_cache_dir)
                  and jax.config.jax_enable_compilation_cache)
        print(f"{job.label} for chunks of {job.chunk} grasps, nc {job.nc} "
              + ("(compiled on the first run only)" if cached else "(compiling)") + " ...",
              end="", file=sys.stderr, flush=True)

    def done(self, seconds: float) -> None:
        if not self.show:
            return
        self._stack.close()
        seen = self._seen
        print(f" {seconds:.1f} s ({seen.compiled} programs compiled"
              + (f", {seen.loaded} read from the compilation cache" if seen.loaded else "")
              + ")", file=sys.stderr, flush=True)
        self.show = False

    def close(self) -> None:
        if self.show:
            print(file=sys.stderr, flush=True)  # end the line of an unfinished first chunk
        self._stack.close()


def _run_in_order(f, job, todo, stop, *, start, devices, progress, desc) -> None:
    """Score chunks ``todo`` on a background thread and commit each here, in order, while
    the next one computes (the main thread only waits and writes, so Ctrl-C is answered at
    once)."""
    n = f["value"].shape[0]
    first = _FirstChunk(job, progress)
    bar = None
    try:
        chunks = in_background(_scored_chunks(job, start, n, todo, devices, stop))
        for k, item in enumerate(chunks):
            _commit(f, item, job.lam)
            if k == 0:
                first.done(item.seconds)
                bar = _progress_bar(f, job, desc) if progress else None
            elif bar is not None:
                bar.update(item.hi - item.lo)
    finally:
        first.close()
        if bar is not None:
            bar.close()


def _progress_bar(f, job, desc):
    """A bar of the file's rows from the committed ones on (its rate after the first chunk,
    which compiles)."""
    from tqdm import tqdm

    n = f["value"].shape[0]
    committed = np.flatnonzero(f["committed"][()])
    done = int(sum(min(job.chunk, n - c * job.chunk) for c in committed))
    return tqdm(total=n, initial=done, unit="grasp", dynamic_ncols=True, desc=desc)


@dataclasses.dataclass(frozen=True)
class _Scored:
    """What one call of :func:`score_chunks` did."""

    chunk_rows: np.ndarray  # (chunks committed by this call,) their rows, in order
    seconds: np.ndarray  # (chunks committed by this call,) their seconds, in order
    complete: bool
    status: np.ndarray  # (rows of the file,) -1 where not scored yet
    interrupted: bool = False  # stopped by Ctrl-C

    @property
    def chunks(self) -> int:
        return int(self.chunk_rows.shape[0])

    @property
    def rows(self) -> int:
        return int(self.chunk_rows.sum())


def score_chunks(path, job, *, start, devices, progress, desc) -> _Scored:
    """Score the uncommitted chunks of results file ``path``, whose rows are the database
    rows ``start, start + 1, ...`` in chunks of ``job.chunk`` (``start`` is a multiple of it
    unless the file has no rows, so the chunks are those of one process scoring everything).

    Ctrl-C (SIGINT): the first is answered at once, and the run stops once the chunk being
    scored is committed; a second stops at once (that chunk dropped). The file stays whole
    either way: its committed chunks are complete."""
    import h5py

    with h5py.File(path, "r+") as f:
        n = f["value"].shape[0]
        todo = [int(c) for c in np.flatnonzero(~f["committed"][()])]
        with ctrl_c() as stop:
            if todo:
                _run_in_order(f, job, todo, stop, start=start, devices=devices,
                              progress=progress, desc=desc)
        committed = f["committed"][()]
        scored = [c for c in todo if committed[c]]
        chunk_rows = np.array([min(job.chunk, n - c * job.chunk) for c in scored], np.int64)
        seconds = f["seconds"][()][scored]
        return _Scored(chunk_rows, seconds, bool(np.all(committed)), f["status"][()],
                       stop.requested)


def status_counts(status) -> dict:
    from jaxgrasp._result import Status

    status = np.asarray(status)
    return {Status(int(s)).name: int(np.sum(status == s)) for s in np.unique(status) if s >= 0}


def steady_rate(done: _Scored) -> tuple[float | None, str | None]:
    """Grasps per second of the chunks after this run's first (which compiles), from those
    chunks' own rows and seconds; or None and the reason."""
    if done.chunks < STEADY_MIN_CHUNKS:
        return None, (f"{done.chunks} chunk{'s' if done.chunks != 1 else ''} scored in this "
                      f"run; a steady rate needs {STEADY_MIN_CHUNKS} (the first one compiles)")
    seconds = float(done.seconds[1:].sum())
    if not seconds > 0:
        return None, "the chunks after the first took no measurable time"
    return float(done.chunk_rows[1:].sum()) / seconds, None


def summary_of(job, done: _Scored, seconds) -> dict:
    steady, why = steady_rate(done)
    return {"grasps": int(done.status.shape[0]), "scored_rows": int(np.sum(done.status >= 0)),
            "chunks_scored": done.chunks, "chunk": job.chunk, "complete": done.complete,
            "seconds": seconds,
            # None where undefined: the summary is strict JSON
            "grasps_per_s": done.rows / seconds if done.chunks else None,
            "steady_grasps_per_s": steady,
            **({"steady_grasps_per_s_missing": why} if why else {}),
            "status": status_counts(done.status)}


def check_output(out, method, chunk, *, resume: bool, overwrite: bool) -> pathlib.Path:
    """Check what of a run needs neither the database nor the devices, before anything
    starts: the method, the chunk, the path (suffix, folder), resume and overwrite not both,
    and that an existing ``out``, or the checkpoint of an unfinished run into a CSV /
    Parquet ``out``, comes with resume or overwrite."""
    if resume and overwrite:
        raise ValueError("resume, overwrite: expected at most one (resume continues an "
                         "earlier run, overwrite replaces its output)")
    out = output_path(out, method, chunk)
    if not (resume or overwrite):
        for path in dict.fromkeys((out, checkpoint_of(out))):
            if path.exists():
                raise OutputExistsError(path, out)
    return out


def score(db_path, out, *, method: str = "exact", h: int = 3, convention: str = "paper",
          chunk: int = 1024, resume: bool = False, overwrite: bool = False, params=None,
          devices=None, lam: bool = False, progress: bool = True) -> dict:
    """Score every grasp of a database; see the module doc for the output.

    Args:
      db_path: the database (:mod:`jaxgrasp.db` layout). out: ``.h5``, ``.csv`` or
        ``.parquet`` path, in an existing folder.
      method: "pcr", "exact", "h1" or "h2". h: attached contacts of H2.
      convention: "paper" or "syngrasp". chunk: grasps per chunk (one compiled program:
        the last chunk is padded with copies); a database of fewer grasps is one chunk of
        :func:`chunk_for` grasps. Each grasp's result is its own, to the last bits.
      resume: continue an interrupted run into ``out`` (same database and options): its
        HDF5 file, or the checkpoint ``<out>.ckpt.h5`` of a CSV / Parquet ``out``.
      overwrite: replace an existing ``out`` (and checkpoint). Not both.
      params: dict of mu / fmin / fmax / k defaults (per-grasp values of the database win).
      devices: local devices to use (default all). lam: also store the contact forces.
      progress: say what the first chunk compiles, then show a progress bar (grasps/s, ETA)
        on stderr.

    Returns:
      A summary dict: grasps, rows scored (all runs), chunks scored now, chunk, complete,
      seconds, grasps_per_s (this run, compilation included), steady_grasps_per_s (the
      chunks after this run's first; None with ``steady_grasps_per_s_missing`` saying why
      when fewer than :data:`STEADY_MIN_CHUNKS` ran), status counts; ``checkpoint`` for a
      CSV / Parquet ``out``.

    Raises:
      OutputExistsError: ``out`` or its checkpoint exists without resume / overwrite.
      ResumeError: resume of a file of another run. ScoreInterrupted: Ctrl-C (the
        summary of what is committed).
    """
    out = check_output(out, method, chunk, resume=resume, overwrite=overwrite)
    n_devices(devices)
    job = job_of(db_path, method, h, convention, chunk, params, lam)
    table, ckpt = is_table(out), checkpoint_of(out)
    if table and resume and out.exists() and not ckpt.exists():
        return {"grasps": job.n, "chunks_scored": 0, "seconds": 0.0,
                "grasps_per_s": None, "already_complete": True}
    open_results(ckpt, job, resume, slice(0, job.n))
    t_start = time.perf_counter()
    done = score_chunks(ckpt, job, start=0, devices=devices, progress=progress,
                        desc=f"{method} {pathlib.Path(db_path).name}")
    seconds = time.perf_counter() - t_start
    if table and done.complete:
        (write_csv if out.suffix == ".csv" else write_parquet)(ckpt, out)
        ckpt.unlink()
    summary = summary_of(job, done, seconds)
    if table:
        summary["checkpoint"] = str(ckpt)
    if done.interrupted and not done.complete:
        raise ScoreInterrupted(summary, ckpt)
    return summary
