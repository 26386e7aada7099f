"""The configuration search: the candidates of a batch of grasps as one work queue.

Each grasp screens its own candidates in index order (:func:`screen_bound`), the survivors
of all the grasps are solved together (:mod:`jaxgrasp._configuration`), and each grasp keeps
its best (:class:`Found`). :func:`bands` cuts an exact search into sweeps of increasing
bound, and :func:`merge` joins the results of the devices that share a sweep.

One sweep (:func:`search`) is a loop over one typed state, the :class:`Queue`:
:func:`init` fills each grasp's buffer with its first survivors, :func:`step` solves the
buffers of all the grasps together, keeps each grasp's best and refills the buffers, and
:func:`done` says that no buffer holds a candidate. What the rounds of a sweep share (the
prepared grasps, their candidates, the band, the options) is its :class:`Sweep`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._batching import take
from jaxgrasp._configuration import solve_gathered, solve_many
from jaxgrasp._cost import least_terms
from jaxgrasp._dual import bound_of, dual_bound_terms, least_terms_point, multiplier
from jaxgrasp._params import QualityParams
from jaxgrasp._prepare import Prepared
from jaxgrasp._result import Solution, upper_estimate
from jaxgrasp._states import ATTACHED, DETACHED, SLIDING, active_first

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


class Bounds(NamedTuple):
    """Per contact, the least barrier terms of V attached and sliding, (..., nc) each
    (:func:`least_bounds`): the terms of the screen's lower bound on V."""

    attached: jax.Array
    sliding: jax.Array


class Band(NamedTuple):
    """Each grasp's interval ``[lo, hi)`` of the V bound that a sweep searches, (n,) each."""

    lo: jax.Array
    hi: jax.Array


class Buffers(NamedTuple):
    """Each grasp's candidates for the next round (n grasps)."""

    idx: jax.Array  # (n, chunk) their indices, the first ``count`` of each row in use
    count: jax.Array  # (n,) how many
    cursor: jax.Array  # (n,) where each grasp's screening goes on


class DualTerms(NamedTuple):
    """Each grasp's dual bound of its best so far (:func:`jaxgrasp._dual.bound_of`): ``psi``
    (n, nc) and ``offset`` (n,) (-inf: no bound yet), and ``f`` (n, nc, 3), the minimisers
    of its last multiplier's terms, where the next multiplier's Newton solves start."""

    psi: jax.Array
    offset: jax.Array
    f: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Queue:
    """The state of a sweep's rounds; ``dual`` is None without the dual bound."""

    found: Found
    buffers: Buffers
    rounds: jax.Array  # (n,) rounds so far (32 for a grasp that starts with a best value)
    dual: DualTerms | None


