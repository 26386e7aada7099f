"""A batch of grasps is one work queue: each grasp's result equals scoring it alone.

Mixed-nc batches (padded to a common nc) with an infeasible, a non-finite and an invalid
member, every method and both conventions; configurations agree alone and in a batch to
1e-10 and the returned forces balance the wrench to 1e-12 of their size.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import Status, db
from jaxgrasp._grasp import grasp_matrix

FIELDS = ("status", "n_configurations", "n_solved", "n_feasible", "n_unconverged")


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """12 grasps of 3..5 contacts padded to 5; row 9 has 2 real contacts (infeasible),
    row 10 a NaN point (non-finite), row 11 a negative stiffness (invalid)."""
    path = db.example_db(tmp_path_factory.mktemp("q") / "db.h5", n=12, nc_range=(3, 5), seed=3)
    data = db.read(path)
    rows = np.arange(12)
    g = data.grasps(rows)
    mask = np.array(data.mask[rows])
    mask[9] = False
    mask[9, np.flatnonzero(data.mask[9])[:2]] = True
    g = g.replace(points=g.points.at[10, 0, 0].set(jnp.nan),
                  contact_stiffness=jnp.broadcast_to(g.contact_stiffness, g.points.shape)
                  .at[11, 1, 2].set(-1.0))
    return g, jnp.asarray(mask)


def _one(g, i):
    return jax.tree_util.tree_map(lambda x: x[i:i + 1], g)


# the fast tier keeps one method and convention; the others are slow (a program each)
@pytest.mark.parametrize("convention", ["paper", pytest.param("syngrasp", marks=pytest.mark.slow)])
@pytest.mark.parametrize("method", ["exact", pytest.param("h1", marks=pytest.mark.slow),
                                    pytest.param("h2", marks=pytest.mark.slow)])
def test_each_grasp_of_a_batch_equals_the_grasp_alone(batch, method, convention):
    g, mask = batch
    params = jaxgrasp.QualityParams()
    res = jax.device_get(jaxgrasp.pgr(g, params, method=method, convention=convention,
                                      contact_mask=mask))
    assert int(res.status[9]) == Status.INFEASIBLE and float(res.value[9]) == 0.0
    assert int(res.status[10]) == Status.NONFINITE and np.isnan(res.value[10])
    assert int(res.status[11]) == Status.INVALID and np.isnan(res.value[11])
    assert np.all(res.value[:9] > 0) if method != "h1" else np.all(res.value[:9] >= 0)
    for i in range(12):
        alone = jax.device_get(jaxgrasp.pgr(_one(g, i), params, method=method,
                                            convention=convention, contact_mask=mask[i:i + 1]))
        np.testing.assert_allclose(res.value[i], alone.value[0], rtol=1e-10)
        np.testing.assert_array_equal(res.states[i], alone.states[0])
        for name in FIELDS:
            assert int(getattr(res, name)[i]) == int(getattr(alone, name)[0]), (i, name)


def test_configurations_alone_and_in_a_batch_agree(batch):
    """Random configurations of random grasps: values alone and batched agree to 1e-10
    relative, and ``|G lam + w| <= 1e-12 |lam|``."""
    g, mask = batch
    rng = np.random.default_rng(0)
    n = 96
    rows = rng.integers(0, 9, n)
    gs = jax.tree_util.tree_map(lambda x: x[rows], g)
    ms = mask[rows]
    states = rng.integers(1, 4, size=(n, g.nc)).astype(np.int32)
    together = jax.device_get(jaxgrasp.configuration_quality(gs, states, contact_mask=ms))
    assert np.sum(together.value > 0) > 20
    for i in range(n):
        alone = jax.device_get(jaxgrasp.configuration_quality(
            _one(gs, i), states[i:i + 1], contact_mask=ms[i:i + 1]))
        np.testing.assert_allclose(together.value[i], alone.value[0], rtol=1e-10)
        if together.value[i] > 0:
            G = np.asarray(grasp_matrix(gs.points[i], gs.center[i]))
            lam = together.lam[i]
            assert np.linalg.norm(G @ lam + np.asarray(gs.w[i])) <= 1e-12 * np.linalg.norm(lam)


def test_active_first_equals_the_stable_sort():
    """H2's sub-problems take each configuration's non-detached contacts first."""
    from jaxgrasp._states import active_first

    rng = np.random.default_rng(1)
    for nc in (1, 2, 5, 15):
        states = rng.integers(1, 4, (300, nc))
        states[:30] = 3  # nothing active
        for h in range(1, nc + 1):
            want = np.argsort(states == 3, axis=1, kind="stable")[:, :h]
            np.testing.assert_array_equal(active_first(jnp.asarray(states), h), want)


@pytest.mark.slow
def test_sub_problems_in_contact_space_equal_the_full_problems(tmp_path):
    """H2's sub-problems (at most h non-detached contacts, solved on those contacts only and
    in contact space, ``C = W Kq^-1 W^T`` by Woodbury's identity) equal the full
    configurations solved in joint space, to 1e-10 relative."""
    from jaxgrasp._configuration import solve_gathered
    from jaxgrasp._prepare import flatten, prepare, with_inverse_stiffness

    path = db.example_db(tmp_path / "power.h5", n=4, nc_range=(9, 15), seed=5)
    data = db.read(path)
    params = jaxgrasp.QualityParams()
    flat, fparams, _, mask, _ = flatten(data.grasps(), params, jnp.asarray(data.mask))
    rng = np.random.default_rng(2)
    n, h = 256, 3
    gid = rng.integers(0, 4, n)
    states = np.full((n, data.nc), 3, np.int32)
    for r in range(n):  # 1 ... h active contacts; the first half all attached
        real = np.flatnonzero(data.mask[gid[r]])
        active = rng.choice(real, rng.integers(1, h + 1), replace=False)
        states[r, active] = 1 if r < n // 2 else rng.integers(1, 3, active.size)
    for convention in ("paper", "syngrasp"):
        pre = jax.vmap(lambda g, p: prepare(g, p, convention, tables=False))(flat, fparams)
        args = (jnp.asarray(gid), jnp.asarray(states), params)
        sub = jax.device_get(jax.jit(lambda *a: solve_gathered(*a, n_active=h))(
            with_inverse_stiffness(pre), *args))
        full = jax.device_get(jax.jit(lambda *a: solve_gathered(*a))(pre, *args))
        assert np.sum(full.value > 0) > n // 4
        np.testing.assert_array_equal(sub.feasible, full.feasible)
        np.testing.assert_array_equal(sub.status, full.status)
        np.testing.assert_allclose(sub.value, full.value, rtol=1e-10, atol=0)
