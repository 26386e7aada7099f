"""The configuration search: the candidates of a batch of grasps as one work queue.

Each grasp screens its own candidates in index order (:func:`screen_bound`), the survivors
of all the grasps are solved together (:mod:`jaxgrasp._configuration`), and each grasp keeps
its best (:class:`Found`). :func:`bands` cuts an exact search into sweeps of increasing
bound, and :func:`merge` joins the results of the devices that share a sweep.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._batching import take
from jaxgrasp._configuration import solve_gathered, solve_many
from jaxgrasp._cost import least_terms
from jaxgrasp._dual import bound_of, dual_bound_terms, least_terms_point, multiplier
from jaxgrasp._prepare import Prepared, active_first
from jaxgrasp._result import upper_estimate
from jaxgrasp._states import ATTACHED, DETACHED, SLIDING

#: configurations per compacted Newton batch when the candidates of several grasps share
#: one queue (as the chunk of a single grasp's search)
SOLVE_CHUNK = 1024
#: the same for H2's sub-problems (at most h non-detached contacts): they are so small that
#: a larger Newton batch amortises the per-operation cost of each step, where full problems
#: in such a batch would leave the cache (docs/performance.md)
SUB_SOLVE_CHUNK = 4096

#: candidates per grasp in its first round (before it has a best value); each later round
#: takes twice as many, up to the chunk
FIRST_ROUND = 32

#: a grasp with more candidates than this is searched in ``N_BANDS`` sweeps
BAND_MIN = 4 * FIRST_ROUND

#: sweeps of the exact search, in increasing order of the V bound: the best configurations
#: have low bounds, so the early sweeps find a best V that prunes most of the later ones
N_BANDS = 4


class Found(NamedTuple):
    """Each grasp's search so far (every field (n,) for n grasps)."""

    best_v: jax.Array  # the best value found (-inf: none yet)
    best_i: jax.Array  # its candidate index (ties: the lowest)
    n_solved: jax.Array  # candidates solved
    n_feas: jax.Array  # of which feasible
    n_unconv: jax.Array  # of which feasible but not converged
    unconv_ub: jax.Array  # the largest value an unconverged one could still reach

    @staticmethod
    def nothing(n: int) -> "Found":
        """n grasps with nothing found yet."""
        zero = jnp.zeros((n,), jnp.int64)
        return Found(best_v=jnp.full((n,), -jnp.inf, jnp.float64),
                     best_i=jnp.full((n,), jnp.iinfo(jnp.int64).max, jnp.int64),
                     n_solved=zero, n_feas=zero, n_unconv=zero,
                     unconv_ub=jnp.full((n,), -jnp.inf, jnp.float64))


@dataclasses.dataclass(frozen=True)
class SearchOptions:
    """How a search runs (static: part of the compiled program).

    ``chunk``: the most candidates a grasp adds to a round; ``prune``: skip the candidates
    whose bound exceeds the grasp's best V; ``solve_chunk``: configurations per Newton batch;
    ``n_active``: the most non-detached contacts of a candidate (H2's h: each is solved on
    those only), or None; ``dual_bound``: with ``n_active``, also prune by the dual bound of
    each grasp's best so far (:mod:`jaxgrasp._dual`).
    """

    chunk: int
    prune: bool
    solve_chunk: int
    n_active: int | None = None
    dual_bound: bool = False


class Candidates(NamedTuple):
    """The candidates of a batch of n grasps: ``gen(g, i)`` is the (nc,) configuration i of
    grasp g, for i in [0, span[g]); ``count[g]`` of them are real (the others are the
    all-detached configuration, never solved)."""

    gen: Callable
    span: jax.Array
    count: jax.Array


class _Queue(NamedTuple):
    """The state of :func:`search`'s rounds; the dual bound terms are None without it."""

    found: Found
    idx: jax.Array  # (n, chunk) each grasp's candidates for the next round
    n: jax.Array  # (n,) how many of them
    cursor: jax.Array  # (n,) where each grasp's screening goes on
    rounds: jax.Array
    psi: jax.Array | None
    offset: jax.Array | None
    f_dual: jax.Array | None


def least_bounds(pre: Prepared):
    """Per contact, the least barrier terms attached and sliding (see :func:`least_terms`)."""
    return least_terms(pre.mu, pre.fmin, pre.fmax, pre.k)


def screen_bound(states, least_att, least_sl):
    """Whether a configuration can be feasible (>= 6 force components) and its V bound."""
    att = states == ATTACHED
    sl = states == SLIDING
    possible = 3 * jnp.sum(att) + jnp.sum(sl) >= 6
    lb = (jnp.sum(jnp.where(att, least_att, 0.0)) + jnp.sum(jnp.where(sl, least_sl, 0.0)))
    return possible, lb / jnp.maximum(jnp.sum(att | sl), 1)