class Solved(NamedTuple):
    """What a round keeps of each solved candidate (leading axes (n, chunk))."""

    value: jax.Array
    feasible: jax.Array
    good: jax.Array
    upper: jax.Array  # the value it could still reach (:func:`upper_estimate`)
    lam: jax.Array | None  # (..., h, 3) world forces of its attached contacts (dual bound)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """What the rounds of one :func:`search` share (built while tracing; not a pytree).

    ``pre``, ``bounds``: the prepared grasps (leading axis n) and their :class:`Bounds`;
    ``part`` of ``n_parts``: the candidates ``part + n_parts * j`` are this search's;
    ``n_part`` (n,): how many of each grasp's; ``block``: candidates screened at once.
    """

    pre: Prepared
    bounds: Bounds
    params: QualityParams
    candidates: Candidates
    band: Band
    opts: SearchOptions
    part: jax.Array | int
    n_parts: int
    n_part: jax.Array
    block: int
    all_detached: jax.Array  # (nc,) the padding of a buffer: no force, nothing to solve
    slots: jax.Array  # (chunk,) 0, 1, ...
    grasps: jax.Array  # (n,) 0, 1, ...

    @property
    def n(self) -> int:
        return self.candidates.span.shape[0]

    @property
    def adds(self) -> int:
        """The most survivors a screened block adds."""
        return min(self.block, self.opts.chunk)

    @property
    def dual(self) -> bool:
        return self.opts.n_active is not None and self.opts.dual_bound

    @property
    def h(self) -> int:
        """The attached contacts of a candidate whose forces a round keeps (1: none)."""
        return self.opts.n_active if self.dual else 1


def least_bounds(pre: Prepared) -> Bounds:
    """Per contact, the least barrier terms attached and sliding (see :func:`least_terms`)."""
    return Bounds(*least_terms(pre.mu, pre.fmin, pre.fmax, pre.k))


def screen_bound(states, least_att, least_sl):
    """Whether a configuration can be feasible (>= 6 force components) and its V bound."""
    att = states == ATTACHED
    sl = states == SLIDING
    possible = 3 * jnp.sum(att) + jnp.sum(sl) >= 6
    lb = (jnp.sum(jnp.where(att, least_att, 0.0)) + jnp.sum(jnp.where(sl, least_sl, 0.0)))
    return possible, lb / jnp.maximum(jnp.sum(att | sl), 1)


def bands(bounds: Bounds, count, block):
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


def search(pre: Prepared, bounds: Bounds, params, candidates: Candidates, band: Band,
           found: Found, opts: SearchOptions, part=0, n_parts: int = 1) -> Found:
    """Search the candidates of a batch of grasps as one work queue.

    The candidates whose V bound lies in ``band`` are searched. Part ``part`` of
    ``n_parts`` takes the indices ``part + n_parts * j``. Each grasp screens its own
    candidates in index order: one with fewer than six force components is infeasible,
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
    sw = sweep(pre, bounds, params, candidates, band, opts, part, n_parts)
    queue = lax.while_loop(lambda q: ~done(q), functools.partial(step, sw), init(sw, found))
    return queue.found


def sweep(pre: Prepared, bounds: Bounds, params, candidates: Candidates, band: Band,
          opts: SearchOptions, part, n_parts: int) -> Sweep:
    """The :class:`Sweep` of :func:`search`'s arguments."""
    n = candidates.span.shape[0]
    nc = pre.mu.shape[-1]
    # the survivors taken do not depend on the screening block (always the first ones in
    # index order); a large block suits one long search, a small one many short searches
    # under vmap (each sorts its block)
    block = 4 * opts.chunk if n == 1 else min(4 * opts.chunk, 4 * FIRST_ROUND)
    n_part = (candidates.span - part + n_parts - 1) // n_parts
    return Sweep(pre=pre, bounds=bounds, params=params, candidates=candidates, band=band,
                 opts=opts, part=part, n_parts=n_parts, n_part=n_part, block=block,
                 all_detached=jnp.full((nc,), DETACHED, jnp.int32),
                 slots=jnp.arange(opts.chunk), grasps=jnp.arange(n))


def init(sw: Sweep, found: Found) -> Queue:
    """The queue before the first round: each grasp's first survivors, from ``found`` on."""
    # rounds start small only while a grasp has no best value yet
    rounds = jnp.where(found.best_v > 0, 32, 0).astype(jnp.int64)
    dual = None
    if sw.dual:
        # no dual bound yet: -inf (the screen's own bound alone); the first multiplier's
        # Newton solves start at the point of the least terms
        n, nc = sw.n, sw.pre.mu.shape[-1]
        psi, offset = jnp.zeros((n, nc)), jnp.full((n,), -jnp.inf)
        pre = sw.pre
        dual = DualTerms(psi, offset, jax.vmap(least_terms_point)(pre.normals, pre.fmin,
                                                                   pre.fmax))
    buffers = _fill(sw, jnp.zeros(sw.n, jnp.int64), _prune_limit(sw, found.best_v),
                    _quota(sw, rounds), dual)
    return Queue(found=found, buffers=buffers, rounds=rounds, dual=dual)


def done(queue: Queue):
    """Whether the search is over: no grasp has a candidate left in its buffer."""
    return ~jnp.any(queue.buffers.count > 0)


