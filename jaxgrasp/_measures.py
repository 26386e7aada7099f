"""PCR and PGR: the contact-state search over one batched, jit-compiled Newton solve."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

try:
    from jax import shard_map
except ImportError:  # older JAX
    from jax.experimental.shard_map import shard_map

from jaxgrasp._cost import least_terms
from jaxgrasp._dual import bound_of, dual_bound_terms, least_terms_point, multiplier
from jaxgrasp._forces import maps_back, maps_front, state_tables
from jaxgrasp._grasp import Grasp, contact_frames, grasp_matrix
from jaxgrasp._setup import require_float64
from jaxgrasp._batching import blocked_map, split, take, unsplit
from jaxgrasp._cache import stored_program
from jaxgrasp._linalg import spd_solve_many, spd_solve_many_batched
from jaxgrasp._newton import Problem, Status, minimize_batch
from jaxgrasp._params import PARAM_RULES, QualityParams
from jaxgrasp._validate import ENGINE_RTOL
from jaxgrasp._states import (
    ATTACHED, CONVENTIONS, DETACHED, SLIDING, decode_free, h2_configurations, selection_bases,
)

METHODS = ("exact", "h1", "h2")
#: above this many contacts the exact PGR (3^nc configurations) needs ``allow_large=True``
EXACT_NC_LIMIT = 16


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QualityResult:
    """Result of :func:`pcr` or :func:`pgr` (leaves carry the grasp's batch axes).

    Attributes:
      value: PCR or PGR, ``1 / V*`` (0 for an infeasible configuration).
      states: (nc,) int contact states of the optimum, 1 attached, 2 sliding, 3 detached.
      lam: (3 nc,) world-frame contact forces at the optimum (zero on detached contacts);
        ``G lam = -w``.
      y: (nz,) optimal internal-force coordinates (in the orthonormal basis E).
      cost: V at the optimum.
      status: int, a :class:`Status` (0 = converged).
      n_steps: Newton steps of the returned optimum.
      decrement: ``delta^2 / (2 V)`` at the optimum, the relative optimality gap estimate.
      grad_norm: |dV/dy| at the optimum.
      n_configurations: configurations searched (1 for PCR).
      n_solved: of which solved; the others have fewer than six force components
        (infeasible) or a lower bound on V above the best V found (they cannot be better).
      n_feasible: solved and feasible (rank 6).
      n_unconverged: feasible configurations whose solve did not converge. The PGR keeps
        status CONVERGED only if none of them could reach the best value (see
        ``GAP_SAFETY``); otherwise it is UNCONVERGED_CANDIDATES.
    """

    value: jax.Array
    states: jax.Array
    lam: jax.Array
    y: jax.Array
    cost: jax.Array
    status: jax.Array
    n_steps: jax.Array
    decrement: jax.Array
    grad_norm: jax.Array
    n_configurations: jax.Array
    n_solved: jax.Array
    n_feasible: jax.Array
    n_unconverged: jax.Array

    @property
    def converged(self) -> jax.Array:
        """Whether the result is a certified optimum (status CONVERGED)."""
        return self.status == Status.CONVERGED


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Prepared:
    """Everything of a grasp that all its configurations share."""

    G_blocks: jax.Array  # (6, nc, 3)
    J_blocks: jax.Array  # (nc, 3, nq)
    Kq: jax.Array
    KqS: jax.Array
    # Kq^-1 where configurations are solved in contact space (H2's sub-problems of a batch,
    # see CONTACT_SPACE_FRACTION), else None
    Kinv: jax.Array | None
    S: jax.Array
    w: jax.Array
    B: jax.Array  # (nc, 3, 3, 3)
    kc: jax.Array  # (nc, 3, 3)
    nu: jax.Array  # (nc, 3, 3)
    mask: jax.Array  # (nc, 3, 3)
    tables: jax.Array | None  # (nc, 2, width): state_tables
    mu: jax.Array  # (nc,)
    fmin: jax.Array
    fmax: jax.Array
    k: jax.Array
    normals: jax.Array  # (nc, 3)
    bad: jax.Array  # bool: non-finite or invalid input (computed as a stand-in)
    invalid: jax.Array  # bool: finite but invalid input (status INVALID)


def _prepare(grasp: Grasp, params: QualityParams, convention: str,
             tables: bool = True) -> _Prepared:
    """What all configurations of a grasp share; ``tables``: the per-state product tables
    (worth it for a search over many configurations, not for one configuration)."""
    nc, nq = grasp.nc, grasp.nq
    per = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float64), (nc,))  # noqa: E731
    leaves = [grasp.points, grasp.normals, grasp.center, grasp.J, grasp.S,
              grasp.contact_stiffness, grasp.Kq, grasp.Kz, grasp.w]
    bad = ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    # values that make the model meaningless, gross violations only (ENGINE_RTOL; the strict
    # checks, positive definiteness included, are jaxgrasp.validate's, on the host)
    norms = jnp.sqrt(jnp.sum(grasp.normals**2, -1))
    Kq_scale = jnp.max(jnp.abs(grasp.Kq))
    invalid = (jnp.any(jnp.abs(norms - 1.0) > ENGINE_RTOL)
               | jnp.any(grasp.contact_stiffness < 0)
               | (jnp.max(jnp.abs(grasp.Kq - grasp.Kq.T)) > ENGINE_RTOL * Kq_scale)
               | jnp.any(jnp.diagonal(grasp.Kq) <= 0))
    invalid = invalid & ~bad
    standin = bad | invalid
    # a non-finite grasp is computed as a harmless stand-in (its result is NaN, status
    # NONFINITE), so that no NaN reaches the derivatives of anything it shares with others
    grasp = jax.tree_util.tree_map(
        lambda x, d: jnp.where(standin, d, x), grasp,
        Grasp(points=jnp.zeros_like(grasp.points),
              normals=jnp.zeros_like(grasp.normals).at[:, 2].set(1.0),
              center=jnp.zeros_like(grasp.center), J=jnp.zeros_like(grasp.J),
              S=jnp.zeros_like(grasp.S), contact_stiffness=jnp.ones_like(grasp.contact_stiffness),
              Kq=jnp.eye(nq), Kz=jnp.eye(grasp.Kz.shape[-1]), w=jnp.zeros_like(grasp.w)))
    G = grasp_matrix(grasp.points, grasp.center)
    B, kc, nu, mask = selection_bases(
        grasp.normals, contact_frames(grasp.normals), grasp.contact_stiffness, convention
    )
    return _Prepared(
        G_blocks=G.reshape(6, nc, 3), J_blocks=grasp.J.reshape(nc, 3, nq), Kq=grasp.Kq,
        KqS=grasp.Kq @ grasp.S, Kinv=None, S=grasp.S,
        w=grasp.w, B=B, kc=kc, nu=nu, mask=mask,
        tables=(state_tables(G.reshape(6, nc, 3), grasp.J.reshape(nc, 3, nq), B, kc, mask)
                if tables else None),
        mu=per(params.mu), fmin=per(params.fmin), fmax=per(params.fmax), k=per(params.k),
        normals=grasp.normals, bad=standin, invalid=invalid,
    )


#: a configuration (of a prepared grasp that has ``Kinv``, without tables) whose force
#: components number at most this fraction of the hand's joints is solved in contact space
#: (:func:`jaxgrasp._forces.maps_front`): a (3 nc)^2 system instead of the nq^2 joint
#: system, for the price of the product ``W Kq^-1``, which pays when 3 nc is well below nq
#: (measured: README, Performance)
CONTACT_SPACE_FRACTION = 0.5


def with_inverse_stiffness(pre: _Prepared) -> _Prepared:
    """A batch of prepared grasps (n leading) with ``Kinv``, so that their small
    configurations are solved in contact space; the n systems are eliminated together
    (batch last: computed per grasp under ``vmap`` it cost about as much as it saves)."""
    eye = jnp.eye(pre.Kq.shape[-1], dtype=pre.Kq.dtype)
    Kinv = blocked_map(
        lambda Kq: spd_solve_many_batched(Kq, jnp.broadcast_to(eye, Kq.shape)), pre.Kq)
    return dataclasses.replace(pre, Kinv=Kinv)


def _setup_front(pre: _Prepared, states, rank_rtol: float):
    """:func:`_setup` up to its linear system (see :func:`jaxgrasp._forces.maps_front`)."""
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
    A, rhs, ctx = maps_front(pre.G_blocks, pre.J_blocks, pre.Kq, pre.KqS, pre.w, B, kc, mask,
                             tables, rank_rtol,
                             contact_space=(pre.Kinv, pre.S) if contact else None)
    return A, rhs, (ctx, B, nu)


def _setup_back(pre: _Prepared, states, ctx, XS, rank_rtol: float):
    ctx, B, nu = ctx
    f0, E, ycols, feasible = maps_back(ctx, XS, pre.J_blocks, B, rank_rtol)
    pb = Problem(f0=f0, E=E, ycols=ycols, nu=nu, active=states != DETACHED,
                 attached=states == ATTACHED, mu=pre.mu, fmin=pre.fmin, fmax=pre.fmax, k=pre.k)
    return pb, B, feasible & ~pre.bad


def _setup(pre: _Prepared, states, rank_rtol: float):
    """The Newton problem of configuration ``states`` (nc,) of a prepared grasp."""
    A, rhs, ctx = _setup_front(pre, states, rank_rtol)
    return _setup_back(pre, states, ctx, spd_solve_many(A, rhs), rank_rtol)


def _setup_block(pre: _Prepared, states, rank_rtol: float, pre_axis=None):
    """:func:`_setup` of a block of configurations (n, nc), their joint systems solved
    together (batch-last elimination); ``pre_axis``: 0 when ``pre`` is batched too."""
    A, rhs, ctx = jax.vmap(lambda p, st: _setup_front(p, st, rank_rtol),
                           in_axes=(pre_axis, 0))(pre, states)
    XS = spd_solve_many_batched(A, rhs)
    return jax.vmap(lambda p, st, c, x: _setup_back(p, st, c, x, rank_rtol),
                    in_axes=(pre_axis, 0, 0, 0))(pre, states, ctx, XS)


def _finalize(pre: _Prepared, pb: Problem, B, feasible, res):
    """Value, forces and status of a solved configuration (unbatched)."""
    return _finalize_flags(pre.bad, pre.invalid, pb, B, feasible, res)


def _finalize_flags(bad, invalid, pb: Problem, B, feasible, res):
    """:func:`_finalize` from the grasp's stand-in flags (``_Prepared.bad``, ``.invalid``)."""
    nc = B.shape[0]
    status = jnp.where(invalid, Status.INVALID, jnp.where(
        bad, Status.NONFINITE, jnp.where(feasible, res.status, Status.INFEASIBLE)))
    status = status.astype(jnp.int32)
    good = feasible & (status == Status.CONVERGED)
    value = jnp.where(feasible, 1.0 / jnp.where(feasible, res.value, 1.0), 0.0)
    value = jnp.where(bad, jnp.nan, value)
    f = (pb.f0 + pb.E @ res.y).reshape(nc, 3)
    lam = jnp.einsum("ikl,il->ik", B, f).reshape(3 * nc)
    lam = jnp.where(feasible, lam, 0.0)
    return dict(
        value=value, lam=lam, y=res.y, cost=res.value, status=status, n_steps=res.n_steps,
        decrement=res.decrement / jnp.abs(res.value), grad_norm=res.grad_norm,
        feasible=feasible, good=good,
    )


def _solve_many(pre: _Prepared, states, params: QualityParams):
    """Solve a batch of configurations (n, nc) of one prepared grasp, stragglers compacted."""
    pb, B, feasible = blocked_map(lambda st: _setup_block(pre, st, params.rank_rtol), states)
    res = minimize_batch(pb, rtol=params.newton_rtol, max_steps=params.max_steps)
    return jax.vmap(lambda p, b, f, r: _finalize(pre, p, b, f, r))(pb, B, feasible, res)


def _result(sol, states, n_conf, n_solved, n_feas, n_unconv, in_doubt=None) -> QualityResult:
    status = sol["status"]
    if in_doubt is None:
        in_doubt = n_unconv > 0
    status = jnp.where((status == Status.CONVERGED) & in_doubt,
                       Status.UNCONVERGED_CANDIDATES, status).astype(jnp.int32)
    return QualityResult(
        value=sol["value"], states=states, lam=sol["lam"], y=sol["y"], cost=sol["cost"],
        status=status, n_steps=sol["n_steps"], decrement=sol["decrement"],
        grad_norm=sol["grad_norm"], n_configurations=n_conf, n_solved=n_solved,
        n_feasible=n_feas, n_unconverged=n_unconv,
    )


#: an unconverged candidate is taken as possibly better than the best when its value, raised
#: by this many times its relative decrement (the Newton estimate of its optimality gap),
#: reaches the best value
GAP_SAFETY = 10.0


def _upper_estimate(sol):
    """Value a candidate could still reach: ``value / (1 - GAP_SAFETY * decrement)``."""
    room = 1.0 - GAP_SAFETY * sol["decrement"]
    ok = (room > 0) & jnp.isfinite(room)
    return jnp.where(ok, sol["value"] / jnp.where(ok, room, 1.0), jnp.inf)


def _bounds(pre: _Prepared):
    """Per contact, the least barrier terms attached and sliding (see :func:`least_terms`)."""
    return least_terms(pre.mu, pre.fmin, pre.fmax, pre.k)


def _screen(states, least_att, least_sl):
    """Whether a configuration can be feasible (>= 6 force components) and its V bound."""
    att = states == ATTACHED
    sl = states == SLIDING
    possible = 3 * jnp.sum(att) + jnp.sum(sl) >= 6
    lb = (jnp.sum(jnp.where(att, least_att, 0.0)) + jnp.sum(jnp.where(sl, least_sl, 0.0)))
    return possible, lb / jnp.maximum(jnp.sum(att | sl), 1)


def _active_first(states, h):
    """(m, h) the first h contacts of each configuration (m, nc) with its non-detached
    contacts first, both groups in index order: ``argsort(states == DETACHED, stable)[:, :h]``
    without the sort (a sort of each row cost 0.9 us per H2 configuration of a power grasp;
    this 0.15 us, one device of the 2-core machine)."""
    active = states != DETACHED
    n_act = jnp.sum(active, axis=1, keepdims=True)
    c_act, c_det = jnp.cumsum(active, axis=1), jnp.cumsum(~active, axis=1)
    cols = []
    for j in range(h):
        nth_active = jnp.argmax(active & (c_act == j + 1), axis=1)
        nth_detached = jnp.argmax(~active & (c_det == j + 1 - n_act), axis=1)
        cols.append(jnp.where(j < n_act[:, 0], nth_active, nth_detached))
    return jnp.stack(cols, axis=1)


def _take_restricted(pre: _Prepared, g, idx) -> _Prepared:
    """Per row r, the prepared grasp ``g[r]`` of a batch (no tables) with its contacts
    ``idx[r]`` (m, h) only: one gather of just those contacts, not of the whole grasp
    and then of its contacts."""
    at = (g[:, None], idx)
    per_contact = {name: getattr(pre, name)[at] for name in (
        "J_blocks", "B", "kc", "nu", "mask", "mu", "fmin", "fmax", "k", "normals")}
    return dataclasses.replace(
        pre, G_blocks=jnp.moveaxis(pre.G_blocks[g[:, None], :, idx], 2, 1), Kq=pre.Kq[g],
        KqS=pre.KqS[g], Kinv=None if pre.Kinv is None else pre.Kinv[g], S=pre.S[g],
        w=pre.w[g], bad=pre.bad[g], invalid=pre.invalid[g], **per_contact)


def _solve_gathered(pre: _Prepared, gid, states, params: QualityParams, n_active=None):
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
            sub = _active_first(st, n_active)
            p = _take_restricted(pre, g, sub)
            st = jnp.take_along_axis(st, sub, axis=1)
        pb, B, feasible = _setup_block(p, st, params.rank_rtol, pre_axis=0)
        return (p.bad, p.invalid), pb, B, feasible

    flags, pb, B, feasible = blocked_map(block, (gid, states))
    res = minimize_batch(pb, rtol=params.newton_rtol, max_steps=params.max_steps)
    return jax.vmap(lambda fl, p, b, f, r: _finalize_flags(fl[0], fl[1], p, b, f, r))(
        flags, pb, B, feasible, res)


def _search(pre, bounds, params, gen, span, chunk, prune, part, n_parts, band, found,
            solve_chunk, n_active=None, dual_bound=False):
    """Search the candidates of a batch of grasps as one work queue.

    Grasp g's candidates are ``gen(g, index)``, index in [0, span[g]), and those whose V
    bound lies in ``band = (lo, hi)`` (each (n,)) are searched. Part ``part`` of
    ``n_parts`` takes the indices ``part + n_parts * j``. Each grasp screens its own
    candidates in index order: one with fewer than six force components is
    infeasible, one whose lower bound on V (:func:`_screen`) lies outside its band belongs
    to another sweep and, with ``prune``, one whose bound exceeds the grasp's best V so far
    cannot be better; none of them is solved. The survivors fill a buffer of up to ``chunk``
    indices per grasp (``FIRST_ROUND`` in its first round, twice as many in each next
    one, so that the best value found early prunes the rest). A round solves the buffers
    of all grasps together, compacted into Newton batches of ``solve_chunk``
    configurations (padding is solved only in the last one), then updates each grasp's
    best and refills its buffer. A grasp's search therefore depends on its own data only:
    the same candidates are solved, with the same result, as when it is searched alone.
    ``pre`` carries the per-state tables only when the batch has one grasp (shared by every
    candidate); otherwise each candidate's grasp is gathered
    (its non-detached contacts only when ``n_active`` bounds their number, see
    :func:`_solve_gathered`).

    ``bounds`` is :func:`_bounds` of ``pre`` (batched); ``found`` (a dict as returned, each
    entry (n,)) is the search so far; ties keep the lowest index (the enumeration order).

    With ``dual_bound`` and ``n_active`` (H2: every candidate attaches ``n_active`` contacts
    and detaches the rest), a grasp whose best value improves in a round that leaves
    candidates to screen also gets the dual bound of its new best (:mod:`jaxgrasp._dual`),
    and ``prune`` uses the larger of the two bounds, both valid: the same best is found
    with fewer solves. The bands stay those of the screen's own bound, which does not
    change during the search, so that every candidate belongs to exactly one band.

    Returns a dict of per-grasp arrays: the best value and index, the candidates solved, the
    feasible ones among them, those whose solve did not converge, and the largest value
    those could still reach.
    """
    n = span.shape[0]
    nc = pre.mu.shape[-1]
    dual = n_active is not None and dual_bound
    # the survivors taken do not depend on the screening block (always the first ones in
    # index order); a large block suits one long search, a small one many short searches
    # under vmap (each sorts its block)
    block = 4 * chunk if n == 1 else min(4 * chunk, 4 * FIRST_ROUND)
    adds = min(block, chunk)  # survivors a block can add
    n_mine = (span - part + n_parts - 1) // n_parts
    least_att, least_sl = bounds
    idle = jnp.full((nc,), DETACHED, jnp.int32)  # padding: no force, nothing to solve
    slots = jnp.arange(chunk)
    grasps = jnp.arange(n)

    def v_limit(best_v):
        return jnp.where(best_v > 0, 1.0 / jnp.where(best_v > 0, best_v, 1.0),
                         jnp.inf) if prune else jnp.full_like(best_v, jnp.inf)

    def screen(g, i, psi, offset):
        """Whether candidate i of grasp g can be feasible, its V bound (which places it in
        a band) and the V bound it is pruned by (with the dual bound, the larger)."""
        states = gen(g, i)
        possible, lb = _screen(states, least_att[g], least_sl[g])
        if not dual:
            return possible, lb, lb
        att = states == ATTACHED
        return possible, lb, jnp.maximum(lb, jnp.where(jnp.sum(att) == n_active,
                                                       bound_of(att, psi, offset), -jnp.inf))

    def fill_one(g, cursor, limit, quota, psi, offset):
        """Grasp g's next ``quota`` (<= chunk) survivors from ``cursor`` on: (indices, how
        many, cursor); ``psi, offset``: its dual bound terms."""
        lo, hi = band[0][g], band[1][g]

        def cond(f):
            # stop when full, past the end, or when the whole band is bounded above the best
            return (f[1] < quota) & (f[2] < n_mine[g]) & (lo <= limit)

        def body(f):
            buf, k_in, cur = f
            pos = cur + jnp.arange(block, dtype=jnp.int64)
            valid = pos < n_mine[g]
            idx = part + n_parts * jnp.where(valid, pos, 0)
            possible, lb, lb_prune = jax.vmap(lambda i: screen(g, i, psi, offset))(idx)
            keep = valid & possible & (lb >= lo) & (lb < hi) & ~(lb_prune > limit)
            order = jnp.argsort(~keep, stable=True)[:adds]
            k = jnp.sum(keep)
            room = quota - k_in
            put = slots[:adds] < jnp.minimum(k, room)
            buf = buf.at[jnp.where(put, k_in + slots[:adds], chunk)].set(idx[order],
                                                                          mode="drop")
            cur = jnp.where(k > room, pos[order[jnp.maximum(room - 1, 0)]] + 1, cur + block)
            return buf, k_in + jnp.minimum(k, room), cur

        return lax.while_loop(cond, body, (jnp.zeros(chunk, jnp.int64), jnp.int64(0), cursor))

    fill = jax.vmap(fill_one)

    def quota(rounds):
        # first rounds small, so that a good best value prunes the later ones early
        return jnp.minimum(jnp.int64(chunk),
                           FIRST_ROUND * jnp.int64(2) ** jnp.minimum(rounds, 32))

    h = n_active if dual else 1

    def outputs(sol, states):
        """(value, feasible, good, upper estimate) and, with the dual bound, the (m, h, 3)
        world forces of the attached contacts (H2's contacts, in index order)."""
        out = (sol["value"], sol["feasible"], sol["good"], _upper_estimate(sol))
        if not dual:
            return out
        lam = sol["lam"].reshape(states.shape[0], -1, 3)
        if lam.shape[1] != h:  # solved on all its contacts: take the attached ones
            lam = jnp.take_along_axis(lam, _active_first(states, h)[:, :, None], axis=1)
        return out + (lam,)

    def solve(idx, taken):
        """:func:`outputs` of the taken slots, each (n, chunk, ...)."""
        if n == 1:
            states = jax.vmap(lambda i: gen(0, i))(jnp.where(taken[0], idx[0], 0))
            pre0 = take(pre, 0)
            states = jnp.where(taken[0][:, None], states, idle)
            sol = _solve_many(pre0, states, params)
            return tuple(x[None] for x in outputs(sol, states))
        size = n * chunk
        flat = taken.reshape(size)
        total = jnp.sum(flat)
        # the taken slots, dense and in order (slot positions into the (n, chunk) buffers)
        pos = jnp.where(flat, jnp.cumsum(flat) - 1, size)
        dense = jnp.zeros(size, jnp.int64).at[pos].set(jnp.arange(size), mode="drop")
        flat_idx = idx.reshape(size)
        out = (jnp.zeros(size), jnp.zeros(size, bool), jnp.zeros(size, bool), jnp.zeros(size))
        if dual:
            out += (jnp.zeros((size, h, 3)),)

        def body(c):
            j, out = c
            rows = j * solve_chunk + jnp.arange(solve_chunk, dtype=jnp.int64)
            ok = rows < total
            src = dense[jnp.minimum(rows, size - 1)]
            g = src // chunk
            states = jnp.where(ok[:, None], jax.vmap(gen)(g, flat_idx[src]), idle)
            sol = _solve_gathered(pre, g, states, params, n_active)
            dst = jnp.where(ok, src, size)
            out = tuple(o.at[dst].set(x, mode="drop")
                        for o, x in zip(out, outputs(sol, states)))
            return j + 1, out

        _, out = lax.while_loop(lambda c: c[0] * solve_chunk < total, body,
                                (jnp.int64(0), out))
        return tuple(x.reshape((n, chunk) + x.shape[1:]) for x in out)

    def dual_terms(c, better, ij, lam):
        """Each grasp's ``(psi, offset)``, renewed from its new best where it improved in a
        round that leaves candidates to screen."""
        renew = better & (c["cursor"] < n_mine)

        def update(_):
            sub = _active_first(jax.vmap(gen)(grasps, ij), h)  # (n, h) its contacts
            at = (grasps[:, None], sub)
            Gs = jnp.moveaxis(pre.G_blocks[grasps[:, None], :, sub], 2, 1)
            nu = jax.vmap(multiplier)(Gs, lam, pre.normals[at], pre.mu[at], pre.fmin[at],
                                      pre.fmax[at], pre.k[at])
            # warm started from the minimisers of the grasp's previous multiplier
            def terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, f0):
                return dual_bound_terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, h, f0)

            psi, offset, f_new = jax.vmap(terms)(pre.G_blocks, pre.normals, pre.w, pre.mu,
                                                 pre.fmin, pre.fmax, pre.k, nu, c["f_dual"])
            return (jnp.where(renew[:, None], psi, c["psi"]),
                    jnp.where(renew, offset, c["offset"]),
                    jnp.where(renew[:, None, None], f_new, c["f_dual"]))

        return lax.cond(jnp.any(renew), update,
                        lambda _: (c["psi"], c["offset"], c["f_dual"]), None)

    def cond(c):
        return jnp.any(c["n"] > 0)

    def body(c):
        idx, nb = c["idx"], c["n"]
        taken = slots[None, :] < nb[:, None]
        value, feasible, good, upper, *lam = solve(idx, taken)
        v = jnp.where(taken, value, -jnp.inf)
        j = jnp.argmax(v, axis=1)  # the first of each grasp's best: the lowest index
        vj, ij = v[grasps, j], idx[grasps, j]
        better = (nb > 0) & ((vj > c["best_v"]) | ((vj == c["best_v"]) & (ij < c["best_i"])))
        unconv = taken & feasible & ~good
        best_v = jnp.where(better, vj, c["best_v"])
        rounds = c["rounds"] + 1
        terms = {}
        if dual:
            psi, offset, f_dual = dual_terms(c, better & (vj > 0), ij, lam[0][grasps, j])
            terms = dict(psi=psi, offset=offset, f_dual=f_dual)
        nxt, n_nxt, cursor = fill(grasps, c["cursor"], v_limit(best_v), quota(rounds),
                                  terms.get("psi"), terms.get("offset"))
        return dict(terms,
            idx=nxt, n=n_nxt, cursor=cursor, rounds=rounds, best_v=best_v,
            best_i=jnp.where(better, ij, c["best_i"]),
            n_solved=c["n_solved"] + nb,
            n_feas=c["n_feas"] + jnp.sum(taken & feasible, axis=1),
            n_bad=c["n_bad"] + jnp.sum(unconv, axis=1),
            bad_ub=jnp.maximum(c["bad_ub"],
                               jnp.max(jnp.where(unconv, upper, -jnp.inf), axis=1)),
        )

    # rounds start small only while a grasp has no best value yet
    rounds = jnp.where(found["best_v"] > 0, 32, 0).astype(jnp.int64)
    terms = {}
    if dual:
        # no dual bound yet: -inf (the screen's own bound alone); the first multiplier's
        # Newton solves start at the point of the least terms
        terms = dict(psi=jnp.zeros((n, nc)), offset=jnp.full((n,), -jnp.inf),
                     f_dual=jax.vmap(least_terms_point)(pre.normals, pre.fmin, pre.fmax))
    idx, nb, cursor = fill(grasps, jnp.zeros(n, jnp.int64), v_limit(found["best_v"]),
                           quota(rounds), terms.get("psi"), terms.get("offset"))
    out = lax.while_loop(cond, body, dict(found, idx=idx, n=nb, cursor=cursor, rounds=rounds,
                                          **terms))
    return {k: out[k] for k in found}


