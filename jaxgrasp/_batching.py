"""Splitting a batch into equal blocks, and vectorising over it in cache-sized blocks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

#: problems per block of :func:`blocked_vmap`: the setup of a configuration (a 21 x 21
#: elimination, QR, the basis of E) on a block of 64 stays in the L2 cache; vmapped over the
#: whole chunk of 1024 it streams through memory (measured in docs/performance.md)
BLOCK = 64


def take(tree, idx):
    """Every leaf of ``tree`` indexed by ``idx`` along its leading axis."""
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def split(tree, size):
    """Leading axis n -> (ceil(n / size), size), padded with copies of the first item."""
    def one(x):
        n = x.shape[0]
        parts = -(-n // size)
        pad = parts * size - n
        x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]) if pad else x
        return x.reshape((parts, size) + x.shape[1:])
    return jax.tree_util.tree_map(one, tree)


def unsplit(tree, n):
    """Inverse of :func:`split`: the first n items of the flattened two leading axes."""
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], tree)


def blocked_vmap(f, xs, block: int = BLOCK):
    """``vmap(f)(xs)`` computed as a ``lax.map`` over blocks of ``block`` items.

    The result is the same as ``vmap(f)(xs)``; a batch that is not a multiple of ``block``
    is padded with copies of its first item (:func:`split`), whose results are dropped.
    """
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if n <= block:
        return jax.vmap(f)(xs)
    return unsplit(lax.map(jax.vmap(f), split(xs, block)), n)


def blocked_map(f, xs, block: int = BLOCK):
    """Like :func:`blocked_vmap`, for an ``f`` that takes a whole block (leading axis) and
    returns results with the same leading axis."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if n <= block:
        return f(xs)
    return unsplit(lax.map(f, split(xs, block)), n)
