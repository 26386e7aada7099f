"""Gradients of PCR, PGR and the smooth PGR against finite differences (issue 4).

Every derivative is checked along a random direction against a fourth-order central
difference (5-point stencil, truncation O(h^4)), per grasp of a batch: the direction moves
only that grasp's inputs. Compiled functions are shared across the checks (one gradient
program per test) to keep the suite lean.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands

REL = 1e-5  # the bound on the relative error of a gradient
GRAVITY = jnp.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])
GRASP_FIELDS = ("points", "normals", "center", "J", "S", "contact_stiffness", "Kq", "w")
PARAM_FIELDS = ("mu", "fmin", "fmax", "k")


def five_point(f, x, d, h):
    """Fourth-order central difference of f at x along d."""
    return (8 * (f(x + h * d) - f(x - h * d)) - (f(x + 2 * h * d) - f(x - 2 * h * d))) / (12 * h)


def assert_directional(name, analytic, fd, floor=0.0):
    """Relative agreement; below ``floor`` (rounding noise) both must vanish together."""
    if abs(fd) <= floor:  # the input does not enter (e.g. k while every constraint is inside)
        assert abs(analytic) <= floor, f"{name}: analytic {analytic:.3e}, finite difference 0"
        return
    rel = abs(analytic - fd) / abs(fd)
    assert rel <= REL, f"{name}: analytic {analytic:.10e} vs finite difference {fd:.10e} ({rel:.1e})"


@pytest.fixture(scope="module")
def two_grasps(hand):
    """Two 4-contact grasps at different postures, loaded by a weight, with per-grasp params.

    fmax = 2.5 makes the upper force limit matter (the optimal forces reach about 2); the
    second grasp's fmin = 2.2 cannot be met everywhere, so its optimum lies where the barrier
    margin k matters too. Every input family then has a gradient well above rounding noise.
    """
    rng = np.random.default_rng(3)
    contacts = hands.reference_contacts(4)
    gs = [hand.grasp(contacts, q=hand.q0 + 0.05 * rng.standard_normal(hand.nq), w=GRAVITY * s)
          for s in (1.0, 0.5)]
    g = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *gs)
    p = jaxgrasp.QualityParams(mu=jnp.full((2, 4), 0.8), fmin=jnp.array([[1.0] * 4, [2.2] * 4]),
                               fmax=jnp.full((2, 4), 2.5), k=jnp.full((2, 4), 1e-3))
    return g, p


def _check_all_families(f, g, p, rng):
    """``f(g, p)`` -> values (n,), grasp i's depending on grasp i's inputs only."""
    gg, gp = jax.grad(lambda g, p: jnp.sum(f(g, p)), argnums=(0, 1))(g, p)
    for i in range(g.points.shape[0]):
        for name in GRASP_FIELDS + PARAM_FIELDS:
            src, grad = (g, gg) if name in GRASP_FIELDS else (p, gp)
            x = getattr(src, name)
            d = np.zeros(x.shape)
            d[i] = rng.standard_normal(x.shape[1:])
            d = jnp.asarray(d)
            h = 1e-4 * (float(jnp.max(jnp.abs(x[i]))) or 1.0)  # relative to the input's scale

            def along(xx, name=name, i=i):  # grasp i's value alone: no other's rounding
                if name in GRASP_FIELDS:
                    return f(g.replace(**{name: xx}), p)[i]
                return f(g, p.replace(**{name: xx}))[i]

            # the solves stop at a relative gap of 1e-12 (newton_rtol): a difference quotient
            # below 1e-11 |value| / h is noise
            floor = 1e-11 * abs(float(f(g, p)[i])) / h
            assert_directional(f"grasp {i} {name}", float(jnp.sum(getattr(grad, name) * d)),
                               float(five_point(along, x, d, h)), floor)


@pytest.mark.slow
def test_pcr_gradient_every_input_family(two_grasps):
    g, p = two_grasps

    def f(g, p):
        return jaxgrasp.pcr(g, p).value

    r = jaxgrasp.pcr(g, p)
    assert np.all(np.asarray(r.status) == 0)
    _check_all_families(f, g, p, np.random.default_rng(0))
    # Kz does not enter the model (range(E) depends on S, Kq, J, K, G only)
    gKz = jax.grad(lambda kz: jnp.sum(f(g.replace(Kz=kz), p)))(g.Kz)
    assert float(jnp.max(jnp.abs(gKz))) == 0.0


@pytest.mark.slow
def test_configuration_gradient_with_sliding_contacts(two_grasps):
    # sliding and detached contacts differentiate through their own selection bases
    g, p = two_grasps
    states = jnp.array([1, 1, 2, 1])  # 10 components: E limited by the 3 synergies

    def f(g, p):
        return jaxgrasp.configuration_quality(g, states, p).value

    r = jaxgrasp.configuration_quality(g, states, p)
    assert np.all(np.asarray(r.status) == 0) and np.all(np.asarray(r.value) > 0)
    _check_all_families(f, g, p, np.random.default_rng(1))


@pytest.mark.slow
def test_gradient_through_the_hand_posture_and_contact_positions(hand):
    links = [(f, l) for f, l, _ in hands.reference_contacts(4)]
    t0 = jnp.array([t for _, _, t in hands.reference_contacts(4)])

    def f(q, t):
        contacts = [(fi, li, t[j]) for j, (fi, li) in enumerate(links)]
        return jaxgrasp.pcr(hand.grasp(contacts, q=q, w=GRAVITY), convention="syngrasp").value

    q0 = jnp.asarray(hand.q0)
    gq, gt = jax.grad(f, argnums=(0, 1))(q0, t0)
    rng = np.random.default_rng(2)
    dq, dt = jnp.asarray(rng.standard_normal(q0.shape)), jnp.asarray(rng.standard_normal(4))
    assert_directional("q", float(gq @ dq), float(five_point(lambda q: f(q, t0), q0, dq, 1e-4)))
    assert_directional("t", float(gt @ dt), float(five_point(lambda t: f(q0, t), t0, dt, 1e-4)))


@pytest.mark.slow
def test_jit_and_vmap_of_grad(two_grasps):
    g, p = two_grasps

    def one(S, g1, p1):
        return jaxgrasp.pcr(g1.replace(S=S), p1).value

    batched = jax.jit(jax.vmap(jax.grad(one)))(g.S, g, p)
    direct = jax.grad(lambda S: jnp.sum(jaxgrasp.pcr(g.replace(S=S), p).value))(g.S)
    np.testing.assert_allclose(batched, direct, rtol=1e-9, atol=1e-12 * float(jnp.max(
        jnp.abs(direct))))


def test_bad_grasp_in_a_batch_does_not_poison_a_shared_gradient(two_grasps):
    g, p = two_grasps
    g = g.replace(J=g.J.at[1, 0, 0].set(jnp.nan))

    def f(S):
        v = jaxgrasp.pcr(g.replace(S=jnp.broadcast_to(S, g.S.shape)), p).value
        return jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0))

    r = jaxgrasp.pcr(g, p)
    assert int(r.status[1]) == jaxgrasp.Status.NONFINITE and np.isnan(float(r.value[1]))
    grad = jax.grad(f)(g.S[0])
    good = jax.grad(lambda S: jaxgrasp.pcr(
        jax.tree_util.tree_map(lambda x: x[0], g).replace(S=S),
        jax.tree_util.tree_map(lambda x: x[0], p)).value)(g.S[0])
    assert np.all(np.isfinite(np.asarray(grad)))
    np.testing.assert_allclose(grad, good, rtol=1e-9)


def test_infeasible_configuration_has_zero_gradient(two_grasps):
    # two attached contacts: 6 force components, K^(1/2) G^T of rank < 6 here -> value 0
    g, p = two_grasps
    g0 = jax.tree_util.tree_map(lambda x: x[0], g)
    p0 = jax.tree_util.tree_map(lambda x: x[0], p)
    states = jnp.array([1, 3, 3, 3])
    r = jaxgrasp.configuration_quality(g0, states, p0)
    assert int(r.status) == jaxgrasp.Status.INFEASIBLE
    gg = jax.grad(lambda g: jaxgrasp.configuration_quality(g, states, p0).value)(g0)
    for leaf in jax.tree_util.tree_leaves(gg):
        assert np.all(np.asarray(leaf) == 0.0)


@pytest.mark.slow
def test_pgr_gradient_is_that_of_its_best_configuration(ref_grasps):
    g = ref_grasps[5].replace(w=GRAVITY)
    p = jaxgrasp.QualityParams()
    best = jaxgrasp.pgr(g, p, convention="syngrasp")
    assert int(best.status) == 0

    def f_pgr(g, p):
        return jaxgrasp.pgr(g, p, convention="syngrasp").value

    def f_best(g, p):
        return jaxgrasp.configuration_quality(g, best.states, p, convention="syngrasp").value

    g_pgr = jax.grad(f_pgr, argnums=(0, 1))(g, p)
    g_best = jax.grad(f_best, argnums=(0, 1))(g, p)
    for a, b in zip(jax.tree_util.tree_leaves(g_pgr), jax.tree_util.tree_leaves(g_best)):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12)
    # and it is the derivative of the PGR itself where the best configuration stays the same
    d = jnp.asarray(np.random.default_rng(4).standard_normal(g.points.shape))
    fd = five_point(lambda x: f_pgr(g.replace(points=x), p), g.points, d, 1e-4)
    assert_directional("pgr points", float(jnp.sum(g_pgr[0].points * d)), float(fd))


@pytest.mark.slow
def test_smooth_pgr_bounds_limit_and_gradient(ref_grasps):
    g = ref_grasps[4].replace(w=GRAVITY)
    exact = jaxgrasp.pgr(g, convention="syngrasp")

    def smooth(x, T):
        return jaxgrasp.pgr_smooth(g.replace(points=x), temperature=T, convention="syngrasp")

    for T in (2.0, 0.5, 1e-3):
        r = smooth(g.points, T)
        assert int(r.n_unconverged) == 0
        np.testing.assert_allclose(float(r.max_value), float(exact.value), rtol=1e-9)
        assert float(r.max_value) <= float(r.value) <= float(
            r.max_value) + T * np.log(int(r.n_used)) + 1e-9
    np.testing.assert_allclose(float(smooth(g.points, 1e-3).value), float(exact.value),
                               rtol=1e-6)

    grad = jax.grad(lambda x, T: smooth(x, T).value)
    d = jnp.asarray(np.random.default_rng(5).standard_normal(g.points.shape))
    fd = five_point(lambda x: smooth(x, 2.0).value, g.points, d, 1e-4)
    assert_directional("smooth pgr points", float(jnp.sum(grad(g.points, 2.0) * d)), float(fd))
    # as T -> 0 the gradient tends to the exact PGR's (best configuration unique here)
    g_exact = jax.grad(lambda x: jaxgrasp.pgr(g.replace(points=x), convention="syngrasp")
                       .value)(g.points)
    np.testing.assert_allclose(grad(g.points, 1e-3), g_exact, rtol=1e-6,
                               atol=1e-9 * float(jnp.max(jnp.abs(g_exact))))