def _nothing_found():
    zero = jnp.int64(0)
    return dict(best_v=jnp.array(-jnp.inf), best_i=jnp.iinfo(jnp.int64).max, n_solved=zero,
                n_feas=zero, n_bad=zero, bad_ub=jnp.array(-jnp.inf))


#: configurations per compacted Newton batch when the candidates of several grasps share
#: one queue (as the chunk of a single grasp's search)
SOLVE_CHUNK = 1024
#: the same for H2's sub-problems (at most h non-detached contacts): they are so small that
#: a larger Newton batch amortises the per-operation cost of each step, where full problems
#: in such a batch would leave the cache (README, Performance)
SUB_SOLVE_CHUNK = 4096

#: candidates per grasp in its first round (before it has a best value); each later round
#: takes twice as many, up to the chunk
FIRST_ROUND = 32

#: a grasp with more candidates than this is searched in ``N_BANDS`` sweeps
BAND_MIN = 4 * FIRST_ROUND

#: sweeps of the exact search, in increasing order of the V bound: the best configurations
#: have low bounds, so the early sweeps find a best V that prunes most of the later ones
N_BANDS = 4


def _bands(bounds, count, block):
    """Edges of the bound bands: evenly spaced between the least and the largest bound.

    ``bounds`` is :func:`_bounds` of the grasp. A search of at most one block of candidates
    gets one band (all of them at once).
    """
    least_att, least_sl = bounds
    inner = jnp.linspace(jnp.min(least_sl), jnp.max(least_att), N_BANDS + 1)[1:-1]
    inner = jnp.where(count > block, inner, jnp.inf)
    return jnp.concatenate([jnp.array([-jnp.inf]), inner, jnp.array([jnp.inf])])


