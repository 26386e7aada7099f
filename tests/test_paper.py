"""jaxgrasp.paper (the Sec. IV reproduction) and its notebook at small settings."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands, paper, plot


@pytest.fixture(scope="module")
def rows():
    return paper.sweep([4], synergies=[1, 2, 3], mus=(0.5, 0.8), methods=["pcr", "exact"])


@pytest.mark.slow
def test_zero_synergy_columns_equal_fewer_synergies(hand, rows):
    # the sweep pads S with zero columns, which add no internal-force direction: the values
    # and states are those of the first n synergies, to rounding (at most 1.7e-11 relative,
    # on the PCRs of ~1e-11 that say no robust grasp exists; 3e-14 on the others)
    for n in (1, 2, 3):
        g = hand.grasp(hands.reference_contacts(4), synergies=n)
        for method, fn in (("pcr", jaxgrasp.pcr), ("exact", jaxgrasp.pgr)):
            r = next(r for r in rows if r["nz"] == n and r["mu"] == 0.8 and r["method"] == method)
            ref = fn(g)
            np.testing.assert_allclose(r["value"], float(ref.value), rtol=1e-10)
            assert r["states"] == "".join(map(str, ref.states.tolist()))
            assert r["status"] == "CONVERGED"


def test_release_programs_drops_compiled_programs():
    traces = []
    f = jax.jit(lambda x: traces.append(1) or x + 1)
    f(1.0), f(2.0)
    assert len(traces) == 1
    paper.release_programs()
    assert float(f(3.0)) == 4.0 and len(traces) == 2


def test_claims_on_real_rows_and_on_a_violation(rows):
    got = {c["claim"]: c for c in paper.claims(rows)}
    assert got["PGR >= PCR"]["holds"] and got["PGR > PCR for the grasps with nc >= 4"]["holds"]
    assert got["PGR exact non-decreasing in synergies"]["holds"]
    assert got["PGR exact non-decreasing in mu"]["holds"]
    # a decrease and a PGR below the PCR are reported as not holding, with the numbers
    bad = [dict(r) for r in rows]
    for r in bad:
        if r["method"] == "exact" and r["nz"] == 3 and r["mu"] == 0.8:
            r["value"] = 1e-13  # below its PCR (7.5e-11)
    got = {c["claim"]: c for c in paper.claims(bad)}
    assert got["PGR exact non-decreasing in synergies"]["holds"] is False
    assert "-> 1e-13" in got["PGR exact non-decreasing in synergies"]["evidence"]
    assert got["PGR >= PCR"]["holds"] is False


def test_sweep_figure_and_bad_arguments(rows, tmp_path):
    out = plot.sweep_figure(rows, tmp_path / "f.png", x="mu")
    assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="x: expected"):
        plot.sweep_figure(rows, tmp_path / "g.png", x="nc")
    with pytest.raises(ValueError, match="methods: expected names from"):
        paper.sweep([3], synergies=[1], methods=["h3"])


@pytest.mark.slow
def test_paper_reproduction_notebook_runs(run_small_notebook):
    ns = run_small_notebook("paper_reproduction.ipynb")
    checks = {c["claim"]: c["holds"] for c in ns["checks"]}
    for claim in ("PGR >= PCR", "PCR ~ 1e-12 for the power grasps (nc >= 8)",
                  "sigma_min(G) independent of the actuation",
                  "Fig. 1 arm: PGR detects a stable grasp with 2 synergies where PCR ~ 0"):
        assert checks[claim], (claim, ns["checks"])
    assert all(r["status"] == "CONVERGED" for r in ns["rows_syn"] + ns["rows_mu"])
