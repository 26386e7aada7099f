"""A lower bound on the optimal V of H2's configurations from one dual point per grasp.

An H2 configuration attaches a set A of h contacts and detaches the rest. Its forces are
``lam = f0 + E y``; every such force balances the wrench, ``sum_{i in A} G_i lam_i = -w``, so
its optimal V is at least the least V over all balancing forces. For any ``nu`` in R^6,
weak duality bounds that from below (Boyd and Vandenberghe, Convex Optimization, Sec. 5.1):

    V*(A) >= sum_{i in A} psi_i(nu) + nu^T w,
    psi_i(nu) = min_f  t_i(f) / h + (G_i^T nu)^T f,

with t_i the barrier terms of an attached contact (:func:`jaxgrasp._cost.contact_terms`),
convex in the world force f. ``nu = 0`` gives the bound of :func:`jaxgrasp._cost.least_terms`
(the mean of the least terms); the multiplier of a good configuration found so far gives a
bound that is tight at that configuration and prunes many of the others. Whatever ``nu`` is,
the bound is valid: ``nu`` only decides how tight it is. Each ``psi_i`` is a 3-variable
convex problem per contact, shared by every configuration that attaches the contact, so one
``nu`` costs one small Newton solve per contact, not per configuration.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._cost import contact_terms, contact_values
from jaxgrasp._linalg import spd_solve
from jaxgrasp._newton import converged

#: Newton iterations of each psi_i at most; a contact that has not converged by then
#: contributes no bound (-inf)
MAX_ITER = 40
#: a psi_i counts as converged when the Newton estimate of its gap, delta^2 / 2, is below
#: this times the value's scale (:func:`jaxgrasp._newton.converged`; the same as
#: ``delta^2 <= 1e-12 * scale``: halving is exact in binary floating point)
CONVERGED_RTOL = 5e-13
#: the bound is lowered by this relative margin (and by 5 decrements) so that rounding in
#: psi_i, in the sum over contacts and in the Newton solves of the configurations never
#: makes it exceed the optimum it bounds
MARGIN_RTOL = 1e-9
# step sizes tried in each Newton iteration, in turn: 4^-j, j < _N_STEPS
_N_STEPS = 8


def multiplier(G_blocks, lam, normals, mu, fmin, fmax, k):
    """The least-squares multiplier ``nu`` of a solved configuration's h attached contacts:
    ``argmin |grad t(lam) / h + G_A^T nu|`` (zero residual at the optimum when the
    configuration controls every internal force).

    Args:
      G_blocks: (6, h, 3) the contacts' columns of G. lam: (h, 3) their world forces.
      normals: (h, 3). mu, fmin, fmax, k: (h,).
    """
    h = lam.shape[0]
    on = jnp.ones(h, bool)
    _, g, _ = contact_terms(lam, normals, on, on, mu, fmin, fmax, k)
    Ga = G_blocks.reshape(6, 3 * h)
    return spd_solve(Ga @ Ga.T, -(Ga @ g.reshape(3 * h)) / h)


def least_terms_point(normals, fmin, fmax):
    """(m, 3) the forces of an attached contact's least terms' bound: the normal force at
    (fmin + fmax)/2 (a start for :func:`conjugate_bounds`)."""
    return normals * (0.5 * (fmin + fmax))[..., None]


def _terms(f, normals, mu, fmin, fmax, k):
    """The barrier terms of attached contacts (m,) at world forces f (m, 3)."""
    on = jnp.ones(f.shape[0], bool)
    return contact_values(jnp.sum(f * f, -1), jnp.sum(f * normals, -1), on, on, mu, fmin,
                          fmax, k)


def conjugate_bounds(c, normals, mu, fmin, fmax, k, h, f0=None):
    """Per contact, a lower bound of ``min_f t(f) / h + c^T f`` (-inf where unsure), and the
    last iterate (a warm start for a nearby ``c``).

    Damped Newton from ``f0`` (default: the point of the least terms, the normal force at
    (fmin + fmax)/2), all contacts at once; each iteration takes the first of the step
    sizes ``1, 1/4, ..., 4^-7`` that lowers the value. A contact has converged when half
    its Newton decrement ``delta^2`` is below ``CONVERGED_RTOL`` times the value's scale
    ``t / h + |c^T f|`` (which bounds its rounding; :func:`jaxgrasp._newton.converged`).
    The bound is the value at the last iterate less five decrements ``delta^2`` and
    ``MARGIN_RTOL`` of that scale; -inf where the solve did not converge.

    Args:
      c: (m, 3) linear terms (``G_i^T nu``). normals: (m, 3). mu, fmin, fmax, k: (m,).
      h: the configurations' number of attached contacts. f0: (m, 3) or None.
    """
    m = c.shape[0]
    on = jnp.ones(m, bool)

    def value(f):
        return _terms(f, normals, mu, fmin, fmax, k) / h + jnp.sum(c * f, -1)

    def newton(f):
        """Newton step, decrement, value and the value's scale at f."""
        v, g, H = contact_terms(f, normals, on, on, mu, fmin, fmax, k)
        g = g / h + c
        d = -jax.vmap(spd_solve)(H / h, g)
        cf = jnp.sum(c * f, -1)
        return d, -jnp.sum(g * d, -1), v / h + cf, v / h + jnp.abs(cf)

    def running(dec, size):
        return ~converged(0.5 * dec, size, CONVERGED_RTOL)

    def cond(s):
        it, _, _, dec, _, size = s
        return (it < MAX_ITER) & jnp.any(running(dec, size) & jnp.isfinite(dec))

    def body(s):
        it, f, d, dec, F, size = s
        live = running(dec, size) & jnp.isfinite(dec)

        def try_step(b):
            j, step, done = b
            t = 4.0 ** -j.astype(F.dtype)
            ok = ~done & (value(f + t * d) < F)
            return j + 1, jnp.where(ok, t, step), done | ok

        _, step, _ = lax.while_loop(lambda b: (b[0] < _N_STEPS) & jnp.any(~b[2]), try_step,
                                    (jnp.int32(0), jnp.zeros(m), ~live))
        moved = step > 0
        f = jnp.where(moved[:, None], f + step[:, None] * d, f)
        d, dec_new, F_new, size_new = newton(f)
        # a live contact no step improves has stalled: unconverged (inf) from now on
        dec = jnp.where(moved, dec_new, jnp.where(live, jnp.inf, dec))
        return (it + 1, f, d, dec, jnp.where(moved, F_new, F),
                jnp.where(moved, size_new, size))

    if f0 is None:
        f0 = least_terms_point(normals, fmin, fmax)
    _, f, _, dec, F, size = lax.while_loop(cond, body, (0, f0) + newton(f0))
    ok = jnp.isfinite(F) & (dec >= 0) & ~running(dec, size)
    return jnp.where(ok, F - 5.0 * dec - MARGIN_RTOL * size, -jnp.inf), f


def dual_bound_terms(G_blocks, normals, w, mu, fmin, fmax, k, nu, h, f0=None):
    """``(psi, offset, f)`` of one grasp for the multiplier ``nu``: a configuration
    attaching the set A of h contacts has ``V* >= sum_{i in A} psi_i + offset`` (lowered by
    :func:`bound_of` for rounding); f (nc, 3) are the minimisers, a warm start for the next
    ``nu`` (``f0``).

    Args:
      G_blocks: (6, nc, 3). normals: (nc, 3). w: (6,). mu, fmin, fmax, k: (nc,). nu: (6,).
    """
    c = jnp.einsum("aik,a->ik", G_blocks, nu)
    psi, f = conjugate_bounds(c, normals, mu, fmin, fmax, k, h, f0)
    return psi, jnp.dot(nu, w), f


def bound_of(attached, psi, offset):
    """The bound of a configuration whose attached contacts are ``attached`` (nc,) bool."""
    terms = jnp.where(attached, psi, 0.0)
    total = jnp.sum(terms) + offset
    scale = jnp.sum(jnp.abs(terms)) + jnp.abs(offset)
    return jnp.where(jnp.isfinite(total), total - MARGIN_RTOL * scale, -jnp.inf)
