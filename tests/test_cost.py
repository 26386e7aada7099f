"""The barrier and its analytic derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp._cost import barrier, barrier_cost, contact_terms


@pytest.mark.parametrize("k", [1e-3, 0.1])
def test_barrier_is_c2_at_the_margin(k):
    lo, hi = barrier(-k * (1 + 1e-12), k), barrier(-k, k)
    for a, b in zip(lo, hi):
        np.testing.assert_allclose(float(a), float(b), rtol=1e-9)
    np.testing.assert_allclose(float(hi[0]), 0.5 / k**2, rtol=1e-12)


def test_barrier_derivatives_match_autodiff():
    k = 1e-2
    s = jnp.linspace(-1.0, 0.5, 301)
    phi, d1, d2 = barrier(s, k)
    f = lambda x: barrier(x, k)[0]  # noqa: E731
    np.testing.assert_allclose(d1, jax.vmap(jax.grad(f))(s), rtol=1e-10)
    np.testing.assert_allclose(d2, jax.vmap(jax.grad(jax.grad(f)))(s), rtol=1e-10)


def test_contact_terms_match_autodiff():
    rng = np.random.default_rng(0)
    nc = 5
    f = jnp.asarray(rng.normal(scale=8.0, size=(nc, 3)) + np.array([10.0, 0, 0]))
    nu = jnp.asarray(np.tile([1.0, 0, 0], (nc, 1)))
    active = jnp.array([True, True, True, False, True])
    attached = jnp.array([True, False, True, True, True])
    args = (nu, active, attached, 0.8, 1.0, 30.0, 1e-2)
    v, g, H = contact_terms(f, *args)
    V = lambda x: barrier_cost(x, *args) * jnp.sum(active)  # noqa: E731
    np.testing.assert_allclose(jnp.sum(v), V(f), rtol=1e-12)
    np.testing.assert_allclose(g, jax.grad(V)(f), rtol=1e-9, atol=1e-12)
    Hfull = jax.hessian(V)(f).reshape(3 * nc, 3 * nc)
    Hblock = np.zeros((3 * nc, 3 * nc))
    for i in range(nc):
        Hblock[3 * i:3 * i + 3, 3 * i:3 * i + 3] = H[i]
    np.testing.assert_allclose(Hblock, Hfull, rtol=1e-8, atol=1e-10)


def test_zero_force_has_finite_gradient():
    f = jnp.zeros((1, 3))
    args = (jnp.array([[1.0, 0, 0]]), jnp.array([True]), jnp.array([True]), 0.8, 1.0, 30.0, 1e-3)
    v, g, H = contact_terms(f, *args)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))
    assert np.all(np.isfinite(jax.grad(lambda x: barrier_cost(x, *args))(f)))
