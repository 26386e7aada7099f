"""The barrier cost V of Pozzi et al. 2017 (Eq. (9)-(11)) and its derivatives."""

from __future__ import annotations

import jax.numpy as jnp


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
    alpha = 1.0 / jnp.sqrt(1.0 + mu**2)
    r2 = jnp.sum(f * f, -1)
    pos = r2 > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)
    fn = jnp.sum(f * nu, -1)
    p1 = barrier(fmin - fn, k)[0]
    p2 = barrier(r - fmax, k)[0]
    p3 = barrier(alpha * r - fn, k)[0]
    v = jnp.where(active, p1 + p2, 0.0) + jnp.where(active & attached, p3, 0.0)
    return jnp.sum(v) / jnp.maximum(jnp.sum(active), 1)