def _merge(parts):
    """Combine the :func:`_search` results of the parts (leading axis): best value, then the
    first index; counts add up."""
    v, i = parts["best_v"], parts["best_i"]
    top = jnp.max(v)
    first = jnp.min(jnp.where(v == top, i, jnp.iinfo(jnp.int64).max))
    return dict(best_v=top, best_i=first, n_solved=jnp.sum(parts["n_solved"]),
                n_feas=jnp.sum(parts["n_feas"]), n_bad=jnp.sum(parts["n_bad"]),
                bad_ub=jnp.max(parts["bad_ub"]))


def h1_free_contacts(lam, normals, mu, convention: str, eta_deg: float):
    """Contacts that H1 leaves free; the others are fixed sliding (Pozzi et al. 2017, III-C).

    A contact is fixed sliding when its PCR force ``lam_i`` makes an angle beta with the
    normal such that ``phi - beta < eta`` (phi = atan mu: within eta of the friction-cone
    boundary); SynGrasp 2.2 also fixes ``beta < eta``. A zero force leaves the contact free.

    Args:
      lam: (..., nc, 3) PCR forces. normals: (..., nc, 3). mu: broadcastable to (..., nc).
    """
    norm = jnp.linalg.norm(lam, axis=-1)
    cosb = jnp.sum(lam * normals, -1) / jnp.where(norm > 0, norm, 1.0)
    beta = jnp.degrees(jnp.arccos(jnp.clip(cosb, -1.0, 1.0)))
    phi = jnp.degrees(jnp.arctan(mu))
    sliding = (phi - beta < eta_deg) & (norm > 0)
    if convention == "syngrasp":
        sliding = sliding | ((beta < eta_deg) & (norm > 0))
    return ~sliding


