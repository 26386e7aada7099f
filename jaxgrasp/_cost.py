"""The barrier cost V of Pozzi et al. 2017 (Eq. (9)-(11)) and its derivatives."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def barrier(sigma, k):
    """Return the barrier value phi(sigma) and its first two derivatives.

    ``phi = 1 / (2 sigma^2)`` for ``sigma < -k``, else ``a sigma^2 + b sigma + c`` with
    ``a = 3 / (2 k^4)``, ``b = 4 / k^3``, ``c = 3 / k^2`` (Eq. (10)): C2, increasing, convex.
    """
    inside = sigma < -k
    s_in = jnp.where(inside, sigma, -1.0)  # safe value for the branch not taken
    a, b, c = 1.5 / k**4, 4.0 / k**3, 3.0 / k**2
    phi = jnp.where(inside, 0.5 / s_in**2, (a * sigma + b) * sigma + c)
    d1 = jnp.where(inside, -1.0 / s_in**3, 2.0 * a * sigma + b)
    d2 = jnp.where(inside, 3.0 / s_in**4, 2.0 * a)
    return phi, d1, d2


def contact_terms(f, nu, active, attached, mu, fmin, fmax, k):
    """Barrier terms of every contact and their derivatives in the reduced force.

    Constraints (Eq. (9)): ``sigma_1 = fmin - f_n``, ``sigma_2 = |f| - fmax``,
    ``sigma_3 = alpha |f| - f_n`` with ``alpha = 1 / sqrt(1 + mu^2)``; sliding contacts keep
    sigma_1 and sigma_2 only, detached contacts none.

    Args:
      f: (nc, 3) reduced contact forces. nu: (nc, 3) the normal in reduced coordinates.
      active: (nc,) bool, not detached. attached: (nc,) bool.
      mu, fmin, fmax, k: scalars or (nc,).

    Returns:
      v: (nc,) summed barrier terms; g: (nc, 3) gradient; H: (nc, 3, 3) Hessian.
    """
    alpha = 1.0 / jnp.sqrt(1.0 + mu**2)
    r2 = jnp.sum(f * f, -1)
    pos = r2 > 0
    r = jnp.sqrt(jnp.where(pos, r2, 1.0))
    fhat = jnp.where(pos[:, None], f / r[:, None], 0.0)
    inv_r = jnp.where(pos, 1.0 / r, 0.0)
    r = jnp.where(pos, r, 0.0)
    fn = jnp.sum(f * nu, -1)
    p1, d1_1, d2_1 = barrier(fmin - fn, k)
    p2, d1_2, d2_2 = barrier(r - fmax, k)
    p3, d1_3, d2_3 = barrier(alpha * r - fn, k)
    act = active.astype(f.dtype)
    att = (attached & active).astype(f.dtype)
    v = act * (p1 + p2) + att * p3
    curv = (jnp.eye(3) - fhat[:, :, None] * fhat[:, None, :]) * inv_r[:, None, None]
    a3 = jnp.asarray(alpha)[..., None] * fhat - nu
    g = act[:, None] * (-d1_1[:, None] * nu + d1_2[:, None] * fhat) + att[:, None] * (
        d1_3[:, None] * a3
    )
    outer = lambda u: u[:, :, None] * u[:, None, :]  # noqa: E731
    H = act[:, None, None] * (
        d2_1[:, None, None] * outer(nu) + d2_2[:, None, None] * outer(fhat)
        + d1_2[:, None, None] * curv
    ) + att[:, None, None] * (
        d2_3[:, None, None] * outer(a3) + (d1_3 * alpha)[:, None, None] * curv
    )
    return v, g, H


def barrier_cost(f, nu, active, attached, mu, fmin, fmax, k):
    """Return V: the barrier terms summed over contacts, divided by the active contacts.

    SynGrasp's normalisation (Pozzi et al. 2017 Eq. (11) with the sum divided by the number
    of non-detached contacts). Arguments as :func:`contact_terms`.
    """
    return cost_of(jnp.sum(f * f, -1), jnp.sum(f * nu, -1), active, attached, mu, fmin, fmax,
                   k)


def contact_values(r2, fn, active, attached, mu, fmin, fmax, k):
    """Each contact's barrier terms from its squared force ``r2`` and normal force ``fn``
    (``r2`` is clamped at 0: it may come from an expansion with rounding); 0 where not
    active, no friction term where not attached."""
    alpha = 1.0 / jnp.sqrt(1.0 + mu**2)
    pos = r2 > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)
    p1 = barrier(fmin - fn, k)[0]
    p2 = barrier(r - fmax, k)[0]
    p3 = barrier(alpha * r - fn, k)[0]
    return jnp.where(active, p1 + p2, 0.0) + jnp.where(active & attached, p3, 0.0)


def cost_of(r2, fn, active, attached, mu, fmin, fmax, k):
    """:func:`barrier_cost` from each contact's squared force ``r2`` and normal force
    ``fn``: the mean of :func:`contact_values` over the active contacts."""
    v = contact_values(r2, fn, active, attached, mu, fmin, fmax, k)
    return jnp.sum(v) / jnp.maximum(jnp.sum(active), 1)


def least_terms(mu, fmin, fmax, k, iters=128):
    """Per contact, the least barrier terms an attached and a sliding contact can have.

    For any force, an attached contact's terms are at least
    ``min_{fn >= 0} phi(fmin - fn) + phi(fn - fmax) + phi((alpha - 1) fn)`` (the terms grow
    with |f| >= |fn|, and ``-fn`` is never better than ``fn``), a sliding contact's at least
    the same without the friction term. Both are convex in fn; the minimiser is found by
    bisection on the derivative, and the minimum is lowered by a relative 1e-9 so that it
    stays a lower bound despite rounding. Since V is the mean of the active contacts' terms,
    ``sum_i least_i / n_active`` bounds a configuration's optimal V from below: configurations
    whose bound exceeds the best V found so far cannot be better and need no solve.

    Args:
      mu, fmin, fmax, k: (nc,) per-contact parameters.

    Returns:
      (attached, sliding): (nc,) lower bounds of the terms of one contact.
    """
    alpha = 1.0 / jnp.sqrt(1.0 + mu**2)

    def slope(fn, friction):
        d = -barrier(fmin - fn, k)[1] + barrier(fn - fmax, k)[1]
        return d + friction * (alpha - 1.0) * barrier((alpha - 1.0) * fn, k)[1]

    def value(fn, friction):
        v = barrier(fmin - fn, k)[0] + barrier(fn - fmax, k)[0]
        return v + friction * barrier((alpha - 1.0) * fn, k)[0]

    def least(friction):
        def body(_, lo_hi):
            lo, hi = lo_hi
            mid = 0.5 * (lo + hi)
            up = slope(mid, friction) > 0
            return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

        lo, hi = lax.fori_loop(0, iters, body, (jnp.zeros_like(fmax), fmax + 1.0 + k))
        fn = 0.5 * (lo + hi)
        v = jnp.minimum(jnp.minimum(value(lo, friction), value(hi, friction)),
                        value(fn, friction))
        return v * (1.0 - 1e-9)

    return least(1.0), least(0.0)
