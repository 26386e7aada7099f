"""Solving configurations: the Newton problem of each, one pooled solve, the :class:`Solution`.

Every path that solves configurations (a search's rounds, the re-solve of each grasp's best,
PCR, ``configuration_quality``, the smooth PGR) goes through :func:`solve_configurations`:
blocks of configurations set up together (their linear systems eliminated batch last), one
refilled pool of Newton slots, then values, forces and statuses.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._batching import blocked_map, split, take, unsplit
from jaxgrasp._cache import stored_program
from jaxgrasp._forces import PartialMaps, internal_force_maps, internal_force_system
from jaxgrasp._linalg import spd_solve_many, spd_solve_many_batched
from jaxgrasp._newton import Problem, minimize_batch
from jaxgrasp._params import QualityParams
from jaxgrasp._prepare import Prepared, prepare, take_restricted
from jaxgrasp._result import Solution, Status, single_result
from jaxgrasp._sharding import per_device, placed
from jaxgrasp._states import ATTACHED, DETACHED, active_first

#: a configuration (of a prepared grasp that has ``Kinv``, without tables) whose force
#: components number at most this fraction of the hand's joints is solved in contact space
#: (:func:`jaxgrasp._forces.internal_force_system`): a (3 nc)^2 system instead of the
#: nq^2 joint system, for the price of the product ``W Kq^-1``, which pays when 3 nc is well
#: below nq (docs/performance.md)
CONTACT_SPACE_FRACTION = 0.5


class ConfigurationSystem(NamedTuple):
    """A configuration's linear system ``A X = rhs`` and what its Newton problem needs
    besides the solution (:func:`configuration_system`)."""

    A: jax.Array
    rhs: jax.Array
    maps: PartialMaps
    B: jax.Array  # (nc, 3, 3) selection basis (world axis, component)
    nu: jax.Array  # (nc, 3) normal direction in component coordinates


def configuration_system(pre: Prepared, states, rank_rtol: float) -> ConfigurationSystem:
    """:func:`setup` up to its linear system (see
    :func:`jaxgrasp._forces.internal_force_system`)."""
    nc = states.shape[0]
    i = jnp.arange(nc)
    s = states - 1
    B, kc, nu, mask = pre.B[i, s], pre.kc[i, s], pre.nu[i, s], pre.mask[i, s]
    tables = None
    if pre.tables is not None:
        onehot = (s[:, None] == jnp.arange(2)).astype(pre.tables.dtype)
        tables = jnp.einsum("is,isx->x", onehot, pre.tables)  # a matrix product under vmap
    contact = (pre.Kinv is not None and tables is None
               and 3 * nc <= CONTACT_SPACE_FRACTION * pre.Kq.shape[-1])
    A, rhs, maps = internal_force_system(
        pre.G_blocks, pre.J_blocks, pre.Kq, pre.KqS, pre.w, B, kc, mask, tables, rank_rtol,
        contact_space=(pre.Kinv, pre.S) if contact else None)
    return ConfigurationSystem(A, rhs, maps, B, nu)


def configuration_problem(pre: Prepared, states, system: ConfigurationSystem, XS,
                          rank_rtol: float):
    """:func:`setup` from the solution ``XS`` of :func:`configuration_system`'s system:
    ``(problem, B, feasible)``."""
    B, nu = system.B, system.nu
    f0, E, ycols, feasible = internal_force_maps(system.maps, XS, pre.J_blocks, B, rank_rtol)
    pb = Problem(f0=f0, E=E, ycols=ycols, nu=nu, active=states != DETACHED,
                 attached=states == ATTACHED, mu=pre.mu, fmin=pre.fmin, fmax=pre.fmax, k=pre.k)
    return pb, B, feasible & ~pre.standin


def setup(pre: Prepared, states, rank_rtol: float):
    """The Newton problem of configuration ``states`` (nc,) of a prepared grasp."""
    system = configuration_system(pre, states, rank_rtol)
    return configuration_problem(pre, states, system, spd_solve_many(system.A, system.rhs),
                                 rank_rtol)


def setup_block(pre: Prepared, states, rank_rtol: float, pre_axis=None):
    """:func:`setup` of a block of configurations (n, nc), their systems solved together
    (batch-last elimination); ``pre_axis``: 0 when ``pre`` is batched too."""
    system = jax.vmap(lambda p, st: configuration_system(p, st, rank_rtol),
                      in_axes=(pre_axis, 0))(pre, states)
    XS = spd_solve_many_batched(system.A, system.rhs)
    return jax.vmap(lambda p, st, c, x: configuration_problem(p, st, c, x, rank_rtol),
                    in_axes=(pre_axis, 0, 0, 0))(pre, states, system, XS)


def finalize(standin, invalid, pb: Problem, B, feasible, res) -> Solution:
    """The :class:`Solution` of one solved configuration (unbatched), from its grasp's
    stand-in flags (``Prepared.standin``, ``.invalid``)."""
    nc = B.shape[0]
    status = jnp.where(invalid, Status.INVALID, jnp.where(
        standin, Status.NONFINITE, jnp.where(feasible, res.status, Status.INFEASIBLE)))
    status = status.astype(jnp.int32)
    good = feasible & (status == Status.CONVERGED)
    value = jnp.where(feasible, 1.0 / jnp.where(feasible, res.value, 1.0), 0.0)
    value = jnp.where(standin, jnp.nan, value)
    f = (pb.f0 + pb.E @ res.y).reshape(nc, 3)
    lam = jnp.einsum("ikl,il->ik", B, f).reshape(3 * nc)
    lam = jnp.where(feasible, lam, 0.0)
    return Solution(
        value=value, lam=lam, y=res.y, cost=res.value, status=status, n_steps=res.n_steps,
        decrement=res.decrement / jnp.abs(res.value), grad_norm=res.grad_norm,
        feasible=feasible, good=good,
    )


def solve_configurations(block, items, params: QualityParams) -> Solution:
    """Solve the configurations of ``items`` (a pytree, leading axis n) in one pooled Newton
    batch. ``block(items_block)`` sets up a block of them (leading axis m): ``((standin,
    invalid), problem, B, feasible)``, the flags (m,) those of each configuration's grasp."""
    flags, pb, B, feasible = blocked_map(block, items)
    res = minimize_batch(pb, rtol=params.newton_rtol, max_steps=params.max_steps)
    return jax.vmap(lambda fl, p, b, f, r: finalize(fl[0], fl[1], p, b, f, r))(
        flags, pb, B, feasible, res)


