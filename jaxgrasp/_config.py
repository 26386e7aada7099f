"""Process-wide JAX settings that jaxgrasp needs, applied once at import.

* float64: the barrier coefficients reach ``3 / (2 k^4) = 1.5e12`` for the default margin
  ``k = 1e-3``; the cost and the Newton system lose all their digits in float32.
* XLA CPU scheduler: jaxlib 0.10.2 was seen to deadlock (all threads idle on a futex) in jitted,
  vmapped programs that mix batched products with several LAPACK calls at batch sizes of 2048
  and more. ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` cures it on one host
  device. The flag must be in ``XLA_FLAGS`` before the CPU backend starts, so it is added here,
  before anything else of jaxgrasp touches JAX; a flag the user set already is left alone.
"""

from __future__ import annotations

import os

_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def _add_xla_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _SCHEDULER_FLAG not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + _SCHEDULER_FLAG + "=false").strip()


_add_xla_flags()

import jax  # noqa: E402  (the flags above must be set first)

jax.config.update("jax_enable_x64", True)
