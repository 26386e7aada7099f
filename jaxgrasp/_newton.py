"""Damped Newton minimisation of the barrier cost over the internal-force coordinates y.

One bounded ``lax.while_loop`` per problem (vmapped over configurations and grasps). Each
step solves ``H dy = -g`` and takes, among 8 trial step sizes (3 longer than the Newton
step) that satisfy Armijo's condition ``V(y + t dy) <= V(y) - 1e-4 t delta^2``, the one with
the lowest V (all trial values are evaluated at once: branch-free under vmap; see
:func:`run`). V is convex and C2 in y (Pozzi et al. 2017),
so the iteration converges to the global minimum.

Convergence criterion (:func:`converged`, also the dual bound's, :mod:`jaxgrasp._dual`): the
Newton decrement ``delta^2 = -g^T dy`` estimates twice the gap ``V(y) - V*`` near the optimum;
a problem is CONVERGED when ``delta^2 / 2 <= newton_rtol * V`` (relative: V spans
1e-2 ... 1e12). The gap is that of the problem as given (its f0 and E); how far the optimum
of a computed E can lie from that of the exact one is docs/model.md's (Convergence).

Derivatives (:func:`minimize`, :func:`minimize_batch` are ``custom_jvp``): the iterations are
never differentiated. At the optimum ``grad_y V(y*, p) = 0``, so by the implicit function
theorem ``dy* = -H^-1 (d/dp grad_y V) dp`` (one nz x nz solve with the Hessian H at y*), and
the optimal value moves by ``dV* = (dV/dp) dp`` (envelope theorem; the ``grad_y V . dy*``
term vanishes at the optimum and is kept only for consistency). Problems that did not
converge get zero tangents (their status says so).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp._batching import blocked_vmap
from jaxgrasp._linalg import spd_solve
from jaxgrasp._pool import run_pool
from jaxgrasp._problem import Problem
from jaxgrasp._result import Status

_RUNNING = -1
_N_TRIALS = 8  # step sizes tried at once: tscale * 4^(_N_LONG - j), j < _N_TRIALS
_N_LONG = 3  # trials longer than the Newton step: 64, 16, 4 (minima far away, flat tails)
_SHRINK = 0.25
_ARMIJO = 1e-4
_MIN_SCALE = 1e-18  # below this trial scale the line search has stalled
_START_SCALES = np.array([1.0, 0.0, 0.25, 0.5, 2.0, 4.0, 0.0625])
_AXIS_SCALES = np.array([1.0, 0.5, 0.75, 1.5, 2.0, 0.25, 4.0, 0.125])


def converged(gap, scale, rtol):
    """Whether a Newton iteration has converged: the Newton estimate of its optimality gap,
    ``gap = delta^2 / 2`` (``delta^2 = g^T H^-1 g``), is at most ``rtol`` times ``scale``
    (the size of the value, >= 0). False where either is NaN.

    The one stopping rule of every Newton iteration: the configurations' (:func:`run`,
    :func:`minimize_batch`, the searches' pooled solves) and the dual bound's
    (:func:`jaxgrasp._dual.conjugate_bounds`).
    """
    return gap <= rtol * scale


def _stopped(state, max_steps):
    """Whether the iteration of ``state`` (a ``_State``) ends here: it has a final status or
    has taken ``max_steps`` steps."""
    return (state.status != _RUNNING) | (state.step >= max_steps)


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


def _iteration(pb: Problem, rtol):
    """What a Newton step of ``pb`` uses: ``(value_grad_hessian, line, direction,
    status_of)``, built once per problem (outside the loop)."""
    _, full, line = pb.cost_functions()
    fix = jnp.diag(jnp.where(pb.ycols, 0.0, 1.0))

    def direction(g, H):
        dy = -spd_solve(H + fix, g) * pb.ycols
        return dy, -jnp.dot(g, dy)

    def status_of(V, g, dec2):
        finite = jnp.isfinite(V) & jnp.all(jnp.isfinite(g)) & jnp.isfinite(dec2)
        done = converged(0.5 * dec2, jnp.abs(V), rtol)
        st = jnp.where(~finite, Status.NONFINITE, jnp.where(done, Status.CONVERGED, _RUNNING))
        return st.astype(jnp.int32)

    return full, line, direction, status_of


def init_state(pb: Problem, rtol) -> _State:
    """Newton state at the start point (unbatched).

    The start is the best (lowest V) of two least-squares points and multiples of each that
    are off the apex of every cone (:meth:`Problem.off_apex`; all of them if none is): the
    point of :meth:`Problem.start_point` (normal forces only) times 1, 0, 1/4, 1/2, 2, 4,
    1/16, and the point of :meth:`Problem.axis_point` (whole forces on the cone axes) times
    1, 1/2, 3/4, 3/2, 2, 1/4, 4, 1/8. Fifteen cost evaluations, each of the barriers only,
    against Newton steps that form a Hessian: a start near the optimum's level of V saves
    steps of the damped phase (docs/model.md, Convergence). Under a zero wrench the multiple
    0 is the apex of every contact; 1/16 stands in for it as a start of low forces.
    """
    full, line, direction, status_of = _iteration(pb, rtol)
    y_ls, y_ax = pb.start_point(), pb.axis_point()
    zero = jnp.zeros_like(y_ls)
    V0, cands = [], []
    for point, scales in ((y_ls, _START_SCALES), (y_ax, _AXIS_SCALES)):
        scales = jnp.asarray(scales, point.dtype)
        V0.append(jax.vmap(line(zero, point))(scales))
        cands.append(scales[:, None] * point)
    V0, cands = jnp.concatenate(V0), jnp.concatenate(cands)
    ok = jax.vmap(pb.off_apex)(cands)
    ok = ok | ~jnp.any(ok)
    y = cands[jnp.argmin(jnp.where(ok, V0, jnp.inf))]
    V, g, H = full(y)
    dy, dec2 = direction(g, H)
    return _State(y, V, g, dy, dec2, jnp.ones_like(V), jnp.int32(0), status_of(V, g, dec2))


def _stepper(pb: Problem, rtol):
    """The Newton step ``state -> state`` of one problem (see :func:`run`)."""
    full, line, direction, status_of = _iteration(pb, rtol)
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

    return lax.while_loop(lambda st: ~_stopped(st, max_steps), step, state)


def finish(state: _State) -> NewtonResult:
    """The result of a stopped iteration (still running means MAX_STEPS)."""
    st = jnp.where(state.status == _RUNNING, Status.MAX_STEPS, state.status).astype(jnp.int32)
    return NewtonResult(
        y=state.y, value=state.V, status=st, n_steps=state.step, decrement=0.5 * state.dec2,
        grad_norm=jnp.linalg.norm(state.g, axis=-1),
    )


def _implicit_tangents(pb: Problem, dpb: Problem, res: NewtonResult):
    """Tangents of the optimum y* and of V* = V(y*) of one problem (see the module doc)."""
    y = res.y
    ok = (res.status == Status.CONVERGED) & jnp.all(jnp.isfinite(y))
    H = pb.value_grad_hessian(y)[2] + jnp.diag(jnp.where(pb.ycols, 0.0, 1.0))
    H = jnp.where(ok & jnp.all(jnp.isfinite(H)), H, jnp.eye(H.shape[0], dtype=H.dtype))
    grad_y = lambda p: jax.grad(Problem.value, argnums=1)(p, y)  # noqa: E731
    g_dot = jax.jvp(grad_y, (pb,), (dpb,))[1]
    y_dot = jnp.where(ok & pb.ycols, -spd_solve(H, g_dot, rel_shift=0.0), 0.0)
    v_dot = jax.jvp(Problem.value, (pb, y), (dpb, y_dot))[1]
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


def minimize_batch(pb: Problem, *, rtol, max_steps, pool=None, min_pool=32):
    """Minimise a batch of problems (leading axis n) with a refilled pool of Newton slots;
    differentiable like :func:`minimize` (see :func:`_minimize_batch`)."""
    return _minimize_batch(pb, rtol, max_steps, pool, min_pool)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2, 3, 4))
def _minimize_batch(pb: Problem, rtol, max_steps, pool, min_pool):
    """Minimise a batch of problems (leading axis n) with a refilled pool of Newton slots.

    A vmapped while loop runs until its slowest member stops, and a few problems need many
    more steps than the median. Here ``pool`` slots (default ``max(n // 32, min_pool)``) each
    take one Newton step per iteration (:func:`jaxgrasp._pool.run_pool`), and the last
    ``pool // 8`` stragglers finish in a pool of that size. The cost of a step is nearly
    proportional to the pool, so a small pool with little idle tail wins (measured in
    docs/performance.md). The result is the same as running each problem alone.
    """
    n = pb.f0.shape[0]
    states = blocked_vmap(lambda p: init_state(p, rtol), pb)
    R = min(n, max(min_pool, n // 32) if pool is None else pool)
    drain = max(R // 8, 1)
    if R == n:
        return finish(jax.vmap(lambda p, s: run(p, s, rtol, max_steps))(pb, states))
    step = jax.vmap(lambda p, s: _stepper(p, rtol)(s))
    return finish(run_pool(pb, states, step, lambda st: _stopped(st, max_steps), R, drain))


@_minimize_batch.defjvp
def _minimize_batch_jvp(rtol, max_steps, pool, min_pool, primals, tangents):
    (pb,), (dpb,) = primals, tangents
    res = _minimize_batch(pb, rtol, max_steps, pool, min_pool)
    return res, jax.vmap(_implicit_tangents)(pb, dpb, res)
