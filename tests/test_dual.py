"""H2's dual bound: below every optimum it prunes by, tight at its own configuration, and a
search pruned by it finds the same best configuration as solving every one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import jaxgrasp
from jaxgrasp import _dual, db
from jaxgrasp._grasp import grasp_matrix
from jaxgrasp._states import h2_configurations

PARAMS = jaxgrasp.QualityParams()


def _barrier(s, k):
    return 0.5 / s**2 if s < -k else (1.5 / k**4 * s + 4 / k**3) * s + 3 / k**2


def _objective(f, normal, c, h, p):
    """t(f) / h + c^T f, written out again from Pozzi et al. 2017 Eq. (9)-(10)."""
    mu, fmin, fmax, k = (float(x) for x in (p.mu, p.fmin, p.fmax, p.k))
    r, fn = np.linalg.norm(f), f @ normal
    alpha = 1 / np.sqrt(1 + mu**2)
    t = _barrier(fmin - fn, k) + _barrier(r - fmax, k) + _barrier(alpha * r - fn, k)
    return t / h + c @ f


def test_conjugate_bounds_are_tight_lower_bounds():
    """Each psi_i lies below the minimum that an independent minimiser finds, by about the
    margin only; where the solve is unsure it is -inf (never a wrong finite bound)."""
    rng = np.random.default_rng(3)
    m, h = 12, 3
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    c = rng.normal(size=(m, 3)) * rng.choice([1e-4, 1e-2, 1.0, 10.0], size=(m, 1))
    full = lambda x: jnp.full(m, float(x))  # noqa: E731
    psi, f = jax.jit(lambda c: _dual.conjugate_bounds(
        c, jnp.asarray(normals), full(PARAMS.mu), full(PARAMS.fmin), full(PARAMS.fmax),
        full(PARAMS.k), h))(jnp.asarray(c))
    psi, f = np.asarray(psi), np.asarray(f)
    assert np.isfinite(psi).all()
    for i in range(m):
        obj = lambda x: _objective(x, normals[i], c[i], h, PARAMS)  # noqa: E731
        ref = minimize(obj, f[i] + 0.01, method="Nelder-Mead",
                       options=dict(xatol=1e-12, fatol=1e-15, maxiter=20000)).fun
        assert psi[i] <= ref
        assert psi[i] <= obj(f[i])
        assert ref - psi[i] <= 3e-9 * (abs(ref) + np.abs(c[i] @ f[i])), i


@pytest.fixture(scope="module")
def power(tmp_path_factory):
    """Every H2 configuration of three power grasps, solved one by one."""
    path = db.example_db(tmp_path_factory.mktemp("dual") / "power.h5", n=3, nc_range=(9, 10),
                         seed=4)
    data = db.read(path)
    grasps = data.grasps()
    rows = []
    for i in range(3):
        real = np.flatnonzero(data.mask[i])
        table = np.full((len(h2_configurations(len(real), 3)), data.nc), 3, np.int32)
        table[:, real] = h2_configurations(len(real), 3)
        rows.append(table)
    gid = np.concatenate([np.full(len(t), i) for i, t in enumerate(rows)])
    states = np.concatenate(rows)
    each = jax.device_get(jaxgrasp.configuration_quality(
        jax.tree_util.tree_map(lambda x: x[gid], grasps), states,
        contact_mask=jnp.asarray(data.mask[gid])))
    return data, grasps, gid, states, each


@jax.jit
def _bounds_of(attached_rows, psi, offset):
    return jax.vmap(lambda a: _dual.bound_of(a, psi, offset))(attached_rows)


def _dual_terms_of(grasps, i, lam, attached):
    g = jax.tree_util.tree_map(lambda x: x[i], grasps)
    nc = g.nc
    G = grasp_matrix(g.points, g.center).reshape(6, nc, 3)
    per = lambda x: jnp.full(nc, float(x))  # noqa: E731
    sub = np.flatnonzero(attached)
    nu = _dual.multiplier(G[:, sub], jnp.asarray(lam.reshape(nc, 3)[sub]), g.normals[sub],
                          *(per(x)[sub] for x in (PARAMS.mu, PARAMS.fmin, PARAMS.fmax,
                                                  PARAMS.k)))
    psi, offset, _ = jax.jit(_dual.dual_bound_terms, static_argnums=8)(
        G, g.normals, g.w, per(PARAMS.mu), per(PARAMS.fmin), per(PARAMS.fmax), per(PARAMS.k),
        nu, 3)
    return psi, offset


def test_dual_bound_is_below_every_optimum_and_tight_at_its_own(power):
    """For the multiplier of any solved configuration, the bound lies below the optimal V
    of every feasible H2 configuration of its grasp, and within 1e-8 of its own."""
    data, grasps, gid, states, each = power
    rng = np.random.default_rng(0)
    pruned = 0
    for i in range(3):
        mine = np.flatnonzero((gid == i) & (each.value > 0))
        for src in (mine[np.argmax(each.value[mine])], rng.choice(mine)):
            psi, offset = _dual_terms_of(grasps, i, each.lam[src], states[src] == 1)
            lb = np.asarray(_bounds_of(jnp.asarray(states[mine] == 1), psi, offset))
            v_star = 1.0 / each.value[mine]
            assert np.all(lb <= v_star), i
            own = lb[mine == src][0] * each.value[src]
            assert 1 - 1e-8 < own <= 1.0
            pruned += int(np.sum(lb > 1.0 / each.value[mine].max()))
    assert pruned > 0  # the bound of the best prunes some configurations


@pytest.mark.slow
def test_h2_pruned_by_the_dual_bound_finds_the_best_configuration(power):
    """The pruned H2 search (alone and in a batch) returns the best of all its
    configurations, the first in nchoosek order, and solves fewer of them."""
    data, grasps, gid, states, each = power
    batch = jaxgrasp.pgr(grasps, method="h2", contact_mask=jnp.asarray(data.mask))
    for i in range(3):
        alone = jaxgrasp.pgr(jax.tree_util.tree_map(lambda x: x[i:i + 1], grasps),
                             method="h2", contact_mask=jnp.asarray(data.mask[i:i + 1]))
        mine = np.flatnonzero(gid == i)
        best = mine[np.argmax(each.value[mine])]
        for r, j in ((batch, i), (alone, 0)):
            assert r.states[j].tolist() == states[best].tolist()
            np.testing.assert_allclose(float(r.value[j]), each.value[best], rtol=1e-10)
            assert int(r.n_configurations[j]) == len(mine)
            assert int(r.n_solved[j]) < len(mine)
        assert int(alone.n_solved[0]) == int(batch.n_solved[i])
