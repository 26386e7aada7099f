"""Randomised properties the physics guarantees (hypothesis): invariances, orderings,
equilibrium. One contact count and one shape, so every example reuses the compiled programs."""

from __future__ import annotations

import zlib

import jax
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import jaxgrasp  # noqa: E402

NC, NQ, NZ = 4, 8, 3
SETTINGS = settings(max_examples=12, deadline=None, derandomize=True)
# the cases checked at least, in all 12 examples, by the properties that hold only on some
# grasps (found: 10 unique best configurations, 24 converged PCR / PGR forces, 20 results
# whose quality implies a margin)
PERMUTATION_LEAST, EQUILIBRIUM_LEAST, MARGIN_LEAST = 8, 20, 16


def _grasp(seed):
    """A random grasp of a ball: contacts on the unit sphere (mm scale 30), inward normals,
    a random hand Jacobian and synergies, a small external wrench."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(NC, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = rng.normal(size=3)
    pts = c + 30.0 * d
    J = rng.normal(size=(3 * NC, NQ)) * 30.0
    S = rng.normal(size=(NQ, NZ))
    w = np.r_[rng.normal(size=3), 10 * rng.normal(size=3)] * 0.5
    return jaxgrasp.make_grasp(pts, -d, J, S, center=c, w=w)


def _rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([[a*a + b*b - c*c - d*d, 2*(b*c - a*d), 2*(b*d + a*c)],
                     [2*(b*c + a*d), a*a - b*b + c*c - d*d, 2*(c*d - a*b)],
                     [2*(b*d - a*c), 2*(c*d + a*b), a*a - b*b - c*c + d*d]])


def _close(a, b):
    np.testing.assert_allclose(float(a), float(b), rtol=1e-7, atol=1e-14)


def _every_example(check, least: int) -> None:
    """Run ``check(seed)`` on SETTINGS' examples and require ``least`` checked cases in all.

    ``check`` returns how many of its cases it could check (a property that holds only where
    the grasp is feasible has nothing to check elsewhere), so that the test cannot pass
    having checked nothing. The seeds are salted by the check's name: each property sees its
    own grasps."""
    salt = zlib.crc32(check.__name__.encode())
    counts = []

    @SETTINGS
    @given(st.integers(0, 2**31 - 1))
    def example(seed):
        counts.append(check((seed + salt) % 2**31))

    example()
    assert sum(counts) >= least, (f"{check.__name__}: {sum(counts)} cases checked in "
                                  f"{len(counts)} examples ({counts}), expected >= {least}")


@pytest.mark.slow
@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_invariant_under_a_rigid_motion(seed):
    g = _grasp(seed)
    rng = np.random.default_rng(seed + 1)
    R, t = _rotation(rng), rng.normal(size=3) * 100
    blk = np.kron(np.eye(NC), R)
    moved = g.replace(points=g.points @ R.T + t, normals=g.normals @ R.T,
                      center=R @ g.center + t, J=blk @ g.J,
                      w=np.r_[R @ g.w[:3], R @ g.w[3:]])
    for f in (jaxgrasp.pcr, jaxgrasp.pgr):
        a, b = f(g), f(moved)
        _close(a.value, b.value)
        assert a.states.tolist() == b.states.tolist()
        np.testing.assert_allclose(np.asarray(b.lam).reshape(NC, 3),
                                   np.asarray(a.lam).reshape(NC, 3) @ R.T, rtol=1e-6,
                                   atol=1e-7 * np.abs(np.asarray(a.lam)).max())


def _permuted_contacts_give_the_same_quality(seed):
    g = _grasp(seed)
    perm = np.random.default_rng(seed + 2).permutation(NC)
    rows = (3 * perm[:, None] + np.arange(3)).ravel()
    p = g.replace(points=g.points[perm], normals=g.normals[perm], J=g.J[rows])
    a, b = jaxgrasp.pgr(g), jaxgrasp.pgr(p)
    _close(a.value, b.value)
    _close(jaxgrasp.pcr(g).value, jaxgrasp.pcr(p).value)
    if float(a.value) <= 1e-6:  # ties between configurations only among the ~0 values
        return 0
    assert np.asarray(a.states)[perm].tolist() == b.states.tolist()
    return 1


@pytest.mark.slow
def test_invariant_under_a_permutation_of_the_contacts():
    # the values on every example; the best configuration, permuted, where it is unique
    _every_example(_permuted_contacts_give_the_same_quality, least=PERMUTATION_LEAST)


def _orderings_and_equilibrium_hold(seed):
    g = _grasp(seed)
    pcr, exact = jaxgrasp.pcr(g), jaxgrasp.pgr(g)
    h1, h2 = jaxgrasp.pgr(g, method="h1"), jaxgrasp.pgr(g, method="h2")
    for r in (pcr, exact, h1, h2):
        assert int(r.status) in (jaxgrasp.Status.CONVERGED, jaxgrasp.Status.INFEASIBLE)
    v = {k: float(r.value) for k, r in dict(pcr=pcr, exact=exact, h1=h1, h2=h2).items()}
    tol = 1e-9 * v["exact"]
    assert v["exact"] >= v["pcr"] - tol and v["exact"] >= v["h1"] - tol
    assert v["exact"] >= v["h2"] - tol
    # the optimal forces balance the external wrench: G lam = -w
    G = np.asarray(g.grasp_matrix())
    checked = 0
    for r in (pcr, exact):
        if int(r.status) == jaxgrasp.Status.CONVERGED:  # an infeasible one has no forces
            resid = G @ np.asarray(r.lam) + np.asarray(g.w)
            assert np.abs(resid).max() <= 1e-8 * max(1.0, np.abs(np.asarray(r.lam)).max() * 30)
            checked += 1
    return checked


@pytest.mark.slow
def test_orderings_and_equilibrium():
    # the orderings on every example; the equilibrium of the PCR's and PGR's forces where
    # they converged
    _every_example(_orderings_and_equilibrium_hold, least=EQUILIBRIUM_LEAST)


@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_monotone_in_mu_and_in_the_synergies(seed):
    g = _grasp(seed)
    lo = jaxgrasp.pgr(g, jaxgrasp.QualityParams(mu=0.5))
    hi = jaxgrasp.pgr(g, jaxgrasp.QualityParams(mu=1.0))
    assert float(hi.value) >= float(lo.value) * (1 - 1e-9)
    # fewer synergies: the same S with its last column zeroed (same shapes, same programs)
    S = np.asarray(g.S).copy()
    S[:, -1] = 0.0
    fewer = jaxgrasp.pgr(g.replace(S=S))
    assert float(jaxgrasp.pgr(g).value) >= float(fewer.value) * (1 - 1e-9)


def _forces_keep_the_margin(seed):
    # V = (sum of barrier terms) / n_active and each term is >= 1 / (2 sigma^2) (>= 3 / k^2
    # for a violated constraint sigma >= 0), so a quality Q = 1 / V > k^2 n_active / 3 means
    # every constraint holds, each with margin -sigma >= sqrt(Q / (2 n_active)).
    g = _grasp(seed)
    p = jaxgrasp.QualityParams()
    alpha = 1.0 / np.sqrt(1.0 + p.mu**2)
    checked = 0
    for r in (jaxgrasp.pcr(g), jaxgrasp.pgr(g), jaxgrasp.pgr(g, method="h2")):
        if int(r.status) != jaxgrasp.Status.CONVERGED:
            continue
        states = np.asarray(r.states)
        active = states != 3
        q, n_act = float(r.value), int(active.sum())
        if q <= p.k**2 * n_act / 3:
            continue
        margin = np.sqrt(q / (2 * n_act)) * (1 - 1e-6)
        lam = np.asarray(r.lam).reshape(NC, 3)
        fn = np.sum(lam * np.asarray(g.normals), 1)
        mag = np.linalg.norm(lam, axis=1)
        assert np.all(fn[active] - p.fmin >= margin)
        assert np.all(p.fmax - mag[active] >= margin)
        att = states == 1
        assert np.all(fn[att] - alpha * mag[att] >= margin)  # inside the friction cone
        tangential = np.linalg.norm(lam - fn[:, None] * np.asarray(g.normals), axis=1)
        assert np.all(tangential[att] < p.mu * fn[att])
        assert np.all(lam[~active] == 0)
        checked += 1
    return checked


def test_forces_satisfy_every_constraint_by_the_margin_the_quality_implies():
    # only a converged result whose quality implies the margin has one to check
    _every_example(_forces_keep_the_margin, least=MARGIN_LEAST)


@pytest.mark.slow
def test_independent_of_batch_size_and_chunking():
    # distinct grasps with an infeasible one (collinear contacts) among them: batched in
    # one call, with other chunk sizes, and alone, the same values, states and statuses
    gs = [_grasp(s) for s in range(5)]
    line = gs[0].replace(points=gs[0].center + np.outer(np.arange(NC) - 1.5, [30.0, 5, 0]))
    gs.insert(2, line)
    batch = jax.tree_util.tree_map(lambda *x: np.stack(x), *gs)
    for fn, kw in ((jaxgrasp.pcr, {}), (jaxgrasp.pgr, {}), (jaxgrasp.pgr, dict(method="h2"))):
        full = fn(batch, **kw)
        small = fn(batch, chunk=2, **kw)
        alone = [fn(g, **kw) for g in gs]
        st_ = np.asarray(full.status)
        assert st_[2] == jaxgrasp.Status.INFEASIBLE and float(full.value[2]) == 0.0
        assert np.all(st_[[0, 1, 3, 4, 5]] == jaxgrasp.Status.CONVERGED)
        np.testing.assert_array_equal(small.status, st_)
        np.testing.assert_array_equal(small.states, full.states)
        np.testing.assert_allclose(small.value, full.value, rtol=1e-10)
        for i, a in enumerate(alone):
            assert int(a.status) == st_[i] and a.states.tolist() == full.states[i].tolist()
            np.testing.assert_allclose(float(a.value), float(full.value[i]), rtol=1e-10)
