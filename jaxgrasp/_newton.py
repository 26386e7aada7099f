"""Damped Newton minimisation of the barrier cost over the internal-force coordinates y.

One bounded ``lax.while_loop`` per problem (vmapped over configurations and grasps). Each
step solves ``H dy = -g`` and takes, among 8 trial step sizes (3 longer than the Newton
step) that satisfy Armijo's condition ``V(y + t dy) <= V(y) - 1e-4 t delta^2``, the one with
the lowest V (all trial values are evaluated at once: branch-free under vmap; see
:func:`run`). V is convex and C2 in y (Pozzi et al. 2017),
so the iteration converges to the global minimum.

Convergence criterion: the Newton decrement ``delta^2 = -g^T dy`` estimates twice the gap
``V(y) - V*`` near the optimum; a problem is CONVERGED when ``delta^2 / 2 <= newton_rtol * V``
(relative: V spans 1e-2 ... 1e12).

Derivatives (:func:`minimize`, :func:`minimize_batch` are ``custom_jvp``): the iterations are
never differentiated. At the optimum ``grad_y V(y*, p) = 0``, so by the implicit function
theorem ``dy* = -H^-1 (d/dp grad_y V) dp`` (one nz x nz solve with the Hessian H at y*), and
the optimal value moves by ``dV* = (dV/dp) dp`` (envelope theorem; the ``grad_y V . dy*``
term vanishes at the optimum and is kept only for consistency). Problems that did not
converge get zero tangents (their status says so).
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp._batching import blocked_vmap, take
from jaxgrasp._cost import barrier_cost, contact_terms, cost_of
from jaxgrasp._linalg import spd_solve


class Status(enum.IntEnum):
    """Per-problem outcome of a quality computation."""

    CONVERGED = 0  #: Newton converged; the value is the optimum of the model
    MAX_STEPS = 1  #: step bound reached before convergence
    NONFINITE = 2  #: a non-finite cost, gradient or input (bad grasp values)
    INFEASIBLE = 3  #: K^(1/2) G^T has rank < 6: quality 0 by definition, nothing solved
    STALLED = 4  #: the line search found no decrease before the convergence test passed
    UNCONVERGED_CANDIDATES = 5  #: PGR: some feasible candidate did not converge
    INVALID = 6  #: a zero or clearly non-unit normal, negative contact stiffness, or a Kq
    #: clearly not symmetric or with a non-positive diagonal (see ``jaxgrasp.validate``)


_RUNNING = -1
_N_TRIALS = 8  # step sizes tried at once: tscale * 4^(_N_LONG - j), j < _N_TRIALS
_N_LONG = 3  # trials longer than the Newton step: 64, 16, 4 (minima far away, flat tails)
_SHRINK = 0.25
_ARMIJO = 1e-4
_MIN_SCALE = 1e-18  # below this trial scale the line search has stalled
_START_SCALES = np.array([1.0, 0.0, 0.25, 0.5, 2.0, 4.0, 0.0625])
_AXIS_SCALES = np.array([1.0, 0.5, 0.75, 1.5, 2.0, 0.25, 4.0, 0.125])
_APEX = 1e-9  # a contact force below this times (k + the largest force) is at its apex


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NewtonResult:
    """Outcome of one minimisation (leaves may be batched)."""

    y: jax.Array  # (nz,) optimal internal-force coordinates
    value: jax.Array  # V(y)
    status: jax.Array  # int32, a Status
    n_steps: jax.Array  # int32
    decrement: jax.Array  # delta^2 / 2 at y (absolute)
    grad_norm: jax.Array  # |grad V(y)|


def _model(f0, E, nu, active, attached, mu, fmin, fmax, k):
    nc = nu.shape[0]
    n_act = jnp.maximum(jnp.sum(active), 1).astype(f0.dtype)
    Eb = E.reshape(nc, 3, -1)

    def value(y):
        f = (f0 + E @ y).reshape(nc, 3)
        return barrier_cost(f, nu, active, attached, mu, fmin, fmax, k)

    def full(y):
        f = (f0 + E @ y).reshape(nc, 3)
        v, g, H = contact_terms(f, nu, active, attached, mu, fmin, fmax, k)
        gy = jnp.einsum("ikz,ik->z", Eb, g) / n_act
        Hy = jnp.einsum("ikz,ikl,ilw->zw", Eb, H, Eb) / n_act
        return jnp.sum(v) / n_act, gy, Hy

    def line(y, dy):
        """``t -> V(y + t dy)`` from per-contact dot products: a trial of the line search
        costs the barriers only (``|f|^2`` and ``f_n`` are quadratic and linear in t)."""
        fy = (f0 + E @ y).reshape(nc, 3)
        fd = (E @ dy).reshape(nc, 3)
        a, b, c = jnp.sum(fy * fy, -1), 2.0 * jnp.sum(fy * fd, -1), jnp.sum(fd * fd, -1)
        p, q = jnp.sum(fy * nu, -1), jnp.sum(fd * nu, -1)

        def at(t):
            return cost_of(a + t * (b + t * c), p + t * q, active, attached, mu, fmin, fmax, k)

        return at

    return value, full, line


def _least_squares(a, b, ycols):
    """``argmin_y |a y - b|`` over the used columns (a tiny ridge keeps it regular)."""
    AtA = a.T @ a
    reg = 1e-9 * (jnp.trace(AtA) + 1e-300) / a.shape[1]
    AtA = AtA + jnp.diag(jnp.where(ycols, reg, 1.0))
    return spd_solve(AtA, a.T @ b) * ycols


def start_point(f0, E, ycols, nu, active, fmin, fmax):
    """A starting y: normal forces closest (least squares) to ``(fmin + fmax) / 2``."""
    nc = nu.shape[0]
    Eb = E.reshape(nc, 3, -1)
    a = jnp.einsum("ikz,ik->iz", Eb, nu) * active[:, None]
    b = (0.5 * (fmin + fmax) - jnp.sum(f0.reshape(nc, 3) * nu, -1)) * active
    return _least_squares(a, b, ycols)


def axis_point(f0, E, ycols, nu, active, fmin, fmax):
    """A starting y: forces closest (least squares) to ``(fmin + fmax) / 2`` along each
    active contact's normal, i.e. also with the least tangential force (the axis of the
    friction cone, where friction and both force limits are farthest)."""
    nc = nu.shape[0]
    on = active[:, None]
    a = (E.reshape(nc, 3, -1) * on[:, :, None]).reshape(3 * nc, -1)
    b = ((0.5 * (fmin + fmax))[:, None] * nu - f0.reshape(nc, 3)) * on
    return _least_squares(a, b.reshape(3 * nc), ycols)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Problem:
    """One minimisation ``min_y V(f0 + E y)`` (leaves may be batched)."""

    f0: jax.Array  # (3 nc,) particular reduced force
    E: jax.Array  # (3 nc, nz) basis, zero unused columns
    ycols: jax.Array  # (nz,) bool used columns
    nu: jax.Array  # (nc, 3) normal in reduced coordinates
    active: jax.Array  # (nc,) bool, not detached
    attached: jax.Array  # (nc,) bool
    mu: jax.Array  # (nc,)
    fmin: jax.Array
    fmax: jax.Array
    k: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _State:
    y: jax.Array
    V: jax.Array
    g: jax.Array
    dy: jax.Array
    dec2: jax.Array
    tscale: jax.Array
    step: jax.Array
    status: jax.Array


def _functions(pb: Problem, rtol):
    _, full, line = _model(pb.f0, pb.E, pb.nu, pb.active, pb.attached, pb.mu, pb.fmin,
                           pb.fmax, pb.k)
    fix = jnp.diag(jnp.where(pb.ycols, 0.0, 1.0))

    def direction(g, H):
        dy = -spd_solve(H + fix, g) * pb.ycols
        return dy, -jnp.dot(g, dy)

    def status_of(V, g, dec2):
        finite = jnp.isfinite(V) & jnp.all(jnp.isfinite(g)) & jnp.isfinite(dec2)
        done = 0.5 * dec2 <= rtol * jnp.abs(V)
        st = jnp.where(~finite, Status.NONFINITE, jnp.where(done, Status.CONVERGED, _RUNNING))
        return st.astype(jnp.int32)

    return full, line, direction, status_of


def off_apex(pb: Problem, y):
    """Whether no active contact that y moves has its force at the apex of its cone at y.

    At ``f_i = 0`` V is not differentiable (``|f_i|`` in sigma_2 and sigma_3 has a kink), and
    :func:`jaxgrasp._cost.contact_terms` takes ``f_hat = 0`` there and drops the curvature
    ``d1 / |f_i|``: the Newton step is then no descent direction (it is long along the
    directions whose curvature is only that dropped term, and every trial length increases
    V), and a force of rounding size makes that curvature so large that the decrement
    passes the convergence test away from the optimum. A zero wrench gives f0 = 0, so y = 0
    puts every contact there. Contacts whose force no y changes (their rows of E are zero)
    do not count: their terms are constant.
    """
    nc = pb.nu.shape[0]
    f = (pb.f0 + pb.E @ y).reshape(nc, 3)
    r2 = jnp.sum(f * f, -1)
    moves = jnp.any(pb.E.reshape(nc, -1) != 0, -1)
    tol = _APEX * (pb.k + jnp.sqrt(jnp.max(r2)))
    return jnp.all(~(pb.active & moves) | (r2 > tol * tol))


def init_state(pb: Problem, rtol) -> _State:
    """Newton state at the start point (unbatched).

    The start is the best (lowest V) of two least-squares points and multiples of each that
    are off the apex of every cone (:func:`off_apex`; all of them if none is): the point of
    :func:`start_point` (normal forces only) times 1, 0, 1/4, 1/2, 2, 4, 1/16, and the point
    of :func:`axis_point` (whole forces on the cone axes) times 1, 1/2, 3/4, 3/2, 2, 1/4, 4,
    1/8. Fifteen cost evaluations, each of the barriers only, against Newton steps that form
    a Hessian: a start near the optimum's level of V saves steps of the damped phase
    (docs/model.md, Convergence). Under a zero wrench the multiple 0 is the apex of every
    contact; 1/16 stands in for it as a start of low forces.
    """
    full, line, direction, status_of = _functions(pb, rtol)
    y_ls = start_point(pb.f0, pb.E, pb.ycols, pb.nu, pb.active, pb.fmin, pb.fmax)
    y_ax = axis_point(pb.f0, pb.E, pb.ycols, pb.nu, pb.active, pb.fmin, pb.fmax)
    zero = jnp.zeros_like(y_ls)
    V0, cands = [], []
    for point, scales in ((y_ls, _START_SCALES), (y_ax, _AXIS_SCALES)):
        scales = jnp.asarray(scales, point.dtype)
        V0.append(jax.vmap(line(zero, point))(scales))
        cands.append(scales[:, None] * point)
    V0, cands = jnp.concatenate(V0), jnp.concatenate(cands)
    ok = jax.vmap(lambda y: off_apex(pb, y))(cands)
    ok = ok | ~jnp.any(ok)
    y = cands[jnp.argmin(jnp.where(ok, V0, jnp.inf))]
    V, g, H = full(y)
    dy, dec2 = direction(g, H)
    return _State(y, V, g, dy, dec2, jnp.ones_like(V), jnp.int32(0), status_of(V, g, dec2))


def _stepper(pb: Problem, rtol):
    """The Newton step ``state -> state`` of one problem (see :func:`run`)."""
    full, line, direction, status_of = _functions(pb, rtol)
    mult = _SHRINK ** (jnp.arange(_N_TRIALS, dtype=pb.f0.dtype) - _N_LONG)

    def step(st: _State) -> _State:
        ts = st.tscale * mult
        trial = jax.vmap(line(st.y, st.dy))(ts)
        ok = trial <= st.V - _ARMIJO * ts * st.dec2
        found = jnp.any(ok)
        j = jnp.argmin(jnp.where(ok, trial, jnp.inf))
        t = ts[j]
        y = jnp.where(found, st.y + t * st.dy, st.y)
        tscale = jnp.where(found, jnp.minimum(1.0, st.tscale / _SHRINK),
                           st.tscale * _SHRINK**_N_TRIALS)
        V, g, H = full(y)
        dy, dec2 = direction(g, H)
        status = status_of(V, g, dec2)
        status = jnp.where((status == _RUNNING) & (tscale < _MIN_SCALE), Status.STALLED, status)
        return _State(y, V, g, dy, dec2, tscale, st.step + 1, status.astype(jnp.int32))

    return step


def run(pb: Problem, state: _State, rtol, max_steps) -> _State:
    """Continue the Newton iteration until it stops or ``state.step == max_steps``.

    Each step evaluates V at ``y + t dy`` for ``t = tscale * 4^(N_LONG - j)``, j < N_TRIALS
    (16, 4, 1, 1/4, ... times the scale) at once and takes, among the t that satisfy Armijo's
    condition, the one with the lowest V. Near a minimum that is the Newton step t = 1
    (quadratic convergence); where the infimum lies far away along a flat direction (a
    hopeless configuration whose barrier terms decay like 1/sigma^2) the long steps turn
    Newton's slow linear approach into a fast one. ``tscale`` (at most 1) shrinks by
    4^N_TRIALS after a step where no trial decreased V (y is then unchanged) and grows back
    by 4 after a success; the line search has STALLED when it falls below 1e-18.
    """
    step = _stepper(pb, rtol)

    def cond(st: _State):
        return (st.status == _RUNNING) & (st.step < max_steps)

    return lax.while_loop(cond, step, state)


def finish(state: _State) -> NewtonResult:
    """The result of a stopped iteration (still running means MAX_STEPS)."""
    st = jnp.where(state.status == _RUNNING, Status.MAX_STEPS, state.status).astype(jnp.int32)
    return NewtonResult(
        y=state.y, value=state.V, status=st, n_steps=state.step, decrement=0.5 * state.dec2,
        grad_norm=jnp.linalg.norm(state.g, axis=-1),
    )


def _cost(pb: Problem, y):
    return _model(pb.f0, pb.E, pb.nu, pb.active, pb.attached, pb.mu, pb.fmin, pb.fmax,
                  pb.k)[0](y)


def _implicit_tangents(pb: Problem, dpb: Problem, res: NewtonResult):
    """Tangents of the optimum y* and of V* = V(y*) of one problem (see the module doc)."""
    y = res.y
    ok = (res.status == Status.CONVERGED) & jnp.all(jnp.isfinite(y))
    _, full, _ = _model(pb.f0, pb.E, pb.nu, pb.active, pb.attached, pb.mu, pb.fmin, pb.fmax,
                        pb.k)
    H = full(y)[2] + jnp.diag(jnp.where(pb.ycols, 0.0, 1.0))
    H = jnp.where(ok & jnp.all(jnp.isfinite(H)), H, jnp.eye(H.shape[0], dtype=H.dtype))
    grad_y = lambda p: jax.grad(_cost, argnums=1)(p, y)  # noqa: E731
    g_dot = jax.jvp(grad_y, (pb,), (dpb,))[1]
    y_dot = jnp.where(ok & pb.ycols, -spd_solve(H, g_dot, rel_shift=0.0), 0.0)
    v_dot = jax.jvp(_cost, (pb, y), (dpb, y_dot))[1]
    zero = lambda x: (jnp.zeros_like(x) if jnp.issubdtype(x.dtype, jnp.floating)  # noqa: E731
                      else np.zeros(x.shape, jax.dtypes.float0))
    dres = jax.tree_util.tree_map(zero, res)
    return dataclasses.replace(dres, y=y_dot, value=jnp.where(ok, v_dot, 0.0))


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _minimize(pb: Problem, rtol, max_steps) -> NewtonResult:
    return finish(run(pb, init_state(pb, rtol), rtol, max_steps))


@_minimize.defjvp
def _minimize_jvp(rtol, max_steps, primals, tangents):
    (pb,), (dpb,) = primals, tangents
    res = _minimize(pb, rtol, max_steps)
    return res, _implicit_tangents(pb, dpb, res)


def minimize(pb: Problem, *, rtol, max_steps) -> NewtonResult:
    """Minimise ``V(f0 + E y)`` over y for one problem (unbatched; vmap it).

    Differentiable in every float field of ``pb`` (implicit function theorem at the optimum).
    """
    return _minimize(pb, rtol, max_steps)


def _where_rows(rows, new, old):
    """Per leading index, ``new`` where ``rows`` (bool (n,)) else ``old`` (pytrees)."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(rows.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), old, new)


