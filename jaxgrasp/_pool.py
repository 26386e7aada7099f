"""A refilled pool of slots: many independent iterations of uneven length in one loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._batching import take


def _where_rows(rows, new, old):
    """Per leading index, ``new`` where ``rows`` (bool (n,)) else ``old`` (pytrees)."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(rows.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), old, new)


def run_pool(items, states, step, stopped, pool: int, drain: int):
    """Iterate every state to its stop, ``pool`` at a time; the states in the input order.

    ``items`` and ``states`` are pytrees with one leading axis n (each item's fixed data and
    its iteration state); ``step(items, states)`` advances a batch of slots by one iteration
    and ``stopped(states)`` says which have stopped. ``pool`` slots each take one step per
    loop iteration; a slot whose state stopped writes it back and takes the next pending
    item, so nearly every step computed is useful. Once the queue is empty and at most
    ``drain`` slots still run, those finish in a pool of ``drain`` slots (a step of a small
    pool costs a fraction of one of the full pool). The result is the same as iterating each
    item alone; only the order of the work differs.
    """
    n = jax.tree_util.tree_leaves(states)[0].shape[0]

    def cond(carry):
        # until the queue is empty and at most ``drain`` slots still run
        live, nxt = carry[1], carry[4]
        return jnp.any(live) & ((nxt < n_pending) | (jnp.sum(live) > drain))

    def body(carry):
        idx, live, slot_it, slot_st, nxt, out = carry
        slot_st = step(slot_it, slot_st)
        done = live & stopped(slot_st)
        # write the stopped states out (index n: dropped); ``out`` is only written in the
        # loop (the pending states are read from ``queue``), so XLA updates it in place
        out = jax.tree_util.tree_map(
            lambda x, u: x.at[jnp.where(done, idx, n)].set(u, mode="drop"), out, slot_st)
        # refill the free slots with the next pending items, in order
        free = done | ~live
        new = nxt + jnp.cumsum(free) - 1
        refill = free & (new < n_pending)
        idx = jnp.where(free, jnp.where(refill, new, n), idx)
        live = jnp.where(free, refill, live)
        src = jnp.minimum(idx, n - 1)
        slot_it = _where_rows(refill, take(items, src), slot_it)
        slot_st = _where_rows(refill, take(queue, src), slot_st)
        nxt = jnp.minimum(nxt + jnp.sum(free), n_pending)
        return idx, live, slot_it, slot_st, nxt, out

    # the queue: pending items first (those stopped at their start never enter a slot)
    order = jnp.argsort(stopped(states), stable=True)
    n_pending = jnp.sum(~stopped(states))
    items, queue = take(items, order), take(states, order)
    idx = jnp.arange(pool)
    live = idx < n_pending
    carry = (jnp.where(live, idx, n), live, take(items, idx), take(queue, idx),
             jnp.minimum(n_pending, pool), queue)
    idx, live, slot_it, slot_st, _, out = lax.while_loop(cond, body, carry)

    # the stragglers finish in a pool of ``drain`` slots
    keep = jnp.argsort(~live, stable=True)[:drain]
    d_idx, d_live0 = idx[keep], live[keep]
    d_it = take(slot_it, keep)

    def drain_body(c):
        d_live, d_st = c
        d_st = _where_rows(d_live, step(d_it, d_st), d_st)
        return d_live & ~stopped(d_st), d_st

    _, d_st = lax.while_loop(lambda c: jnp.any(c[0]), drain_body,
                             (d_live0, take(slot_st, keep)))
    out = jax.tree_util.tree_map(
        lambda x, u: x.at[jnp.where(d_live0, d_idx, n)].set(u, mode="drop"), out, d_st)
    return take(out, jnp.argsort(order))