def _batch_generator(nc, table, free, mask):
    """``(gen, span, count)``: the candidates of the grasps of a batch, ``gen(g, i)`` for
    grasp g and i in [0, span[g]) (``table`` rows, or 3^m over the grasp's ``free``
    contacts), ``count[g]`` of them real candidates.

    Padded contacts (``mask`` False) are detached in every candidate: a table row that
    attaches or slides one is replaced by the all-detached configuration (infeasible, never
    solved) and not counted, so a padded grasp has the candidates of the unpadded one.
    """
    n = mask.shape[0]
    if table is not None:
        valid = jnp.all(mask[:, None, :] | (table[None] == DETACHED), axis=2)  # (n, rows)
        idle = jnp.full((nc,), DETACHED, jnp.int32)
        span = jnp.full((n,), table.shape[0], jnp.int64)
        return ((lambda g, i: jnp.where(valid[g, i], table[i], idle)), span,
                jnp.sum(valid, axis=1).astype(jnp.int64))
    fixed = jnp.where(mask, SLIDING, DETACHED).astype(jnp.int32)
    free = free & mask
    count = jnp.int64(3) ** jnp.sum(free, axis=1).astype(jnp.int64)
    return (lambda g, i: decode_free(i, free[g], fixed[g])), count, count


def _pgr_batch(grasp, params, convention, chunk, table, free, mask, prune, n_dev,
               n_active=None):
    """Best configuration of each grasp of a batch, the candidates split over n_dev devices.

    The sweeps (bands of the V bound) run one after the other; in each, every device
    searches its share of the candidates from the best found so far, and the devices'
    results are merged between sweeps.
    """
    nc = grasp.points.shape[-2]
    n = grasp.points.shape[0]
    found = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,)), _nothing_found())

    # what the sweeps share, once per grasp; the search itself is not differentiated (the
    # gradient of PGR is that of its best configuration, the states held fixed)
    sgrasp, sparams = lax.stop_gradient((grasp, params))
    # per-state tables pay off only when every candidate shares them (one grasp)
    pre = jax.vmap(lambda g, p: _prepare(g, p, convention, tables=n == 1))(sgrasp, sparams)
    if n_active is not None and n > 1:
        pre = with_inverse_stiffness(pre)
    bounds = jax.vmap(_bounds)(pre)
    shared = (pre, bounds, sparams, free, mask, table)
    # H2's dual bound needs a best value first: worth it only past the first round
    dual_bound = (prune and n_active is not None and table is not None
                  and table.shape[0] > FIRST_ROUND)

    def sweep(b, found, d, n_parts, shared):
        pre, bounds, params, free, mask, table = shared
        gen, span, count = _batch_generator(nc, table, free, mask)
        edges = jax.vmap(lambda bd, c: _bands(bd, c, BAND_MIN))(bounds, count)
        return _search(pre, bounds, params, gen, span, chunk, prune, d, n_parts,
                       (edges[:, b], edges[:, b + 1]), found,
                       min(n * chunk, SOLVE_CHUNK if n_active is None else SUB_SOLVE_CHUNK),
                       n_active, dual_bound)

    if n_dev == 1:
        def step(b, found):
            return sweep(b, found, 0, 1, shared)
    else:
        mesh = Mesh(np.array(jax.local_devices()[:n_dev]), ("d",))
        # everything the devices use is an explicit (replicated) input: arrays closed over by
        # the shard_map body break under an enclosing jit of a derivative
        sharded = shard_map(
            lambda d, fd, b, sh: jax.tree_util.tree_map(lambda x: x[None],
                                                        sweep(b, fd, d[0], n_dev, sh)),
            mesh=mesh, in_specs=(P("d"), P(), P(), P()), out_specs=P("d"), check_vma=False)

        def step(b, found):
            counts = ("n_solved", "n_feas", "n_bad")
            fresh = dict(found, **{k: jnp.zeros_like(found[k]) for k in counts})
            merged = jax.vmap(_merge, in_axes=1)(sharded(jnp.arange(n_dev), fresh, b, shared))
            return dict(merged, **{k: found[k] + merged[k] for k in counts})

    found = lax.fori_loop(0, N_BANDS, step, found)

    # the best configurations re-solved differentiably, one compacted solve for the batch
    gen, _, count = _batch_generator(nc, table, free, mask)
    best = jax.vmap(gen)(jnp.arange(n), jnp.where(found["n_solved"] > 0, found["best_i"], 0))
    sol = _solve_per_grasp(grasp, params, best, convention)
    return jax.vmap(_result)(sol, best, count, found["n_solved"], found["n_feas"],
                             found["n_bad"], found["bad_ub"] >= found["best_v"])


