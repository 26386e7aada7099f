"""The process settings jaxgrasp needs, applied by one explicit call: :func:`setup`.

Importing jaxgrasp changes nothing in the process: no environment variable, no JAX
configuration, no backend started. A program that computes with jaxgrasp calls
``jaxgrasp.setup()`` once, before it creates any JAX array (the ``jaxgrasp`` command, the
benchmarks, the notebooks and the tests do). What it sets, and why:

* float64 (``jax_enable_x64``): the barrier coefficients reach ``3 / (2 k^4) = 1.5e12`` for
  the default margin ``k = 1e-3``; the cost and the Newton system lose all their digits in
  float32. Without it the entry points (``make_grasp``, ``pcr``, ``pgr``, ...) raise with
  the one-line fix.
* CPU devices: one XLA CPU device runs a vmapped program mostly on one core, so setup asks
  for one host device per available core (``--xla_force_host_platform_device_count``;
  ``cpu_devices=`` or ``JAXGRASP_CPU_DEVICES`` choose another count), and the configuration
  search runs on all of them. Programs with LAPACK custom calls deadlock on jaxlib 0.10.2
  when two host devices run them at once, so the engine calls no LAPACK routine (see
  ``_linalg``).
* XLA CPU scheduler: jaxlib 0.10.2 was seen to deadlock (all threads idle on a futex) in
  jitted, vmapped programs that mix batched products with several LAPACK calls at batch sizes
  of 2048 and more; ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` cures it on one
  host device.
* XLA CPU fusion emitters: with the default (new) emitters every compiled PGR program maps
  about 2,200 small JIT code regions into the process, and the Linux limit of 65,530 memory
  maps per process (``vm.max_map_count``) is reached after about 30 programs (LLVM then fails
  and the process segfaults). ``--xla_cpu_use_fusion_emitters=false`` maps about 600 per
  program, compiles faster and runs as fast (docs/performance.md). A long session that
  compiles hundreds of distinct programs should still call ``jax.clear_caches()`` now and then.

The XLA flags only act if they are in ``XLA_FLAGS`` before JAX starts its CPU backend (the
first array or ``jax.devices()`` call); a flag the user set already is left alone. If the
backend was started earlier, :func:`setup` warns and jaxgrasp uses the devices there are.
"""

from __future__ import annotations

import os
import warnings

_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
_DEVICES_FLAG = "--xla_force_host_platform_device_count"
_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters"
DEVICES_ENV = "JAXGRASP_CPU_DEVICES"

FLOAT64_FIX = ("jaxgrasp needs float64 (the barrier coefficients reach 1e12): call "
               "jaxgrasp.setup() once at the start of the program, before creating any JAX "
               "array (or jax.config.update('jax_enable_x64', True))")


def _cpu_devices(cpu_devices=None) -> int:
    if cpu_devices is not None:
        if isinstance(cpu_devices, bool) or int(cpu_devices) != cpu_devices or cpu_devices < 1:
            raise ValueError(f"cpu_devices: expected a positive integer, got {cpu_devices!r}")
        return int(cpu_devices)
    env = os.environ.get(DEVICES_ENV)
    if env is not None:
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"{DEVICES_ENV}: expected a positive integer, got {env!r}")
        return int(env)
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not Linux
        return max(os.cpu_count() or 1, 1)


def xla_flags(flags: str, cpu_devices: int) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with jaxgrasp's CPU flags added where not set."""
    for name, value in ((_SCHEDULER_FLAG, "false"), (_EMITTERS_FLAG, "false"),
                        (_DEVICES_FLAG, str(cpu_devices))):
        if name not in flags:
            flags = f"{flags} {name}={value}".strip()
    return flags


def setup(*, cpu_devices: int | None = None, compilation_cache: bool = False) -> None:
    """Configure this process for jaxgrasp: float64, one XLA CPU device per core and the CPU
    workarounds (module docstring), and optionally JAX's persistent compilation cache.

    Call it once at the start of the program, before any JAX array is created; calling it
    again changes nothing. Args:
        cpu_devices: the number of XLA CPU devices (default: ``JAXGRASP_CPU_DEVICES``, else
            the cores this process may run on).
        compilation_cache: also call :func:`jaxgrasp.enable_compilation_cache`.
    """
    before = os.environ.get("XLA_FLAGS", "")
    flags = xla_flags(before, _cpu_devices(cpu_devices))
    os.environ["XLA_FLAGS"] = flags
    import jax

    jax.config.update("jax_enable_x64", True)
    if flags != before and _backend_started():
        warnings.warn("jaxgrasp.setup(): JAX's backend started before setup, so its XLA flags "
                      "(CPU devices, workarounds) do not apply; call setup() before creating "
                      "any JAX array", RuntimeWarning, stacklevel=2)
    if compilation_cache:
        from jaxgrasp._cache import enable_compilation_cache

        enable_compilation_cache()


def _backend_started() -> bool:
    """Whether JAX has started a backend (setup itself must not start one: a
    ``jax.distributed.initialize`` may still follow it)."""
    try:
        from jax._src import xla_bridge
    except ImportError:  # JAX moved it: no warning rather than a started backend
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else False


def require_float64() -> None:
    """Raise with the one-line fix if float64 is off in this process."""
    import jax

    if not jax.config.jax_enable_x64:
        raise RuntimeError(FLOAT64_FIX)
