"""Splitting a grasp database across processes (JAX's multi-process runtime)."""

from __future__ import annotations

import jax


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