def _flatten(grasp: Grasp, params: QualityParams, contact_mask=None):
    """Grasp, params and contact mask with one leading batch axis; padded contacts (mask
    False) get harmless stand-in data (no force, no Jacobian, a unit normal), so that
    whatever a database stores there never reaches a result or a derivative."""
    batch = grasp.batch_shape
    nc = grasp.nc
    n = int(np.prod(batch)) if batch else 1
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[len(batch):]), grasp)
    per = lambda x: jnp.broadcast_to(jnp.asarray(x), batch + (nc,)).reshape(n, nc)  # noqa: E731
    fparams = params.replace(mu=per(params.mu), fmin=per(params.fmin), fmax=per(params.fmax),
                             k=per(params.k))
    if contact_mask is None:
        return flat, fparams, batch, jnp.ones((n, nc), bool)
    mask = check_mask(contact_mask, batch, nc).reshape(n, nc)
    real = mask[:, :, None]
    stiff = jnp.broadcast_to(flat.contact_stiffness, (n, nc, 3))
    flat = flat.replace(
        points=jnp.where(real, flat.points, flat.center[:, None, :]),
        normals=jnp.where(real, flat.normals, jnp.array([0.0, 0.0, 1.0])),
        J=jnp.where(jnp.repeat(mask, 3, axis=1)[:, :, None], flat.J, 0.0),
        contact_stiffness=jnp.where(real, stiff, 1.0),
    )
    return flat, fparams, batch, mask


