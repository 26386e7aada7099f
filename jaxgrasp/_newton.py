"""Damped Newton minimisation of the barrier cost over the internal-force coordinates y.

One bounded ``lax.while_loop`` per problem (vmapped over configurations and grasps). Each
step solves ``H dy = -g`` and takes the largest step ``t`` in ``{1, 1/2, ..., 2^-29}`` that
satisfies Armijo's condition ``V(y + t dy) <= V(y) - 1e-4 t delta^2`` (all 30 trial values
are evaluated at once: branch-free under vmap). V is convex and C2 in y (Pozzi et al. 2017),
so the iteration converges to the global minimum.

Convergence criterion: the Newton decrement ``delta^2 = -g^T dy`` estimates twice the gap
``V(y) - V*`` near the optimum; a problem is CONVERGED when ``delta^2 / 2 <= newton_rtol * V``
(relative: V spans 1e-2 ... 1e12).
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._cost import barrier_cost, contact_terms


class Status(enum.IntEnum):
    """Per-problem outcome of a quality computation."""

    CONVERGED = 0  #: Newton converged; the value is the optimum of the model
    MAX_STEPS = 1  #: step bound reached before convergence
    NONFINITE = 2  #: a non-finite cost, gradient or input (bad grasp values)
    INFEASIBLE = 3  #: K^(1/2) G^T has rank < 6: quality 0 by definition, nothing solved
    STALLED = 4  #: the line search found no decrease before the convergence test passed
    UNCONVERGED_CANDIDATES = 5  #: PGR: some feasible candidate did not converge


_RUNNING = -1
_N_TRIALS = 30
_ARMIJO = 1e-4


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

    return value, full


def start_point(f0, E, ycols, nu, active, fmin, fmax):
    """A starting y: normal forces closest (least squares) to ``(fmin + fmax) / 2``."""
    nc = nu.shape[0]
    Eb = E.reshape(nc, 3, -1)
    a = jnp.einsum("ikz,ik->iz", Eb, nu) * active[:, None]
    b = (0.5 * (fmin + fmax) - jnp.sum(f0.reshape(nc, 3) * nu, -1)) * active
    AtA = a.T @ a
    reg = 1e-9 * (jnp.trace(AtA) + 1e-300) / a.shape[1]
    AtA = AtA + jnp.diag(jnp.where(ycols, reg, 1.0))
    return jnp.linalg.solve(AtA, a.T @ b) * ycols


def minimize(f0, E, ycols, nu, active, attached, mu, fmin, fmax, k, *, rtol, max_steps):
    """Minimise ``V(f0 + E y)`` over y (unbatched; vmap it).

    Args:
      f0: (3 nc,) particular reduced force. E: (3 nc, nz) basis, zero unused columns.
      ycols: (nz,) bool used columns. nu: (nc, 3) normal in reduced coordinates.
      active, attached: (nc,) bool. mu, fmin, fmax, k: scalars or (nc,).
      rtol: relative decrement tolerance. max_steps: step bound.

    Returns:
      A :class:`NewtonResult`.
    """
    value, full = _model(f0, E, nu, active, attached, mu, fmin, fmax, k)
    fix = jnp.diag(jnp.where(ycols, 0.0, 1.0))
    ts = 0.5 ** jnp.arange(_N_TRIALS, dtype=f0.dtype)

    def direction(g, H):
        Hr = H + fix
        dy = -jnp.linalg.solve(Hr, g) * ycols
        return dy, -jnp.dot(g, dy)

    def status_of(V, g, dec2):
        finite = jnp.isfinite(V) & jnp.all(jnp.isfinite(g)) & jnp.isfinite(dec2)
        done = 0.5 * dec2 <= rtol * jnp.abs(V)
        return jnp.where(~finite, Status.NONFINITE, jnp.where(done, Status.CONVERGED, _RUNNING))

    y = start_point(f0, E, ycols, nu, active, fmin, fmax)
    V, g, H = full(y)
    dy, dec2 = direction(g, H)
    init = (y, V, g, dy, dec2, jnp.int32(0), status_of(V, g, dec2).astype(jnp.int32))

    def cond(state):
        return (state[-1] == _RUNNING) & (state[-2] < max_steps)

    def body(state):
        y, V, g, dy, dec2, step, _ = state
        trial = jax.vmap(lambda t: value(y + t * dy))(ts)
        ok = trial <= V - _ARMIJO * ts * dec2
        found = jnp.any(ok)
        t = ts[jnp.argmax(ok)]
        y_new = jnp.where(found, y + t * dy, y)
        V1, g1, H1 = full(y_new)
        dy1, dec2_1 = direction(g1, H1)
        st = status_of(V1, g1, dec2_1)
        st = jnp.where((st == _RUNNING) & ~found, Status.STALLED, st)
        return (y_new, V1, g1, dy1, dec2_1, step + 1, st.astype(jnp.int32))

    y, V, g, dy, dec2, step, st = lax.while_loop(cond, body, init)
    st = jnp.where(st == _RUNNING, Status.MAX_STEPS, st).astype(jnp.int32)
    return NewtonResult(
        y=y, value=V, status=st, n_steps=step, decrement=0.5 * dec2,
        grad_norm=jnp.linalg.norm(g),
    )