def step(sw: Sweep, queue: Queue) -> Queue:
    """One round: solve every grasp's buffer, keep each grasp's best, refill the buffers."""
    idx, nb, f = queue.buffers.idx, queue.buffers.count, queue.found
    grasps = sw.grasps
    taken = sw.slots[None, :] < nb[:, None]
    out = _solve(sw, idx, taken)
    v = jnp.where(taken, out.value, -jnp.inf)
    j = jnp.argmax(v, axis=1)  # the first of each grasp's best: the lowest index
    vj, ij = v[grasps, j], idx[grasps, j]
    better = (nb > 0) & ((vj > f.best_v) | ((vj == f.best_v) & (ij < f.best_i)))
    unconv = taken & out.feasible & ~out.good
    best_v = jnp.where(better, vj, f.best_v)
    rounds = queue.rounds + 1
    dual = None
    if sw.dual:
        dual = _renew_dual(sw, queue, better & (vj > 0), ij, out.lam[grasps, j])
    buffers = _fill(sw, queue.buffers.cursor, _prune_limit(sw, best_v), _quota(sw, rounds),
                    dual)
    found = Found(
        best_v=best_v, best_i=jnp.where(better, ij, f.best_i),
        n_solved=f.n_solved + nb,
        n_feas=f.n_feas + jnp.sum(taken & out.feasible, axis=1),
        n_unconv=f.n_unconv + jnp.sum(unconv, axis=1),
        unconv_ub=jnp.maximum(f.unconv_ub,
                              jnp.max(jnp.where(unconv, out.upper, -jnp.inf), axis=1)))
    return Queue(found=found, buffers=buffers, rounds=rounds, dual=dual)


def _prune_limit(sw: Sweep, best_v):
    """The V bound above which a grasp's candidates cannot beat its best (inf: no pruning)."""
    if not sw.opts.prune:
        return jnp.full_like(best_v, jnp.inf)
    return jnp.where(best_v > 0, 1.0 / jnp.where(best_v > 0, best_v, 1.0), jnp.inf)


def _quota(sw: Sweep, rounds):
    """The candidates a grasp adds to its next round: first rounds small, so that a good
    best value prunes the later ones early."""
    return jnp.minimum(jnp.int64(sw.opts.chunk),
                       FIRST_ROUND * jnp.int64(2) ** jnp.minimum(rounds, 32))


def _screen(sw: Sweep, g, i, psi, offset):
    """Whether candidate i of grasp g can be feasible, its V bound (which places it in a
    band) and the V bound it is pruned by (with the dual bound, the larger)."""
    states = sw.candidates.gen(g, i)
    possible, lb = screen_bound(states, sw.bounds.attached[g], sw.bounds.sliding[g])
    if not sw.dual:
        return possible, lb, lb
    att = states == ATTACHED
    return possible, lb, jnp.maximum(lb, jnp.where(jnp.sum(att) == sw.opts.n_active,
                                                   bound_of(att, psi, offset), -jnp.inf))


class _Filling(NamedTuple):
    """One grasp's buffer while it is filled."""

    idx: jax.Array  # (chunk,)
    count: jax.Array
    cursor: jax.Array


def _fill(sw: Sweep, cursor, limit, quota, dual: DualTerms | None) -> Buffers:
    """Each grasp's next ``quota`` (<= chunk) survivors from its ``cursor`` on, screened
    against its prune ``limit`` (and its ``dual`` bound terms)."""
    psi, offset = (None, None) if dual is None else (dual.psi, dual.offset)
    filled = jax.vmap(functools.partial(_fill_one, sw))(sw.grasps, cursor, limit, quota, psi,
                                                         offset)
    return Buffers(*filled)


def _fill_one(sw: Sweep, g, cursor, limit, quota, psi, offset) -> _Filling:
    """Grasp g's buffer (unbatched): screened a block at a time until it is full, its
    candidates are all screened, or its whole band is bounded above its best."""
    lo, hi = sw.band.lo[g], sw.band.hi[g]

    def more(f: _Filling):
        return (f.count < quota) & (f.cursor < sw.n_part[g]) & (lo <= limit)

    def screen_block(f: _Filling) -> _Filling:
        return _screen_block(sw, g, f, lo, hi, limit, quota, psi, offset)

    return lax.while_loop(more, screen_block,
                          _Filling(jnp.zeros(sw.opts.chunk, jnp.int64), jnp.int64(0), cursor))