def minimize_batch(pb: Problem, *, rtol, max_steps, pool=None, min_pool=32):
    """Minimise a batch of problems (leading axis n) with a refilled pool of Newton slots;
    differentiable like :func:`minimize` (see :func:`_minimize_batch`)."""
    return _minimize_batch(pb, rtol, max_steps, pool, min_pool)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2, 3, 4))
def _minimize_batch(pb: Problem, rtol, max_steps, pool, min_pool):
    """Minimise a batch of problems (leading axis n) with a refilled pool of Newton slots.

    A vmapped while loop runs until its slowest member stops, and a few problems need many
    more steps than the median (4 steps median, 41 at most over the 531,441 configurations of
    the 12-contact grasp). Here ``pool`` slots (default ``max(n // 32, min_pool)``) each take
    one Newton step per iteration; a slot whose problem stopped writes it back and takes the
    next pending problem, so nearly every step computed is useful. Once the queue is empty and
    at most ``pool // 8`` problems still run, those stragglers finish in a pool of that size
    (a step of a small pool costs a fraction of one of the full pool). The result is the same
    as running each problem alone; only the order of the work differs.

    Measured side by side (exact PGR nc = 12 on the 2-core CI machine, chunks of 1024): the
    cost of a step is nearly proportional to the pool (about 3 us per problem and 8 us per
    step), so a small pool with little idle tail wins: pool 128 4.42 s, 64 4.08 s, 32 3.87 s,
    and 3.76 s with the drain pool.
    """
    n = pb.f0.shape[0]
    states = blocked_vmap(lambda p: init_state(p, rtol), pb)
    R = min(n, max(min_pool, n // 32) if pool is None else pool)
    drain = max(R // 8, 1)
    if R == n:
        return finish(jax.vmap(lambda p, s: run(p, s, rtol, max_steps))(pb, states))
    step = jax.vmap(lambda p, s: _stepper(p, rtol)(s))

    def stopped(st):
        return (st.status != _RUNNING) | (st.step >= max_steps)

    def cond(carry):
        # until the queue is empty and at most ``drain`` slots still run
        live, nxt = carry[1], carry[4]
        return jnp.any(live) & ((nxt < n_pending) | (jnp.sum(live) > drain))

    def body(carry):
        idx, live, slot_pb, slot_st, nxt, out = carry
        slot_st = step(slot_pb, slot_st)
        done = live & stopped(slot_st)
        # write the stopped problems out (index n: dropped); ``out`` is only written in the
        # loop (the pending problems are read from ``queue``), so XLA updates it in place
        out = jax.tree_util.tree_map(
            lambda x, u: x.at[jnp.where(done, idx, n)].set(u, mode="drop"), out, slot_st)
        # refill the free slots with the next pending problems, in order
        free = done | ~live
        new = nxt + jnp.cumsum(free) - 1
        refill = free & (new < n_pending)
        idx = jnp.where(free, jnp.where(refill, new, n), idx)
        live = jnp.where(free, refill, live)
        src = jnp.minimum(idx, n - 1)
        slot_pb = _where_rows(refill, take(pb, src), slot_pb)
        slot_st = _where_rows(refill, take(queue, src), slot_st)
        nxt = jnp.minimum(nxt + jnp.sum(free), n_pending)
        return idx, live, slot_pb, slot_st, nxt, out

    # the queue: pending problems first (those stopped at their start never enter a slot)
    order = jnp.argsort(stopped(states), stable=True)
    n_pending = jnp.sum(~stopped(states))
    pb, queue = take(pb, order), take(states, order)
    idx = jnp.arange(R)
    live = idx < n_pending
    carry = (jnp.where(live, idx, n), live, take(pb, idx), take(queue, idx),
             jnp.minimum(n_pending, R), queue)
    idx, live, slot_pb, slot_st, _, out = lax.while_loop(cond, body, carry)

    # the stragglers (a few problems need many more steps than the median) finish in a pool
    # of ``drain`` slots: a step of the full pool costs several times one of the small pool
    keep = jnp.argsort(~live, stable=True)[:drain]
    d_idx, d_live0 = idx[keep], live[keep]
    d_pb = take(slot_pb, keep)

    def drain_body(c):
        d_live, d_st = c
        d_st = _where_rows(d_live, step(d_pb, d_st), d_st)
        return d_live & ~stopped(d_st), d_st

    _, d_st = lax.while_loop(lambda c: jnp.any(c[0]), drain_body,
                             (d_live0, take(slot_st, keep)))
    out = jax.tree_util.tree_map(
        lambda x, u: x.at[jnp.where(d_live0, d_idx, n)].set(u, mode="drop"), out, d_st)
    return finish(take(out, jnp.argsort(order)))


@_minimize_batch.defjvp
def _minimize_batch_jvp(rtol, max_steps, pool, min_pool, primals, tangents):
    (pb,), (dpb,) = primals, tangents
    res = _minimize_batch(pb, rtol, max_steps, pool, min_pool)
    return res, jax.vmap(_implicit_tangents)(pb, dpb, res)