def bands(bounds, count, block):
    """Edges of the bound bands: evenly spaced between the least and the largest bound.

    ``bounds`` is :func:`least_bounds` of the grasp. A search of at most one block of
    candidates gets one band (all of them at once).
    """
    least_att, least_sl = bounds
    inner = jnp.linspace(jnp.min(least_sl), jnp.max(least_att), N_BANDS + 1)[1:-1]
    inner = jnp.where(count > block, inner, jnp.inf)
    return jnp.concatenate([jnp.array([-jnp.inf]), inner, jnp.array([jnp.inf])])


def merge(parts: Found) -> Found:
    """Combine the :func:`search` results of one grasp's parts (leading axis): best value,
    then the first index; counts add up."""
    v, i = parts.best_v, parts.best_i
    top = jnp.max(v)
    first = jnp.min(jnp.where(v == top, i, jnp.iinfo(jnp.int64).max))
    return Found(best_v=top, best_i=first, n_solved=jnp.sum(parts.n_solved),
                 n_feas=jnp.sum(parts.n_feas), n_unconv=jnp.sum(parts.n_unconv),
                 unconv_ub=jnp.max(parts.unconv_ub))


def search(pre: Prepared, bounds, params, candidates: Candidates, band, found: Found,
           opts: SearchOptions, part=0, n_parts: int = 1) -> Found:
    """Search the candidates of a batch of grasps as one work queue.

    The candidates whose V bound lies in ``band = (lo, hi)`` (each (n,)) are searched. Part
    ``part`` of ``n_parts`` takes the indices ``part + n_parts * j``. Each grasp screens its
    own candidates in index order: one with fewer than six force components is infeasible,
    one whose lower bound on V (:func:`screen_bound`) lies outside its band belongs to
    another sweep and, with ``opts.prune``, one whose bound exceeds the grasp's best V so far
    cannot be better; none of them is solved. The survivors fill a buffer of up to
    ``opts.chunk`` indices per grasp (``FIRST_ROUND`` in its first round, twice as many in
    each next one, so that the best value found early prunes the rest). A round solves the
    buffers of all grasps together, compacted into Newton batches of ``opts.solve_chunk``
    configurations (padding is solved only in the last one; a single grasp's buffer is a
    prefix, solved in batches of ``opts.solve_chunk`` too), then updates each grasp's best
    and refills its buffer. A grasp's search therefore depends on its own data only: the
    same candidates are solved, with the same result, as when it is searched alone.
    ``pre`` carries the per-state tables only when the batch has one grasp (shared by every
    candidate); otherwise each candidate's grasp is gathered (its non-detached contacts only
    when ``opts.n_active`` bounds their number, see :func:`solve_gathered`).

    ``bounds`` is :func:`least_bounds` of ``pre`` (batched); ``found`` is the search so far;
    ties keep the lowest index (the enumeration order).

    With ``opts.dual_bound`` and ``opts.n_active`` (H2: every candidate attaches
    ``n_active`` contacts and detaches the rest), a grasp whose best value improves in a
    round that leaves candidates to screen also gets the dual bound of its new best, and the
    pruning uses the larger of the two bounds, both valid: the same best is found with fewer
    solves. The bands stay those of the screen's own bound, which does not change during the
    search, so that every candidate belongs to exactly one band.
    """
    gen, span = candidates.gen, candidates.span
    chunk, prune, solve_chunk = opts.chunk, opts.prune, opts.solve_chunk
    n_active = opts.n_active
    n = span.shape[0]
    nc = pre.mu.shape[-1]
    dual = n_active is not None and opts.dual_bound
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
        possible, lb = screen_bound(states, least_att[g], least_sl[g])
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
        out = (sol.value, sol.feasible, sol.good, upper_estimate(sol))
        if not dual:
            return out
        lam = sol.lam.reshape(states.shape[0], -1, 3)
        if lam.shape[1] != h:  # solved on all its contacts: take the attached ones
            lam = jnp.take_along_axis(lam, active_first(states, h)[:, :, None], axis=1)
        return out + (lam,)

    def solve(idx, taken):
        """:func:`outputs` of the taken slots, each (n, chunk, ...)."""
        if n == 1:
            return tuple(x[None] for x in solve_single(idx[0], taken[0]))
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
            sol = solve_gathered(pre, g, states, params, n_active)
            dst = jnp.where(ok, src, size)
            out = tuple(o.at[dst].set(x, mode="drop")
                        for o, x in zip(out, outputs(sol, states)))
            return j + 1, out

        _, out = lax.while_loop(lambda c: c[0] * solve_chunk < total, body,
                                (jnp.int64(0), out))
        return tuple(x.reshape((n, chunk) + x.shape[1:]) for x in out)

    def solve_single(idx, taken):
        """:func:`outputs` of the one grasp's taken slots (a prefix of ``idx``), each (chunk,
        ...), solved in batches of ``solve_chunk``: a round costs the batches it fills, not
        the whole buffer."""
        pre0 = take(pre, 0)

        def part(ids, ok):
            states = jax.vmap(lambda i: gen(0, i))(jnp.where(ok, ids, 0))
            states = jnp.where(ok[:, None], states, idle)
            return outputs(solve_many(pre0, states, params), states)

        if solve_chunk >= chunk:
            return part(idx, taken)
        total = jnp.sum(taken)
        out = (jnp.zeros(chunk), jnp.zeros(chunk, bool), jnp.zeros(chunk, bool), jnp.zeros(chunk))
        if dual:
            out += (jnp.zeros((chunk, h, 3)),)

        def body(c):
            j, out = c
            rows = j * solve_chunk + jnp.arange(solve_chunk, dtype=jnp.int64)
            ok = rows < total
            dst = jnp.where(ok, rows, chunk)
            new = part(idx[jnp.minimum(rows, chunk - 1)], ok)
            return j + 1, tuple(o.at[dst].set(x, mode="drop") for o, x in zip(out, new))

        return lax.while_loop(lambda c: c[0] * solve_chunk < total, body, (jnp.int64(0), out))[1]

    def dual_terms(c, better, ij, lam):
        """Each grasp's ``(psi, offset)``, renewed from its new best where it improved in a
        round that leaves candidates to screen."""
        renew = better & (c.cursor < n_mine)

        def update(_):
            sub = active_first(jax.vmap(gen)(grasps, ij), h)  # (n, h) its contacts
            at = (grasps[:, None], sub)
            Gs = jnp.moveaxis(pre.G_blocks[grasps[:, None], :, sub], 2, 1)
            nu = jax.vmap(multiplier)(Gs, lam, pre.normals[at], pre.mu[at], pre.fmin[at],
                                      pre.fmax[at], pre.k[at])
            # warm started from the minimisers of the grasp's previous multiplier
            def terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, f0):
                return dual_bound_terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, h, f0)

            psi, offset, f_new = jax.vmap(terms)(pre.G_blocks, pre.normals, pre.w, pre.mu,
                                                 pre.fmin, pre.fmax, pre.k, nu, c.f_dual)
            return (jnp.where(renew[:, None], psi, c.psi),
                    jnp.where(renew, offset, c.offset),
                    jnp.where(renew[:, None, None], f_new, c.f_dual))

        return lax.cond(jnp.any(renew), update,
                        lambda _: (c.psi, c.offset, c.f_dual), None)

    def cond(c):
        return jnp.any(c.n > 0)

    def body(c):
        idx, nb, f = c.idx, c.n, c.found
        taken = slots[None, :] < nb[:, None]
        value, feasible, good, upper, *lam = solve(idx, taken)
        v = jnp.where(taken, value, -jnp.inf)
        j = jnp.argmax(v, axis=1)  # the first of each grasp's best: the lowest index
        vj, ij = v[grasps, j], idx[grasps, j]
        better = (nb > 0) & ((vj > f.best_v) | ((vj == f.best_v) & (ij < f.best_i)))
        unconv = taken & feasible & ~good
        best_v = jnp.where(better, vj, f.best_v)
        rounds = c.rounds + 1
        psi = offset = f_dual = None
        if dual:
            psi, offset, f_dual = dual_terms(c, better & (vj > 0), ij, lam[0][grasps, j])
        nxt, n_nxt, cursor = fill(grasps, c.cursor, v_limit(best_v), quota(rounds), psi,
                                  offset)
        found = Found(
            best_v=best_v, best_i=jnp.where(better, ij, f.best_i),
            n_solved=f.n_solved + nb,
            n_feas=f.n_feas + jnp.sum(taken & feasible, axis=1),
            n_unconv=f.n_unconv + jnp.sum(unconv, axis=1),
            unconv_ub=jnp.maximum(f.unconv_ub,
                                  jnp.max(jnp.where(unconv, upper, -jnp.inf), axis=1)))
        return _Queue(found=found, idx=nxt, n=n_nxt, cursor=cursor, rounds=rounds, psi=psi,
                      offset=offset, f_dual=f_dual)

    # rounds start small only while a grasp has no best value yet
    rounds = jnp.where(found.best_v > 0, 32, 0).astype(jnp.int64)
    psi = offset = f_dual = None
    if dual:
        # no dual bound yet: -inf (the screen's own bound alone); the first multiplier's
        # Newton solves start at the point of the least terms
        psi, offset = jnp.zeros((n, nc)), jnp.full((n,), -jnp.inf)
        f_dual = jax.vmap(least_terms_point)(pre.normals, pre.fmin, pre.fmax)
    idx, nb, cursor = fill(grasps, jnp.zeros(n, jnp.int64), v_limit(found.best_v),
                           quota(rounds), psi, offset)
    out = lax.while_loop(cond, body, _Queue(found=found, idx=idx, n=nb, cursor=cursor,
                                            rounds=rounds, psi=psi, offset=offset,
                                            f_dual=f_dual))
    return out.found
