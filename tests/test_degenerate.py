"""Degenerate and hard grasps: the true model value or an explicit status, never an
unconverged number reported as converged."""

from __future__ import annotations

import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import Status, hands

OK = (Status.CONVERGED, Status.INFEASIBLE)


@pytest.fixture(scope="module")
def g4():
    return hands.paradigmatic().grasp(hands.reference_contacts(4))


def _both(g, params=None, ok=OK):
    a, b = jaxgrasp.pcr(g, params), jaxgrasp.pgr(g, params)
    for r in (a, b):
        assert int(r.status) in ok, Status(int(r.status)).name
        assert np.isfinite(float(r.value)) and float(r.value) >= 0
    return float(a.value), float(b.value), a, b


def test_collinear_contacts_are_infeasible(g4):
    pts = np.zeros((4, 3))
    pts[:, 0] = [0.0, 10.0, 20.0, 30.0]  # on a line: no moment about it
    nrm = np.tile([0.0, 0.0, 1.0], (4, 1))
    g = g4.replace(points=pts, normals=nrm, center=np.array([15.0, 0, 0]))
    a, b, ra, rb = _both(g)
    assert a == b == 0.0 and int(ra.status) == int(rb.status) == Status.INFEASIBLE


def test_coincident_contacts(g4):
    # two contacts at one point: a valid grasp, true values and a definite status
    pts = np.asarray(g4.points).copy()
    pts[1] = pts[0]
    nrm = np.asarray(g4.normals).copy()
    nrm[1] = nrm[0]
    a, b, _, _ = _both(g4.replace(points=pts, normals=nrm))
    assert b >= a
    # all four at one point: no moment can be resisted, infeasible (quality 0 by definition)
    same = g4.replace(points=np.repeat(pts[:1], 4, 0), normals=np.repeat(nrm[:1], 4, 0))
    a, b, ra, rb = _both(same)
    assert a == b == 0.0 and int(ra.status) == int(rb.status) == Status.INFEASIBLE


def test_a_single_contact_is_infeasible(g4):
    g = jaxgrasp.make_grasp(g4.points[:1], g4.normals[:1], g4.J[:3], g4.S)
    a, b, ra, rb = _both(g)
    assert a == b == 0.0 and int(rb.status) == Status.INFEASIBLE and int(rb.n_solved) == 0


def test_parallel_normals_cannot_squeeze(g4):
    # every normal along +z: the normal forces cannot balance, PCR and PGR ~ 0. The best
    # configurations have their minimum at a friction-cone apex, where V is not smooth: the
    # solver says STALLED (or UNCONVERGED_CANDIDATES), it does not claim convergence
    g = g4.replace(normals=np.tile([0.0, 0.0, 1.0], (4, 1)))
    a, b, ra, rb = _both(g, ok=OK + (Status.STALLED, Status.UNCONVERGED_CANDIDATES))
    assert a < 1e-9 and b < 1e-9


def test_contacts_no_joint_moves(g4):
    J = np.asarray(g4.J).copy()
    J[:3] = 0.0  # contact 1 sits on a link no joint moves
    a, b, _, rb = _both(g4.replace(J=J))
    assert b >= a


def test_a_wrench_the_grasp_cannot_resist(g4):
    a0, b0, _, _ = _both(g4)
    a, b, _, _ = _both(g4.replace(w=np.array([0.0, 0.0, -500.0, 0.0, 0.0, 0.0])))
    assert b < 1e-6 < b0  # 500 against fmax = 30 per contact: hopeless, and it says so


def test_length_scale(g4):
    """Lengths x s (mm -> m is s = 1e-3) with stiffness in consistent units (contact
    stiffness / s, joint stiffness * s, moments * s): the same forces and qualities."""
    s = 1e-3
    w = np.array([1.0, -2.0, 0.5, 30.0, -10.0, 5.0])
    g = g4.replace(w=w)
    gs = g.replace(points=g.points * s, center=g.center * s, J=g.J * s,
                   contact_stiffness=g.contact_stiffness / s, Kq=g.Kq * s,
                   w=np.r_[w[:3], w[3:] * s])
    a, b, ra, rb = _both(g)
    as_, bs, ras, rbs = _both(gs)
    np.testing.assert_allclose([as_, bs], [a, b], rtol=1e-8)
    np.testing.assert_allclose(rbs.lam, rb.lam, rtol=1e-6, atol=1e-9 * np.abs(rb.lam).max())
    assert rbs.states.tolist() == rb.states.tolist()


@pytest.mark.parametrize("mu", [1e-3, 1e3])
def test_extreme_friction(g4, mu):
    a, b, _, _ = _both(g4, jaxgrasp.QualityParams(mu=mu))
    _, b08, _, _ = _both(g4)
    assert (b <= b08 * (1 + 1e-9)) if mu < 0.8 else (b >= b08 * (1 - 1e-9))


def test_fmin_close_to_fmax(g4):
    a, b, _, rb = _both(g4, jaxgrasp.QualityParams(fmin=29.9, fmax=30.0))
    _, b_ref, _, _ = _both(g4)
    assert b <= b_ref


@pytest.mark.slow
def test_deterministic_and_independent_of_the_batch(g4):
    a, b = jaxgrasp.pgr(g4), jaxgrasp.pgr(g4)
    assert float(a.value) == float(b.value) and np.array_equal(a.lam, b.lam)
    batch = g4.broadcast(3)
    r = jaxgrasp.pgr(batch)
    assert np.all(np.asarray(r.value) == np.asarray(r.value)[0])  # lanes are independent
    np.testing.assert_allclose(r.value[0], a.value, rtol=1e-10)
    assert r.states[0].tolist() == a.states.tolist()