def _screen_block(sw: Sweep, g, f: _Filling, lo, hi, limit, quota, psi, offset) -> _Filling:
    """``f`` with the survivors of the next ``block`` candidates of grasp g added, up to
    ``quota``; the cursor stops after the last one taken when the buffer is full."""
    chunk, adds = sw.opts.chunk, sw.adds
    pos = f.cursor + jnp.arange(sw.block, dtype=jnp.int64)
    valid = pos < sw.n_part[g]
    idx = sw.part + sw.n_parts * jnp.where(valid, pos, 0)
    possible, lb, lb_prune = jax.vmap(lambda i: _screen(sw, g, i, psi, offset))(idx)
    keep = valid & possible & (lb >= lo) & (lb < hi) & ~(lb_prune > limit)
    order = jnp.argsort(~keep, stable=True)[:adds]
    k = jnp.sum(keep)
    room = quota - f.count
    put = sw.slots[:adds] < jnp.minimum(k, room)
    buf = f.idx.at[jnp.where(put, f.count + sw.slots[:adds], chunk)].set(idx[order],
                                                                          mode="drop")
    cursor = jnp.where(k > room, pos[order[jnp.maximum(room - 1, 0)]] + 1,
                       f.cursor + sw.block)
    return _Filling(buf, f.count + jnp.minimum(k, room), cursor)


def _outputs(sw: Sweep, sol: Solution, states) -> Solved:
    """What a round keeps of the solved ``states`` (m, nc); with the dual bound, the
    (m, h, 3) world forces of the attached contacts (H2's contacts, in index order)."""
    upper = upper_estimate(sol)
    lam = None
    if sw.dual:
        lam = sol.lam.reshape(states.shape[0], -1, 3)
        if lam.shape[1] != sw.h:  # solved on all its contacts: take the attached ones
            lam = jnp.take_along_axis(lam, active_first(states, sw.h)[:, :, None], axis=1)
    return Solved(sol.value, sol.feasible, sol.good, upper, lam)


def _solve(sw: Sweep, idx, taken) -> Solved:
    """The :class:`Solved` of the ``taken`` slots (n, chunk) of the buffers ``idx``."""
    if sw.n == 1:
        return _solve_alone(sw, idx, taken)
    return _solve_compacted(sw, idx, taken)


def _solve_alone(sw: Sweep, idx, taken) -> Solved:
    """:func:`_solve` of one grasp, on its state tables: its buffer in one batch, or, when
    ``solve_chunk`` is smaller than the buffer, its taken slots (a prefix) in batches of
    ``solve_chunk``: a round then costs the batches it fills, not the whole buffer."""
    pre0 = take(sw.pre, 0)
    if sw.opts.solve_chunk >= sw.opts.chunk:
        out = _solve_slots(sw, pre0, idx[0], taken[0])
    else:
        out = _solve_prefix(sw, pre0, idx[0], taken[0])
    return jax.tree_util.tree_map(lambda x: x[None], out)


def _solve_slots(sw: Sweep, pre0: Prepared, ids, ok) -> Solved:
    """:func:`_outputs` of one grasp's candidates ``ids`` where ``ok`` (the others solved
    all detached)."""
    gen = sw.candidates.gen
    states = jax.vmap(lambda i: gen(0, i))(jnp.where(ok, ids, 0))
    states = jnp.where(ok[:, None], states, sw.all_detached)
    return _outputs(sw, solve_many(pre0, states, sw.params), states)


def _no_solutions(sw: Sweep, size: int) -> Solved:
    """A :class:`Solved` of ``size`` slots, nothing solved yet (zeros)."""
    return Solved(jnp.zeros(size), jnp.zeros(size, bool), jnp.zeros(size, bool),
                  jnp.zeros(size), jnp.zeros((size, sw.h, 3)) if sw.dual else None)


