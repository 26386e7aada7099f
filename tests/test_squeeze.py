"""jaxgrasp.squeeze: the synergy command that realises a result's forces, checked against a
dense NumPy force map written from the equations (tests/reference_impl.py), not the
engine's code path."""

import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp import hands

import reference_impl as ref


def _np(g, i=None):
    """The grasp's arrays as NumPy (row i of a batch)."""
    take = (lambda x: np.asarray(x)) if i is None else (lambda x: np.asarray(x)[i])
    return dict(points=take(g.points), normals=take(g.normals), center=take(g.center),
                J=take(g.J), S=take(g.S), stiffness=np.broadcast_to(
                    take(g.contact_stiffness), (g.nc, 3)), Kq=take(g.Kq), Kz=take(g.Kz),
                w=take(g.w))


def _random_paradigmatic(seed, nc):
    """The paradigmatic hand, nc random phalanx contacts (distinct phalanges), random anisotropic contact stiffness, 3 synergies, a small
    external wrench."""
    rng = np.random.default_rng(seed)
    h = hands.paradigmatic()
    pairs = [(f, link) for f in range(1, 6) for link in (2, 3, 4)]
    pick = rng.choice(len(pairs), nc, replace=False)
    contacts = [(*pairs[k], float(rng.uniform(0.2, 0.9))) for k in pick]
    stiff = rng.uniform(0.5, 2.0, size=(nc, 3))
    w = rng.normal(scale=0.3, size=6)
    return h.grasp(contacts, synergies=3, contact_stiffness=stiff, w=w)


def _check_against_dense(g, r, sq, convention, i=None):
    a = _np(g, i)
    at = (lambda x: np.asarray(x)) if i is None else (lambda x: np.asarray(x)[i])
    states = at(r.states)
    Pm, lam0 = ref.force_map(a, states, convention)
    lam = at(r.lam)
    target = lam - lam0
    scale = np.linalg.norm(lam)
    dz = at(sq.dz)
    # the command reproduces the optimum's forces through the dense map
    assert np.linalg.norm(Pm @ dz - target) <= 1e-9 * scale
    # ... and it is the least-norm one (SciPy's minimum-norm least squares)
    best = np.linalg.lstsq(Pm, target, rcond=1e-9)[0]
    assert np.linalg.norm(dz - best) <= 1e-8 * max(np.linalg.norm(best), 1e-300)
    assert np.allclose(at(sq.lam0), lam0, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(at(sq.dq), a["S"] @ dz, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(at(sq.tau), a["J"].T @ lam, rtol=1e-12, atol=1e-12 * scale)


PARAMS = jg.QualityParams(mu=0.8, fmin=0.1, fmax=30.0)


@pytest.fixture(scope="module")
def batch():
    """Random paradigmatic grasps of 4-6 contacts padded to one batch (one program each)."""
    gs = [_random_paradigmatic(seed, nc) for seed, nc in ((0, 4), (1, 5), (2, 6), (3, 6))]
    return gs, *jg.stack(gs)


@pytest.mark.parametrize("convention", ["paper", "syngrasp"])
def test_squeeze_reproduces_the_forces_on_random_paradigmatic_grasps(batch, convention):
    gs, g, mask = batch
    for r in (jg.pcr(g, PARAMS, convention=convention, contact_mask=mask),
              jg.pgr(g, PARAMS, method="h2", h=3, convention=convention, contact_mask=mask)):
        sq = jg.squeeze(g, r, PARAMS, convention=convention, contact_mask=mask)
        assert sq.dz.shape == (len(gs), g.nz) and sq.status.shape == (len(gs),)
        for i, one in enumerate(gs):
            if int(r.status[i]) == jg.Status.INFEASIBLE:
                assert int(sq.status[i]) == jg.Status.INFEASIBLE and np.isnan(sq.dz[i]).all()
                continue
            assert int(sq.status[i]) == jg.Status.CONVERGED, (i, sq.residual[i])
            assert float(sq.residual[i]) <= 1e-9
            nc = one.nc
            row = jg.QualityResult(**{f: np.asarray(getattr(r, f))[i] for f in (
                "value", "states", "lam", "y", "cost", "status", "n_steps", "decrement",
                "grad_norm", "n_configurations", "n_solved", "n_feasible", "n_unconverged")})
            row = row.__class__(**{**row.__dict__, "states": row.states[:nc],
                                   "lam": row.lam[:3 * nc]})
            part = jg.Squeeze(dz=sq.dz[i], dq=sq.dq[i], tau=sq.tau[i], lam=sq.lam[i, :3 * nc],
                              lam0=sq.lam0[i, :3 * nc], residual=sq.residual[i],
                              rank=sq.rank[i], status=sq.status[i])
            _check_against_dense(one, row, part, convention)


def test_squeeze_of_the_fig1_arm_with_a_wrench_and_of_sliding_contacts(ref_grasps):
    g = hands.fig1_grasp(2, w=np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0]))
    for states in ([1, 1, 1, 1], [1, 1, 1, 3]):  # detached: no force, lam0 balances w
        r = jg.configuration_quality(g, states)
        sq = jg.squeeze(g, r)
        assert int(sq.status) == jg.Status.CONVERGED
        _check_against_dense(g, r, sq, "paper")
        G = np.asarray(jg.grasp_matrix(g.points, g.center))
        assert np.allclose(G @ sq.lam0, -np.asarray(g.w), atol=1e-9)
        assert np.allclose(G @ sq.lam, -np.asarray(g.w), atol=1e-9)
    # PGR's optimum of the 5-contact reference grasp has sliding contacts (SynGrasp's BF
    # configuration in its convention)
    g5 = ref_grasps[5]
    for convention, states in (("paper", [2, 1, 2, 2, 1]), ("syngrasp", [1, 3, 1, 3, 1]),
                               ("syngrasp", [2, 1, 2, 2, 1])):
        r = jg.configuration_quality(g5, states, convention=convention)
        sq = jg.squeeze(g5, r, convention=convention)
        assert int(sq.status) == jg.Status.CONVERGED
        _check_against_dense(g5, r, sq, convention)


def test_squeeze_flags_an_infeasible_row_and_keeps_the_others(batch):
    gs, g, mask = batch
    r = jg.pcr(g, PARAMS, contact_mask=mask)
    st = np.asarray(r.states).copy()
    st[1] = 3
    st[1, 0] = 1  # one attached contact: rank < 6
    r1 = jg.configuration_quality(g, st, PARAMS, contact_mask=mask)
    sq = jg.squeeze(g, r, PARAMS, contact_mask=mask)
    sq1 = jg.squeeze(g, r1, PARAMS, contact_mask=mask)
    assert int(sq1.status[1]) == jg.Status.INFEASIBLE and np.isnan(sq1.dz[1]).all()
    np.testing.assert_allclose(sq1.dz[[0, 2, 3]], sq.dz[[0, 2, 3]], rtol=1e-10, atol=1e-14)


def test_squeeze_checks_its_arguments():
    g = _random_paradigmatic(0, 4)
    r = jg.pcr(g)
    with pytest.raises(TypeError, match="result"):
        jg.squeeze(g, "pcr")
    with pytest.raises(ValueError, match="result"):
        jg.squeeze(_random_paradigmatic(1, 5), r)
    with pytest.raises(ValueError, match="convention"):
        jg.squeeze(g, r, convention="matlab")
