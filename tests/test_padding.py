"""Padded contacts (contact_mask): mixed-nc batches equal the unpadded grasps."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import Status, hands

NC_MAX = 5


def _pad(g, slots, rng):
    """Place the contacts of g in ``slots`` of NC_MAX; fill the others with junk (NaN too)."""
    nq = g.nq
    pts = rng.normal(size=(NC_MAX, 3)) * 50
    nrm = np.full((NC_MAX, 3), np.nan)
    J = rng.normal(size=(NC_MAX, 3, nq))
    K = np.full((NC_MAX, 3), -7.0)
    pts[slots], nrm[slots] = np.asarray(g.points), np.asarray(g.normals)
    J[slots] = np.asarray(g.J).reshape(g.nc, 3, nq)
    K[slots] = np.broadcast_to(np.asarray(g.contact_stiffness), (g.nc, 3))
    mask = np.zeros(NC_MAX, bool)
    mask[slots] = True
    padded = g.replace(points=jnp.asarray(pts), normals=jnp.asarray(nrm),
                       J=jnp.asarray(J.reshape(3 * NC_MAX, nq)), contact_stiffness=jnp.asarray(K))
    return padded, mask


@pytest.fixture(scope="module")
def mixed():
    hand = hands.paradigmatic()
    rng = np.random.default_rng(0)
    g3 = hand.grasp(hands.reference_contacts(3))
    g4 = hand.grasp(hands.reference_contacts(4))
    g5 = hand.grasp(hands.reference_contacts(5))
    items = [(g3, [0, 1, 2]), (g4, [0, 2, 3, 4]), (g5, [0, 1, 2, 3, 4])]  # a gap in the middle
    padded = [_pad(g, slots, rng) for g, slots in items]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[p for p, _ in padded])
    mask = np.stack([m for _, m in padded])
    return items, batch, mask


@pytest.mark.parametrize("method", ["pcr", pytest.param("exact", marks=pytest.mark.slow),
                                    pytest.param("h1", marks=pytest.mark.slow),
                                    pytest.param("h2", marks=pytest.mark.slow)])
def test_padded_batch_equals_unpadded_grasps(mixed, method):
    items, batch, mask = mixed
    params = jaxgrasp.QualityParams()

    def score(g, **kw):
        if method == "pcr":
            return jaxgrasp.pcr(g, params, convention="syngrasp", **kw)
        return jaxgrasp.pgr(g, params, method=method, convention="syngrasp", **kw)

    res = score(batch, contact_mask=mask)
    for i, (g, slots) in enumerate(items):
        ref = score(g)
        np.testing.assert_allclose(res.value[i], ref.value, rtol=1e-10, atol=1e-300)
        assert int(res.status[i]) == int(ref.status)
        assert int(res.n_configurations[i]) == int(ref.n_configurations)
        states = np.asarray(res.states[i])
        np.testing.assert_array_equal(states[slots], ref.states)
        assert np.all(np.delete(states, slots) == 3)
        lam = np.asarray(res.lam[i]).reshape(NC_MAX, 3)
        np.testing.assert_allclose(lam[slots], np.asarray(ref.lam).reshape(-1, 3), rtol=1e-7,
                                   atol=1e-9 * np.abs(lam).max())
        assert np.all(np.delete(lam, slots, axis=0) == 0)


@pytest.mark.slow
def test_h2_with_fewer_real_contacts_than_h(mixed):
    items, batch, mask = mixed
    small = mask.copy()
    small[0] = [True, True, False, False, False]  # 2 real contacts < h = 3
    res = jaxgrasp.pgr(batch, method="h2", h=3, contact_mask=small)
    assert float(res.value[0]) == 0.0 and int(res.n_configurations[0]) == 0
    assert int(res.status[0]) == Status.INFEASIBLE
    assert np.all(np.asarray(res.value[1:]) > 1)  # the others are not poisoned


@pytest.mark.slow
def test_configuration_quality_and_gradient_ignore_padding(mixed):
    items, batch, mask = mixed
    g4, slots = items[1]
    p4, m4 = jax.tree_util.tree_map(lambda x: x[1], batch), mask[1]
    states = np.full(NC_MAX, 1)  # the padded slot says attached: it is detached anyway
    a = jaxgrasp.configuration_quality(p4, states, contact_mask=m4)
    b = jaxgrasp.configuration_quality(g4, np.ones(4, int))
    np.testing.assert_allclose(a.value, b.value, rtol=1e-10)
    grad = jax.grad(lambda x: jaxgrasp.pcr(p4.replace(points=x), contact_mask=m4).value)(
        p4.points)
    ref = jax.grad(lambda x: jaxgrasp.pcr(g4.replace(points=x)).value)(g4.points)
    np.testing.assert_allclose(np.asarray(grad)[slots], ref, rtol=1e-7, atol=1e-12)
    assert np.all(np.delete(np.asarray(grad), slots, axis=0) == 0)


def test_bad_contact_mask(mixed):
    _, batch, mask = mixed
    with pytest.raises(TypeError, match=r"^contact_mask: expected booleans \(True = a real"
                                        r" contact\), got dtype int64$"):
        jaxgrasp.pcr(batch, contact_mask=mask.astype(int))
    with pytest.raises(ValueError, match=r"^contact_mask: expected a shape that broadcasts to \(3,"
                                         r" 5\), got \(3, 4\)$"):
        jaxgrasp.pcr(batch, contact_mask=np.ones((3, 4), bool))


@pytest.mark.slow
def test_smooth_pgr_ignores_padding(mixed):
    """With contact_mask, the configurations that attach or slide a padded contact are left
    out: the smooth PGR of the padded grasp is the unpadded one's."""
    items, batch, mask = mixed
    res = jaxgrasp.pgr_smooth(batch, temperature=0.5, method="h2", contact_mask=mask)
    for i, (g, _) in enumerate(items):
        ref = jaxgrasp.pgr_smooth(g, temperature=0.5, method="h2")
        np.testing.assert_allclose(res.value[i], ref.value, rtol=1e-10)
        np.testing.assert_allclose(res.max_value[i], ref.max_value, rtol=1e-10)
        assert int(res.n_used[i]) == int(ref.n_used)