def _in_batches(sw: Sweep, size: int, total, solve_rows) -> Solved:
    """A :class:`Solved` of ``size`` slots, the first ``total`` rows of a dense list solved in
    Newton batches of ``solve_chunk`` (padding only in the last one): ``solve_rows(rows,
    ok)`` gives the slots the batch's rows fill (``size``: none) and their :class:`Solved`."""
    solve_chunk = sw.opts.solve_chunk

    def solve_batch(c):
        j, out = c
        rows = j * solve_chunk + jnp.arange(solve_chunk, dtype=jnp.int64)
        dst, new = solve_rows(rows, rows < total)
        return j + 1, jax.tree_util.tree_map(lambda o, x: o.at[dst].set(x, mode="drop"),
                                             out, new)

    _, out = lax.while_loop(lambda c: c[0] * solve_chunk < total, solve_batch,
                            (jnp.int64(0), _no_solutions(sw, size)))
    return out


def _solve_prefix(sw: Sweep, pre0: Prepared, idx, taken) -> Solved:
    """:func:`_solve_alone` in Newton batches of ``solve_chunk``: the taken slots of the
    one buffer ``idx`` (chunk,), a prefix, padding only in the last batch."""
    chunk = sw.opts.chunk

    def solve_rows(rows, ok):
        return (jnp.where(ok, rows, chunk),
                _solve_slots(sw, pre0, idx[jnp.minimum(rows, chunk - 1)], ok))

    return _in_batches(sw, chunk, jnp.sum(taken), solve_rows)


def _solve_compacted(sw: Sweep, idx, taken) -> Solved:
    """:func:`_solve` of several grasps: the taken slots of all the buffers, dense and in
    order, in Newton batches of ``solve_chunk`` (padding only in the last one)."""
    chunk = sw.opts.chunk
    size = sw.n * chunk
    flat = taken.reshape(size)
    total = jnp.sum(flat)
    # the taken slots, dense and in order (slot positions into the (n, chunk) buffers)
    pos = jnp.where(flat, jnp.cumsum(flat) - 1, size)
    dense = jnp.zeros(size, jnp.int64).at[pos].set(jnp.arange(size), mode="drop")
    flat_idx = idx.reshape(size)

    def solve_rows(rows, ok):
        src = dense[jnp.minimum(rows, size - 1)]
        g = src // chunk
        states = jnp.where(ok[:, None], jax.vmap(sw.candidates.gen)(g, flat_idx[src]),
                           sw.all_detached)
        sol = solve_gathered(sw.pre, g, states, sw.params, sw.opts.n_active)
        return jnp.where(ok, src, size), _outputs(sw, sol, states)

    out = _in_batches(sw, size, total, solve_rows)
    return jax.tree_util.tree_map(lambda x: x.reshape((sw.n, chunk) + x.shape[1:]), out)


def _renew_dual(sw: Sweep, queue: Queue, better, ij, lam) -> DualTerms:
    """Each grasp's :class:`DualTerms`, renewed from its new best (candidate ``ij``, its
    attached forces ``lam`` (n, h, 3)) where it improved (``better``) in a round that leaves
    candidates to screen."""
    renew = better & (queue.buffers.cursor < sw.n_part)
    old = queue.dual
    return lax.cond(jnp.any(renew), lambda _: _dual_of_best(sw, old, renew, ij, lam),
                    lambda _: old, None)


def _dual_of_best(sw: Sweep, old: DualTerms, renew, ij, lam) -> DualTerms:
    """:func:`_renew_dual`'s new terms: the multiplier of each grasp's best and its dual
    bound terms, warm started from the minimisers of its previous multiplier."""
    pre, h, grasps = sw.pre, sw.h, sw.grasps
    sub = active_first(jax.vmap(sw.candidates.gen)(grasps, ij), h)  # (n, h) its contacts
    at = (grasps[:, None], sub)
    Gs = jnp.moveaxis(pre.G_blocks[grasps[:, None], :, sub], 2, 1)
    nu = jax.vmap(multiplier)(Gs, lam, pre.normals[at], pre.mu[at], pre.fmin[at],
                              pre.fmax[at], pre.k[at])

    def terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, f0):
        return dual_bound_terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, h, f0)

    psi, offset, f_new = jax.vmap(terms)(pre.G_blocks, pre.normals, pre.w, pre.mu,
                                         pre.fmin, pre.fmax, pre.k, nu, old.f)
    return DualTerms(jnp.where(renew[:, None], psi, old.psi),
                     jnp.where(renew, offset, old.offset),
                     jnp.where(renew[:, None, None], f_new, old.f))