def check_mask(contact_mask, batch, nc):
    """``contact_mask`` as a boolean array of shape ``batch + (nc,)`` (broadcast), or a
    TypeError / ValueError naming it."""
    m = jnp.asarray(contact_mask)
    if m.dtype != jnp.bool_:
        raise TypeError(f"contact_mask: expected booleans (True = a real contact), got dtype "
                        f"{m.dtype}")
    try:
        return jnp.broadcast_to(m, batch + (nc,))
    except ValueError:
        raise ValueError(f"contact_mask: expected a shape that broadcasts to {batch + (nc,)}, "
                         f"got {m.shape}") from None


def _unflatten(res: QualityResult, batch):
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), res)


def _single_result(sol, states) -> QualityResult:
    """The result of one solved configuration."""
    feasible = sol["feasible"].astype(jnp.int64)
    return _result(sol, states, jnp.int64(1), jnp.int64(1), feasible,
                   (sol["feasible"] & ~sol["good"]).astype(jnp.int64))


def _solve_per_grasp(grasp, params, states, convention):
    """Solve one configuration per grasp of a batch (leading axis), one compacted solve."""
    def setup(g, p, st):
        pre = jax.vmap(lambda a, b: _prepare(a, b, convention, tables=False))(g, p)
        return (pre,) + _setup_block(pre, st, params.rank_rtol, pre_axis=0)

    pre, pb, B, feasible = blocked_map(lambda a: setup(*a), (grasp, params, states))
    res = minimize_batch(pb, rtol=params.newton_rtol, max_steps=params.max_steps)
    return jax.vmap(_finalize)(pre, pb, B, feasible, res)


def _quality_many(grasp, params, states, convention):
    """Quality of one configuration per grasp, a batch (leading axis), one compacted solve."""
    sol = _solve_per_grasp(grasp, params, states, convention)
    return jax.vmap(_single_result)(sol, states)


def _chunked(grasp, params, states, convention, chunk):
    """:func:`_quality_many` in chunks of ``chunk`` grasps (``lax.map`` over chunks)."""
    n = grasp.points.shape[0]
    if n <= chunk:
        return _quality_many(grasp, params, states, convention)
    out = lax.map(lambda gps: _quality_many(*gps, convention),
                  split((grasp, params, states), chunk))
    return unsplit(out, n)


