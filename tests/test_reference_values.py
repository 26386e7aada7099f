"""SynGrasp 2.2's own PGR values (nc = 3...6; BF, H1, H2) and the paper-convention values."""

import numpy as np
import pytest

import jaxgrasp

METHODS = {"BF": "exact", "H1": "h1", "H2": "h2"}


SLOW = pytest.mark.slow  # nc = 4 is the fast tier's: one search program per method


@pytest.mark.parametrize("nc", [pytest.param(3, marks=SLOW), 4, pytest.param(5, marks=SLOW),
                                pytest.param(6, marks=SLOW)])
@pytest.mark.parametrize("key", ["BF", "H1", "H2"])
def test_syngrasp_convention(ref_grasps, syngrasp_values, nc, key):
    want = syngrasp_values["values"][str(nc)][key]
    r = jaxgrasp.pgr(ref_grasps[nc], method=METHODS[key], h=3, convention="syngrasp")
    assert r.states.tolist() == want["best_states"]
    if want["pgr"] == 0.0:
        assert float(r.value) == 0.0
        assert int(r.status) == jaxgrasp.Status.INFEASIBLE
    else:
        np.testing.assert_allclose(float(r.value), want["pgr"], rtol=1e-6)
        assert int(r.status) == jaxgrasp.Status.CONVERGED
    assert int(r.n_unconverged) == 0


@pytest.mark.parametrize("nc", [pytest.param(3, marks=SLOW), 4])
def test_paper_convention(ref_grasps, syngrasp_values, nc):
    want = syngrasp_values["paper_convention"]["values"][str(nc)]["BF"]
    r = jaxgrasp.pgr(ref_grasps[nc], method="exact")
    np.testing.assert_allclose(float(r.value), want["pgr"], rtol=1e-6)
    assert r.states.tolist() == want["best_states"]
    assert int(r.status) == jaxgrasp.Status.CONVERGED


def test_counts(ref_grasps):
    r = jaxgrasp.pgr(ref_grasps[4], method="exact", convention="syngrasp")
    assert int(r.n_configurations) == 81
    r2 = jaxgrasp.pgr(ref_grasps[4], method="h2", h=3, convention="syngrasp")
    assert int(r2.n_configurations) == 4
    assert 0 < int(r.n_feasible) <= 81
