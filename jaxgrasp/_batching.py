"""Vectorising over a batch in cache-sized blocks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

#: problems per block of :func:`blocked_vmap`: the setup of a configuration (a 21 x 21
#: elimination, QR, the basis of E) on a block of 64 stays in the L2 cache; vmapped over the
#: whole chunk of 1024 it streams through memory (setup 24.8 -> 16.7 us per configuration,
#: exact PGR nc = 12 on the 2-core CI machine)
BLOCK = 64


def blocked_vmap(f, xs, block: int = BLOCK):
    """``vmap(f)(xs)`` computed as a ``lax.map`` over blocks of ``block`` items.

    The result is the same as ``vmap(f)(xs)``; a batch that is not a multiple of ``block``
    is padded with copies of its first item, whose results are dropped.
    """
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if n <= block:
        return jax.vmap(f)(xs)
    parts = -(-n // block)
    pad = parts * block - n

    def split(x):
        x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]) if pad else x
        return x.reshape((parts, block) + x.shape[1:])

    out = lax.map(jax.vmap(f), jax.tree_util.tree_map(split, xs))
    return jax.tree_util.tree_map(lambda y: y.reshape((-1,) + y.shape[2:])[:n], out)