@pytest.mark.slow
def test_stack_pads_and_masks(mixed):
    items, _, _ = mixed
    grasps = [g for g, _ in items]
    g, mask = jaxgrasp.stack(grasps)
    assert g.batch_shape == (3,) and g.nc == 5
    np.testing.assert_array_equal(np.asarray(mask).sum(1), [3, 4, 5])
    res = jaxgrasp.pgr(g, method="h2", contact_mask=mask)
    for i, one in enumerate(grasps):
        ref = jaxgrasp.pgr(one, method="h2")
        np.testing.assert_allclose(res.value[i], ref.value, rtol=1e-10)
        np.testing.assert_array_equal(np.asarray(res.states[i])[:one.nc], ref.states)
    # padding gets the one set of stand-ins: at the centre, normal +z, no Jacobian
    pts, nrm = np.asarray(g.points[0, 3:]), np.asarray(g.normals[0, 3:])
    np.testing.assert_array_equal(pts, np.broadcast_to(np.asarray(g.center[0]), pts.shape))
    np.testing.assert_array_equal(nrm, np.tile([0.0, 0.0, 1.0], (2, 1)))
    assert not np.any(np.asarray(g.J[0, 9:]))
    with pytest.raises(ValueError, match="grasps: expected at least one"):
        jaxgrasp.stack([])
    with pytest.raises(ValueError, match=r"grasps\[0\]: expected an unbatched grasp"):
        jaxgrasp.stack([g])
    with pytest.raises(ValueError, match=r"grasps\[2\].*nc <= 4"):
        jaxgrasp.stack(grasps, nc=4)