@functools.partial(jax.jit, static_argnames=("convention", "chunk", "n_dev"))
def _quality_batched(grasp, params, states, convention, chunk, n_dev=1):
    """One configuration per grasp for a batch of grasps, split over ``n_dev`` devices."""
    n = grasp.points.shape[0]
    n_dev = min(n_dev, n)
    if n_dev == 1:
        return _chunked(grasp, params, states, convention, chunk)
    per = -(-n // n_dev)  # grasps per device
    mesh = Mesh(np.array(jax.local_devices()[:n_dev]), ("d",))
    sharded = shard_map(
        lambda g, p, st: jax.tree_util.tree_map(
            lambda x: x[None], _chunked(*jax.tree_util.tree_map(lambda x: x[0], (g, p, st)),
                                        convention, min(chunk, per))),
        mesh=mesh, in_specs=P("d"), out_specs=P("d"), check_vma=False)
    return unsplit(sharded(*split((grasp, params, states), per)), n)


def _all_attached(mask):
    """Every real contact attached, padded ones detached."""
    return jnp.where(mask, ATTACHED, DETACHED).astype(jnp.int32)


@functools.partial(jax.jit,
                   static_argnames=("convention", "chunk", "prune", "n_dev", "n_active"))
def _pgr_table(grasp, params, table, mask, convention, chunk, prune, n_dev, n_active=None):
    """The search over the rows of ``table``; ``n_active``: the most non-detached contacts of
    a row (H2: h), or None."""
    free = jnp.zeros(grasp.points.shape[:2], bool)
    return _pgr_batch(grasp, params, convention, chunk, table, free, mask, prune, n_dev,
                      n_active)


@functools.partial(jax.jit, static_argnames=("convention", "chunk", "prune", "n_dev"))
def _pgr_enumerate(grasp, params, free, mask, convention, chunk, prune, n_dev):
    # exact (all free) and H1 (free mask from the PCR forces) share this compiled search
    return _pgr_batch(grasp, params, convention, chunk, None, free, mask, prune, n_dev)


def _n_devices(devices):
    available = len(jax.local_devices())
    if devices is None:
        return available
    if int(devices) != devices or not 1 <= devices <= available:
        raise ValueError(f"devices: expected an integer in [1, {available}] (the local "
                         f"devices), got {devices!r}")
    return int(devices)


def _check_common(grasp, params, convention):
    require_float64()
    if not isinstance(grasp, Grasp):
        raise TypeError(f"grasp: expected a jaxgrasp.Grasp, got {type(grasp).__name__}")
    if params is None:
        params = QualityParams()
    if not isinstance(params, QualityParams):
        raise TypeError(f"params: expected a jaxgrasp.QualityParams, got {type(params).__name__}")
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    _check_param_values(params)
    return params


def _check_param_values(params: QualityParams):
    """Refuse impossible parameters (only where the values are concrete, not traced)."""
    leaves = (params.mu, params.fmin, params.fmax, params.k)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    p = dict(zip(("mu", "fmin", "fmax", "k"), (np.asarray(x) for x in leaves)))
    for name, rule, what in PARAM_RULES:
        if not np.all(rule(p)):
            extra = f", fmin={p['fmin']}" if name == "fmax" else ""
            raise ValueError(f"params.{name}: expected {what}, got {p[name]}{extra}")


def pcr(grasp: Grasp, params: QualityParams | None = None, *, convention: str = "paper",
        chunk: int = 1024, devices: int | None = None, contact_mask=None):
    """Return the Potential Contact Robustness: every contact attached (Eq. (12)).

    ``PCR = 1 / min_y V(-G_K^R w + E y)``, 0 when ``K^(1/2) G^T`` has rank < 6.
    Differentiable (``jax.grad``, ``jit``, ``vmap``) in every float field of the grasp and
    the params, by implicit differentiation at the optimum (docs/gradients.md).

    Args:
      grasp: a Grasp, optionally with leading batch axes.
      params: QualityParams (default mu 0.8, fmin 1, fmax 30, k 1e-3).
      convention: "paper" or "syngrasp" (only matters for stiffness that is not isotropic).
      chunk: grasps per compacted Newton batch when the grasp is batched.
      devices: how many local devices share a batch of grasps (default: all of them).
      contact_mask: optional (..., nc) bools, False for padding: a grasp stored with fewer
        real contacts than nc (a database padded to a common nc). Padded contacts are
        detached in every configuration and counted nowhere, whatever data they hold, so
        the result equals that of the unpadded grasp and mixed batches share one program.

    Returns:
      A :class:`QualityResult` (batched like the grasp).

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(3))
      >>> r = jaxgrasp.pcr(g)
      >>> round(float(r.value), 4), int(r.status)
      (24.7509, 0)
    """
    params = _check_common(grasp, params, convention)
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    flat, fparams, batch, mask = _flatten(grasp, params, contact_mask)
    return _unflatten(stored_program(_quality_batched, (flat, fparams, _all_attached(mask)),
                                     convention=convention, chunk=int(chunk),
                                     n_dev=_n_devices(devices)), batch)


def pgr(
    grasp: Grasp,
    params: QualityParams | None = None,
    *,
    method: str = "exact",
    h: int = 3,
    eta_deg: float = 1.0,
    convention: str = "paper",
    chunk: int = 1024,
    allow_large: bool = False,
    prune: bool = True,
    devices: int | None = None,
    contact_mask=None,
):
    """Return the Potential Grasp Robustness: the best PCR over contact-state configurations.

    Each contact is attached (1), sliding with normal force only (2) or detached (3)
    (Pozzi et al. 2017, Sec. III-B, Eq. (13)). Configurations are searched on the device in
    rounds with a running best per grasp (ties: the first in MATLAB ``permn`` / ``nchoosek``
    order); a batch of grasps shares one work queue.
    Under ``jax.grad`` the search is not differentiated: the gradient is that of the best
    configuration's quality, its states held fixed (see also :func:`pgr_smooth`).

    Args:
      grasp: a Grasp, optionally batched.
      params: QualityParams.
      method: "exact" (all 3^nc), "h1" (contacts whose PCR force is within ``eta_deg`` of the
        friction-cone boundary are fixed sliding, the others run over all 3 states) or "h2"
        (h attached contacts, the others detached: C(nc, h) configurations).
      h: attached contacts of H2.
      eta_deg: angular margin of H1, degrees.
      convention: "paper" (sliding force along the true normal, H1 rule of the paper) or
        "syngrasp" (SynGrasp 2.2: world-z sliding force; H1 also fixes forces within
        ``eta_deg`` of the normal).
      chunk: the most candidates a grasp adds to one round of its search (its first round
        takes ``FIRST_ROUND``, each next one twice as many). The candidates of all the
        grasps of a batch form one queue, solved together in Newton batches of
        ``SOLVE_CHUNK``; a grasp's result does not depend on the other grasps of its batch.
      allow_large: permit exact enumeration above ``EXACT_NC_LIMIT`` contacts.
      prune: skip the configurations whose lower bound on V shows they cannot beat the best
        found so far (H2 also uses a dual bound from the best so far, docs/model.md; exact:
        the result is the same; ``n_solved`` counts what was solved).
      devices: how many local devices share the candidates (default: all of them).
      contact_mask: optional (..., nc) bools, False for padding: a grasp stored with fewer
        real contacts than nc (a database padded to a common nc). Padded contacts are
        detached in every configuration and counted nowhere, whatever data they hold, so
        the result (``n_configurations`` included) equals that of the unpadded grasp and
        mixed batches share one program.

    Returns:
      A :class:`QualityResult` of the best configuration.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(4))
      >>> r = jaxgrasp.pgr(g, convention="syngrasp")
      >>> round(float(r.value), 4), r.states.tolist()
      (31.1311, [1, 1, 3, 1])
    """
    params = _check_common(grasp, params, convention)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    nc = grasp.nc
    if method == "h2" and (int(h) != h or not 1 <= h <= nc):
        raise ValueError(f"h: expected an integer in [1, nc={nc}], got {h!r}")
    if method == "exact" and nc > EXACT_NC_LIMIT and not allow_large:
        raise ValueError(
            f"method='exact' with nc={nc} contacts means 3^{nc} = {3**nc:.3g} "
            f"configurations; above nc={EXACT_NC_LIMIT} pass allow_large=True, or use "
            "method='h1' or 'h2'"
        )
    if not eta_deg > 0:
        raise ValueError(f"eta_deg: expected a positive angle in degrees, got {eta_deg!r}")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    n_dev = _n_devices(devices)
    flat, fparams, batch, mask = _flatten(grasp, params, contact_mask)
    n = flat.points.shape[0]
    if method == "h2":
        table = jnp.asarray(h2_configurations(nc, int(h)))
        # each H2 candidate is solved on its h attached contacts (the others are detached)
        res = stored_program(_pgr_table, (flat, fparams, table, mask), convention=convention,
                             chunk=min(int(chunk), table.shape[0]), prune=bool(prune),
                             n_dev=n_dev, n_active=int(h) if h < nc else None)
    else:
        if method == "exact":
            free = jnp.ones((n, nc), bool)
        else:
            pcr_res = stored_program(_quality_batched, (flat, fparams, _all_attached(mask)),
                                     convention=convention, chunk=1024, n_dev=n_dev)
            lam = pcr_res.lam.reshape(n, nc, 3)
            free = h1_free_contacts(lam, flat.normals, fparams.mu, convention, float(eta_deg))
            if not isinstance(free, jax.core.Tracer):
                # the PCR's output is sharded over the devices; uncommitted like the exact
                # search's inputs, H1 shares its compiled program
                free = jnp.asarray(jax.device_get(free))
        res = stored_program(_pgr_enumerate, (flat, fparams, free, mask),
                             convention=convention, chunk=min(int(chunk), 3**nc),
                             prune=bool(prune), n_dev=n_dev)
    return _unflatten(res, batch)


#: above this many contacts the exact smooth PGR (it solves every one of the 3^nc
#: configurations, differentiably) needs ``allow_large=True``
SMOOTH_NC_LIMIT = 10


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SmoothResult:
    """Result of :func:`pgr_smooth` (leaves carry the grasp's batch axes).

    Attributes:
      value: ``T log sum_c exp(Q_c / T)`` over the feasible, converged configurations c
        (0 when there is none); ``max_c Q_c <= value <= max_c Q_c + T log n_used``.
      max_value: ``max_c Q_c`` over the same configurations: the PGR of the method.
      n_used: configurations in the sum (feasible and converged).
      n_unconverged: feasible configurations left out because their solve did not converge
        (the value is then not the model's; 0 in every test grasp).
    """

    value: jax.Array
    max_value: jax.Array
    n_used: jax.Array
    n_unconverged: jax.Array


def all_configurations(nc: int) -> np.ndarray:
    """(3^nc, nc) every contact-state configuration, in MATLAB ``permn`` order."""
    digits = np.indices((3,) * nc).reshape(nc, -1).T
    return (digits + 1).astype(np.int32)


@functools.partial(jax.jit, static_argnames=("convention", "chunk"))
def _smooth_batch(grasp, params, table, temperature, convention, chunk):
    m, nc = table.shape
    parts = -(-m // chunk)
    pad = jnp.full((parts * chunk - m, nc), DETACHED, jnp.int32)  # infeasible: left out
    blocks = jnp.concatenate([table, pad]).reshape(parts, chunk, nc)

    def one(g, p, T):
        pre = _prepare(g, p, convention, tables=False)

        @jax.checkpoint  # keep only the chunk's inputs for the backward pass
        def part(states):
            sol = _solve_many(pre, states, p)
            return sol["value"], sol["good"], sol["feasible"] & ~sol["good"]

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

    return jax.vmap(one)(grasp, params, temperature)


def pgr_smooth(grasp: Grasp, params: QualityParams | None = None, *, temperature,
               method: str = "exact", h: int = 3, convention: str = "paper",
               chunk: int = 1024, allow_large: bool = False) -> SmoothResult:
    """Return a smooth PGR: a log-sum-exp over the configurations at ``temperature``.

    ``T log sum_c exp(Q_c / T)`` with Q_c the quality of configuration c (every one of the
    3^nc for ``method="exact"``, the C(nc, h) of H2 for ``"h2"``), over the feasible ones.
    It lies between the PGR and the PGR + ``T log n``, tends to the PGR as T -> 0, and its
    gradient is defined everywhere (a softmax-weighted mean of the configurations'
    gradients; the exact PGR's gradient jumps when its best configuration changes). Every
    configuration is solved (no pruning), so this is for nc up to about 10.

    Args:
      grasp: a Grasp, optionally batched. params: QualityParams.
      temperature: T > 0, in units of the quality (a scalar or one per grasp).
      method: "exact" or "h2". h: attached contacts of H2.
      convention: "paper" or "syngrasp". chunk: configurations per vmapped solve.
      allow_large: permit ``method="exact"`` above ``SMOOTH_NC_LIMIT`` contacts.

    Returns:
      A :class:`SmoothResult`.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(4))
      >>> r = jaxgrasp.pgr_smooth(g, temperature=0.1, convention="syngrasp")
      >>> round(float(r.max_value), 4), bool(r.max_value <= r.value)
      (31.1311, True)
    """
    params = _check_common(grasp, params, convention)
    nc = grasp.nc
    if method == "exact":
        if nc > SMOOTH_NC_LIMIT and not allow_large:
            raise ValueError(
                f"method='exact' with nc={nc}: the smooth PGR solves all 3^{nc} = {3**nc:.3g} "
                f"configurations; above nc={SMOOTH_NC_LIMIT} pass allow_large=True, or use "
                "method='h2'")
        table = all_configurations(nc)
    elif method == "h2":
        if int(h) != h or not 1 <= h <= nc:
            raise ValueError(f"h: expected an integer in [1, nc={nc}], got {h!r}")
        table = h2_configurations(nc, int(h))
    else:
        raise ValueError(f"method: expected 'exact' or 'h2', got {method!r}")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    if not isinstance(temperature, jax.core.Tracer) and not np.all(np.asarray(temperature) > 0):
        raise ValueError(f"temperature: expected a positive value, got {temperature!r}")
    flat, fparams, batch, _ = _flatten(grasp, params)
    n = flat.points.shape[0]
    T = jnp.broadcast_to(jnp.asarray(temperature, jnp.float64), batch).reshape(n)
    res = _smooth_batch(flat, fparams, jnp.asarray(table), T, convention,
                        min(int(chunk), table.shape[0]))
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), res)


