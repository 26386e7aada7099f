"""The smooth PGR: a log-sum-exp over every configuration of a set, each solved
differentiably (no search, no pruning)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp._configuration import solve_many
from jaxgrasp._prepare import prepare
from jaxgrasp._result import SmoothResult
from jaxgrasp._states import DETACHED

#: above this many contacts the exact smooth PGR (it solves every one of the 3^nc
#: configurations, differentiably) needs ``allow_large=True``
SMOOTH_NC_LIMIT = 10


def all_configurations(nc: int) -> np.ndarray:
    """(3^nc, nc) every contact-state configuration, in MATLAB ``permn`` order."""
    digits = np.indices((3,) * nc).reshape(nc, -1).T
    return (digits + 1).astype(np.int32)


@functools.partial(jax.jit, static_argnames=("chunk",))
def smooth_batch(grasp, params, table, temperature, convention, chunk, contact_mask):
    """:class:`SmoothResult` of each grasp of a batch (leading axis) over the rows of
    ``table``; a row that attaches or slides a padded contact (``contact_mask`` False) is
    left out, like an infeasible one."""
    m, nc = table.shape
    parts = -(-m // chunk)
    pad = jnp.full((parts * chunk - m, nc), DETACHED, jnp.int32)  # infeasible: left out
    blocks = jnp.concatenate([table, pad]).reshape(parts, chunk, nc)

    def one(g, p, T, real):
        pre = prepare(g, p, convention, tables=False)
        idle = jnp.full((nc,), DETACHED, jnp.int32)

        @jax.checkpoint  # keep only the chunk's inputs for the backward pass
        def part(states):
            states = jnp.where(jnp.all(real | (states == DETACHED), axis=1)[:, None],
                               states, idle)
            sol = solve_many(pre, states, p)
            return sol.value, sol.good, sol.feasible & ~sol.good

        q, good, unconv = (x.reshape(-1)[:m] for x in lax.map(part, blocks))
        used = good & (q > 0)
        z = jnp.where(used, q / T, -jnp.inf)
        top = jnp.max(z)
        any_used = jnp.any(used)
        top_safe = jnp.where(any_used, top, 0.0)
        lse = top_safe + jnp.log(jnp.sum(jnp.where(used, jnp.exp(z - top_safe), 0.0)))
        return SmoothResult(
            value=jnp.where(any_used, T * lse, 0.0),
            max_value=jnp.where(any_used, jnp.max(jnp.where(used, q, 0.0)), 0.0),
            n_used=jnp.sum(used), n_unconverged=jnp.sum(unconv))

    return jax.vmap(one)(grasp, params, temperature, contact_mask)