def solve_many(pre: Prepared, states, params: QualityParams) -> Solution:
    """Solve configurations ``states`` (n, nc) of one prepared grasp."""
    def block(st):
        m = st.shape[0]
        flags = (jnp.broadcast_to(pre.standin, (m,)), jnp.broadcast_to(pre.invalid, (m,)))
        return flags, *setup_block(pre, st, params.rank_rtol)

    return solve_configurations(block, states, params)


def solve_gathered(pre: Prepared, gid, states, params: QualityParams,
                   n_active=None) -> Solution:
    """Solve configurations ``states`` (m, nc) of the grasps ``gid`` (m,) of a batch of
    prepared grasps (without tables), in one compacted Newton batch.

    With ``n_active`` (every configuration has at most that many non-detached contacts,
    e.g. H2's h), each is solved on its non-detached contacts only: a detached contact
    transmits no force and adds no term to V (whose mean is over the active contacts), so
    the problem is the same with fewer rows.
    """
    def block(a):
        g, st = a
        if n_active is None:
            p = take(pre, g)
        else:
            sub = active_first(st, n_active)
            p = take_restricted(pre, g, sub)
            st = jnp.take_along_axis(st, sub, axis=1)
        return (p.standin, p.invalid), *setup_block(p, st, params.rank_rtol, pre_axis=0)

    return solve_configurations(block, (gid, states), params)


def solve_per_grasp(grasp, params, states, convention) -> Solution:
    """Solve one configuration per grasp of a batch (leading axis), one compacted solve."""
    def block(a):
        g, p, st = a
        pre = jax.vmap(lambda a, b: prepare(a, b, convention, tables=False))(g, p)
        return (pre.standin, pre.invalid), *setup_block(pre, st, params.rank_rtol, pre_axis=0)

    return solve_configurations(block, (grasp, params, states), params)


def _quality_many(grasp, params, states, convention):
    """Quality of one configuration per grasp, a batch (leading axis), one compacted solve."""
    sol = solve_per_grasp(grasp, params, states, convention)
    return jax.vmap(single_result)(sol, states)


def _chunked(grasp, params, states, convention, chunk):
    """:func:`_quality_many` in chunks of ``chunk`` grasps (``lax.map`` over chunks)."""
    n = grasp.points.shape[0]
    if n <= chunk:
        return _quality_many(grasp, params, states, convention)
    out = lax.map(lambda gps: _quality_many(*gps, convention),
                  split((grasp, params, states), chunk))
    return unsplit(out, n)


@functools.partial(jax.jit, static_argnames=("chunk", "n_dev"))
def quality_batched(grasp, params, states, convention, chunk, n_dev=1):
    """One configuration per grasp for a batch of grasps, split over ``n_dev`` devices."""
    n = grasp.points.shape[0]
    n_dev = min(n_dev, n)
    if n_dev == 1:
        return _chunked(grasp, params, states, convention, chunk)
    per = -(-n // n_dev)  # grasps per device
    sharded = per_device(lambda g, p, st, conv: _chunked(g, p, st, conv, min(chunk, per)),
                         n_dev, (True, True, True, False))
    return unsplit(sharded(*split((grasp, params, states), per), convention), n)


def run_batched(grasp, params, states, convention, chunk: int, n_dev: int):
    """:func:`quality_batched` through the stored programs (``_cache.stored_program``),
    keyed by the chunk and device count that build its program for this batch: at most one
    device per grasp and at most one device's share of grasps per chunk. Equal programs then
    have one key, and a single grasp's (one device) can be a stored one. Committed inputs
    are put where the program runs (``_sharding.placed``)."""
    n = grasp.points.shape[0]
    n_dev = max(1, min(n_dev, n))
    return stored_program(quality_batched, placed((grasp, params, states, convention), n_dev),
                          chunk=max(1, min(chunk, -(-n // n_dev))), n_dev=n_dev)


@functools.partial(jax.jit, static_argnames=("rank_rtol",))
def basis_one(grasp, states, convention, rank_rtol):
    """``(f0, E, ycols, feasible)`` of one configuration of one grasp."""
    pb, _, feasible = setup(prepare(grasp, QualityParams(), convention, tables=False),
                            states, rank_rtol)
    return pb.f0, pb.E, pb.ycols, feasible
