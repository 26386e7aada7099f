"""One configuration's minimisation ``min_y V(f0 + E y)``: the reduced cost as a pytree.

A :class:`Problem` holds what V needs (the particular force, the basis of the controllable
internal forces, the contacts' normals, states and limits); its methods are the cost, its
gradient and Hessian in y, the cost along a line (for the line search) and the two
least-squares start points. The equations are in :mod:`jaxgrasp._cost` (Pozzi et al. 2017,
Eq. (9)-(11)).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxgrasp._cost import barrier_cost, contact_terms, cost_of
from jaxgrasp._linalg import spd_solve

#: a contact force below this times (k + the largest force) is at its apex
APEX = 1e-9


def _least_squares(a, b, ycols):
    """``argmin_y |a y - b|`` over the used columns (a tiny ridge keeps it regular)."""
    AtA = a.T @ a
    reg = 1e-9 * (jnp.trace(AtA) + 1e-300) / a.shape[1]
    AtA = AtA + jnp.diag(jnp.where(ycols, reg, 1.0))
    return spd_solve(AtA, a.T @ b) * ycols


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Problem:
    """One minimisation ``min_y V(f0 + E y)`` (leaves may be batched; the methods take an
    unbatched problem: vmap them)."""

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

    def cost_functions(self):
        """``(value, value_grad_hessian, line)``: V, ``(V, dV/dy, d2V/dy2)`` and the line
        ``(y, dy) -> (t -> V(y + t dy))`` as functions of y. What they share is computed
        here, once: called outside a loop, it stays out of the loop's body."""
        f0, E, nu, active, attached = self.f0, self.E, self.nu, self.active, self.attached
        mu, fmin, fmax, k = self.mu, self.fmin, self.fmax, self.k
        nc = nu.shape[0]
        n_act = jnp.maximum(jnp.sum(active), 1).astype(f0.dtype)
        Eb = E.reshape(nc, 3, -1)

        def value(y):
            f = (f0 + E @ y).reshape(nc, 3)
            return barrier_cost(f, nu, active, attached, mu, fmin, fmax, k)

        def value_grad_hessian(y):
            f = (f0 + E @ y).reshape(nc, 3)
            v, g, H = contact_terms(f, nu, active, attached, mu, fmin, fmax, k)
            gy = jnp.einsum("ikz,ik->z", Eb, g) / n_act
            Hy = jnp.einsum("ikz,ikl,ilw->zw", Eb, H, Eb) / n_act
            return jnp.sum(v) / n_act, gy, Hy

        def line(y, dy):
            # a trial of the line search costs the barriers only: |f|^2 and f_n are
            # quadratic and linear in t
            fy = (f0 + E @ y).reshape(nc, 3)
            fd = (E @ dy).reshape(nc, 3)
            a, b, c = jnp.sum(fy * fy, -1), 2.0 * jnp.sum(fy * fd, -1), jnp.sum(fd * fd, -1)
            p, q = jnp.sum(fy * nu, -1), jnp.sum(fd * nu, -1)

            def at(t):
                return cost_of(a + t * (b + t * c), p + t * q, active, attached, mu, fmin,
                               fmax, k)

            return at

        return value, value_grad_hessian, line

    def value(self, y):
        """V at y."""
        return self.cost_functions()[0](y)

    def value_grad_hessian(self, y):
        """``(V, dV/dy, d2V/dy2)`` at y, from the per-contact terms."""
        return self.cost_functions()[1](y)

    def line(self, y, dy):
        """``t -> V(y + t dy)`` from per-contact dot products (see :meth:`cost_functions`)."""
        return self.cost_functions()[2](y, dy)

    def start_point(self):
        """A starting y: normal forces closest (least squares) to ``(fmin + fmax) / 2``."""
        nc = self.nu.shape[0]
        Eb = self.E.reshape(nc, 3, -1)
        a = jnp.einsum("ikz,ik->iz", Eb, self.nu) * self.active[:, None]
        b = (0.5 * (self.fmin + self.fmax)
             - jnp.sum(self.f0.reshape(nc, 3) * self.nu, -1)) * self.active
        return _least_squares(a, b, self.ycols)

    def axis_point(self):
        """A starting y: forces closest (least squares) to ``(fmin + fmax) / 2`` along each
        active contact's normal, i.e. also with the least tangential force (the axis of the
        friction cone, where friction and both force limits are farthest)."""
        nc = self.nu.shape[0]
        on = self.active[:, None]
        a = (self.E.reshape(nc, 3, -1) * on[:, :, None]).reshape(3 * nc, -1)
        b = ((0.5 * (self.fmin + self.fmax))[:, None] * self.nu
             - self.f0.reshape(nc, 3)) * on
        return _least_squares(a, b.reshape(3 * nc), self.ycols)

    def off_apex(self, y):
        """Whether no active contact that y moves has its force at the apex of its cone.

        At ``f_i = 0`` V is not differentiable (``|f_i|`` in sigma_2 and sigma_3 has a
        kink), and :func:`jaxgrasp._cost.contact_terms` takes ``f_hat = 0`` there and drops
        the curvature ``d1 / |f_i|``: the Newton step is then no descent direction (it is
        long along the directions whose curvature is only that dropped term, and every trial
        length increases V), and a force of rounding size makes that curvature so large that
        the decrement passes the convergence test away from the optimum. A zero wrench gives
        f0 = 0, so y = 0 puts every contact there. Contacts whose force no y changes (their
        rows of E are zero) do not count: their terms are constant.
        """
        nc = self.nu.shape[0]
        f = (self.f0 + self.E @ y).reshape(nc, 3)
        r2 = jnp.sum(f * f, -1)
        moves = jnp.any(self.E.reshape(nc, -1) != 0, -1)
        tol = APEX * (self.k + jnp.sqrt(jnp.max(r2)))
        return jnp.all(~(self.active & moves) | (r2 > tol * tol))