def _check_states(states, grasp: Grasp):
    st = np.asarray(states)
    shape = grasp.batch_shape + (grasp.nc,)
    if st.shape not in (shape, (grasp.nc,)):
        raise ValueError(f"states: expected shape {shape} (or ({grasp.nc},)), got {st.shape}")
    if not np.all(np.isin(st, (ATTACHED, SLIDING, DETACHED))):
        raise ValueError("states: every entry must be 1 (attached), 2 (sliding) or 3 (detached)")
    return jnp.broadcast_to(jnp.asarray(st, jnp.int32), shape)


def configuration_quality(grasp: Grasp, states, params: QualityParams | None = None, *,
                          convention: str = "paper", chunk: int = 1024,
                          devices: int | None = None, contact_mask=None) -> QualityResult:
    """Return the quality ``1 / min_y V`` of one contact-state configuration.

    Args:
      grasp: a Grasp, optionally batched.
      states: (nc,) or (..., nc) ints, 1 attached, 2 sliding, 3 detached.
      params: QualityParams.
      convention: "paper" or "syngrasp".
      chunk: grasps per compacted Newton batch when the grasp is batched.
      devices: how many local devices share a batch of grasps (default: all of them).
      contact_mask: optional (..., nc) bools, False for padded contacts: they are detached
        whatever ``states`` says (see :func:`pcr`).

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(4))
      >>> r = jaxgrasp.configuration_quality(g, [1, 1, 3, 1], convention="syngrasp")
      >>> round(float(r.value), 4)
      31.1311
    """
    params = _check_common(grasp, params, convention)
    states = _check_states(states, grasp)
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    flat, fparams, batch, mask = _flatten(grasp, params, contact_mask)
    n = flat.points.shape[0]
    states = jnp.where(mask, states.reshape(n, grasp.nc), DETACHED).astype(jnp.int32)
    res = _quality_batched(flat, fparams, states, convention, int(chunk), _n_devices(devices))
    return _unflatten(res, batch)


@functools.partial(jax.jit, static_argnames=("convention", "rank_rtol"))
def _basis_one(grasp, states, convention, rank_rtol):
    pb, _, feasible = _setup(_prepare(grasp, QualityParams(), convention, tables=False),
                             states, rank_rtol)
    return pb.f0, pb.E, pb.ycols, feasible


def internal_force_basis(grasp: Grasp, states, *, convention: str = "paper",
                         rank_rtol: float = QualityParams.rank_rtol):
    """Return the controllable internal forces of one configuration of one grasp.

    Args:
      grasp: an unbatched Grasp. states: (nc,) contact states.
      convention: "paper" or "syngrasp". rank_rtol: relative rank tolerance.

    Returns:
      ``(f0, E, rank, feasible)``: the particular reduced force (3 nc,) ``-G_K^R w``, the
      orthonormal basis E (3 nc, rank) in reduced coordinates (per contact the components
      of its selection basis), its rank, and whether ``K^(1/2) G^T`` has rank 6.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(5))
      >>> f0, E, rank, feasible = jaxgrasp.internal_force_basis(
      ...     g, [3, 3, 1, 1, 2], convention="syngrasp")
      >>> rank, feasible
      (1, True)
    """
    _check_common(grasp, QualityParams(), convention)
    if grasp.batch_shape:
        raise ValueError(f"grasp: expected an unbatched grasp, got batch shape {grasp.batch_shape}")
    states = _check_states(states, grasp)
    f0, E, ycols, feasible = _basis_one(grasp, states, convention, float(rank_rtol))
    cols = np.asarray(ycols)
    return f0, E[:, cols], int(cols.sum()), bool(feasible)
