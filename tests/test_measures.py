"""Classical measures (jaxgrasp.measures) against hand-computed values."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands, measures

E = np.eye(3)
OCTA = np.concatenate([E, -E])  # six contacts at +-x, +-y, +-z of a unit sphere


@pytest.fixture(scope="module")
def octa():
    """Six contacts on the axes of a unit sphere, inward normals; J = I, S = the first three
    columns of I (the three synergies move contact 1 along x, y, z)."""
    return jaxgrasp.make_grasp(OCTA, -OCTA, np.eye(18), np.eye(18)[:, :3], center=np.zeros(3))


def test_grasp_matrix_measures_by_hand(octa):
    # G G^T = [[6 I, sum skew(r)], [., sum |r|^2 I - r r^T]] = diag(6 I, 4 I): sum r = 0
    s = np.asarray(measures.singular_values_G(octa))
    np.testing.assert_allclose(s, [6**0.5] * 3 + [2.0] * 3, rtol=1e-12)
    np.testing.assert_allclose(float(measures.sigma_min_G(octa)), 2.0, rtol=1e-12)
    np.testing.assert_allclose(float(measures.isotropy_index(octa)), 2 / 6**0.5, rtol=1e-12)
    np.testing.assert_allclose(float(measures.wrench_ellipsoid_volume(octa)),
                               np.pi**3 / 6 * 6**1.5 * 8, rtol=1e-12)


def test_manipulability_by_hand(octa):
    # J S moves contact 1 (at e_x): (G^T)^+ = diag(I/6, I/4) G, so the columns of
    # (G^T)^+ J S are [e_x/6; 0], [e_y/6; e_z/4], [e_z/6; -e_y/4]
    kin = np.asarray(measures.synergy_manipulability(octa))
    np.testing.assert_allclose(kin, [(1 / 36 + 1 / 16) ** 0.5] * 2 + [1 / 6], rtol=1e-12)
    # G (S^T J^T)^+ = G [:, :3] = [I; skew(e_x)]: columns [e_x; 0], [e_y; e_z], [e_z; -e_y]
    force = np.asarray(measures.force_manipulability(octa))
    np.testing.assert_allclose(force, [2**0.5] * 2 + [1.0], rtol=1e-12)


@pytest.mark.parametrize("mu", [0.3, 1.0])
def test_ferrari_canny_by_hand(octa, mu):
    # 4 edges along the other two axes: every primitive wrench is [n + mu d; mu r x d] with
    # the moment mu times a unit axis. In the direction u = (0, 1, 1, 1) / sqrt(3) (a pure
    # moment) the support is mu / sqrt(3) for each contact, so eps_L1 <= mu / sqrt(3) and
    # eps_Linf <= 6 mu / sqrt(3); qhull finds the minimum there.
    eps = measures.ferrari_canny(octa, mu, n_edges=4)
    np.testing.assert_allclose(eps, mu / 3**0.5, rtol=1e-10)
    eps_inf = float(measures.ferrari_canny(octa, mu, norm="Linf", n_edges=4))
    if mu == 0.3:
        np.testing.assert_allclose(eps_inf, 6 * mu / 3**0.5, rtol=1e-10)
    else:  # another facet is nearer: only the bound
        assert 0 < eps_inf < 6 * mu / 3**0.5


def _minkowski_hull_epsilon(w):
    """The L-infinity epsilon the slow way: qhull of all (m + 1)^n sums of one vertex of
    each hull{0, w_i1, ..., w_im}."""
    from scipy.spatial import ConvexHull

    pts = np.zeros((1, 6))
    for wi in w:
        pts = (pts[:, None] + np.vstack([np.zeros((1, 6)), wi])[None]).reshape(-1, 6)
    return max(float((-ConvexHull(pts).equations[:, -1]).min()), 0.0)


@pytest.mark.parametrize("nc, mu, n_edges", [(3, 0.5, 4), (4, 1.0, 4), (4, 0.3, 5),
                                             (5, 0.8, 3)])
def test_ferrari_canny_linf_equals_the_hull_of_the_minkowski_sum(hand, nc, mu, n_edges):
    # the facet-normal enumeration against qhull of every vertex sum; then no sampled
    # direction has a smaller support than the enumeration's minimum
    g = hand.grasp(hands.reference_contacts(nc))
    w = np.asarray(measures.primitive_wrenches(g, mu, n_edges))
    eps = float(measures.ferrari_canny(g, mu, norm="Linf", n_edges=n_edges))
    assert eps > 0
    np.testing.assert_allclose(eps, _minkowski_hull_epsilon(w), rtol=1e-9)
    u = np.random.default_rng(nc).normal(size=(20000, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = np.maximum(np.einsum("sd,imd->sim", u, w).max(axis=2), 0.0).sum(axis=1)
    assert h.min() >= eps * (1 - 1e-12)


def test_ferrari_canny_linf_limits(hand, octa):
    # without friction the six axis contacts resist no moment; two contacts span 5 dims
    assert float(measures.ferrari_canny(octa, 0.0, norm="Linf", n_edges=4)) == 0.0
    g = hand.grasp(hands.reference_contacts(6))
    mask = np.array([True, True] + [False] * 4)
    assert float(measures.ferrari_canny(g, 1.0, norm="Linf", n_edges=4,
                                        contact_mask=mask)) == 0.0
    with pytest.raises(ValueError, match="candidate facets for 6 contacts with n_edges=64"):
        measures.ferrari_canny(g, 1.0, norm="Linf", n_edges=64)


def test_ferrari_canny_is_a_lower_bound_of_every_support(octa):
    # eps = min over unit u of max_j u . w_j: no direction may have a smaller support
    W = np.asarray(measures.primitive_wrenches(octa, 0.5, 8)).reshape(-1, 6)
    eps = measures.ferrari_canny(octa, 0.5, n_edges=8)
    u = np.random.default_rng(0).normal(size=(20000, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = (u @ W.T).max(1)
    assert eps > 0 and h.min() >= eps * (1 - 1e-12)
    assert h.min() <= 1.3 * eps  # and the sampled directions come close to it


def test_no_force_closure_gives_zero(octa):
    # frictionless contacts on a sphere: every normal passes through the centre, no moment
    assert float(measures.ferrari_canny(octa, 0.0, n_edges=4)) == 0.0
    pair = jaxgrasp.make_grasp(OCTA[:4:3], -OCTA[:4:3], np.eye(6), np.eye(6)[:, :2],
                               center=np.zeros(3))
    assert float(measures.ferrari_canny(pair, 1.0)) == 0.0  # no moment about the x axis
    assert float(measures.sigma_min_G(pair)) == pytest.approx(0.0, abs=1e-12)


def test_units_and_scaling(octa):
    # lengths x 1000: the default torque scale 1 / max|r| keeps epsilon; sigma_min(G) takes
    # the moment rows' unit (min(sqrt 6, 2 * 1000))
    big = octa.replace(points=1000 * octa.points)
    np.testing.assert_allclose(measures.ferrari_canny(big, 0.5, n_edges=4),
                               measures.ferrari_canny(octa, 0.5, n_edges=4), rtol=1e-10)
    np.testing.assert_allclose(float(measures.sigma_min_G(big)), 6**0.5, rtol=1e-12)


def test_batched_and_padded_equal_single(hand):
    gs = [hand.grasp(hands.reference_contacts(nc)) for nc in (4, 6)]
    # the 4-contact grasp padded to 6 with two contacts of the 6-contact one
    pad = gs[0].replace(points=np.concatenate([gs[0].points, gs[1].points[:2]]),
                        normals=np.concatenate([gs[0].normals, gs[1].normals[:2]]),
                        J=np.concatenate([gs[0].J, gs[1].J[:6]]),
                        contact_stiffness=gs[1].contact_stiffness)
    batch = jax.tree_util.tree_map(lambda *x: np.stack(x), pad, gs[1])
    mask = np.array([[True] * 4 + [False] * 2, [True] * 6])
    for fn in (measures.sigma_min_G, measures.isotropy_index,
               measures.synergy_manipulability, measures.force_manipulability):
        b = np.asarray(fn(batch, contact_mask=mask))
        for i, g in enumerate(gs):
            np.testing.assert_allclose(b[i], np.asarray(fn(g)), rtol=1e-10, atol=1e-12)
    eps = measures.ferrari_canny(batch, 0.8, contact_mask=mask)
    np.testing.assert_allclose(eps, [measures.ferrari_canny(g, 0.8) for g in gs], rtol=1e-10)
    assert eps.shape == (2,)


def test_sigma_min_G_does_not_depend_on_the_actuation(hand):
    g = hand.grasp(hands.reference_contacts(6))
    a = float(measures.sigma_min_G(g))
    b = float(measures.sigma_min_G(hand.grasp(hands.reference_contacts(6), synergies=1)))
    assert a == b and a > 0


def test_bad_arguments(octa):
    with pytest.raises(ValueError, match="norm: expected"):
        measures.ferrari_canny(octa, norm="L2")
    with pytest.raises(ValueError, match="n_edges: expected an integer >= 3"):
        measures.ferrari_canny(octa, n_edges=2)
    with pytest.raises(ValueError, match="mu: expected"):
        measures.ferrari_canny(octa, -1.0)
    with pytest.raises(ValueError, match="contact_mask: expected a shape that broadcasts to"):
        measures.sigma_min_G(octa, contact_mask=np.ones(5, bool))
    with pytest.raises(TypeError, match="grasp: expected a jaxgrasp.Grasp"):
        measures.sigma_min_G(np.zeros(3))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_large_batch_does_not_hang(hand):
    # 4096 grasps through the SVD-based measures (the batch size where jaxlib 0.10.2 was
    # seen to deadlock with LAPACK calls; blocked in lax.map blocks of 64)
    g = hand.grasp(hands.reference_contacts(4))
    batch = g.broadcast(4096)
    s = np.asarray(measures.force_manipulability(batch))
    assert s.shape == (4096, 3) and np.all(s == s[0])
