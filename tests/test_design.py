"""Design optimisation (issue 4): the optimiser improves the objective; the notebook runs."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxgrasp
from jaxgrasp import design, hands


@pytest.mark.slow
def test_synergy_design_improves_pcr_by_a_clear_margin(hand, capsys):
    grasps = [hand.grasp(hands.reference_contacts(4))]
    seen = []
    r = design.optimize_synergies(hand, grasps, 2, objective="pcr", aggregate="log_mean",
                                  optimizer=optax.adam(1e-2), steps=6,
                                  callback=lambda step, value: seen.append((step, value)))
    # progress: a bar on stderr by default (of the 6 steps), and the callback after every
    # evaluation (7: the initial design and after each step)
    err = capsys.readouterr().err
    assert "synergies (pcr)" in err and "6/6" in err and "7/7" not in err, err
    assert seen == list(enumerate(r.history))
    S = np.asarray(r.params["S"])
    np.testing.assert_allclose(S.T @ S, np.eye(2), atol=1e-12)  # orthonormal columns
    assert np.all(S[0] == 0.0)  # the wrist is not driven by synergies
    # Santello's first 2 synergies leave this grasp at PCR ~5e-11; the design reaches > 1
    assert r.per_grasp_initial[0] < 1e-9
    assert r.per_grasp_final[0] > 1.0
    assert r.final > r.initial + 10.0  # mean log PCR
    # the reported quality is that of the returned matrix
    check = jaxgrasp.pcr(grasps[0].replace(S=jnp.asarray(S), Kz=jnp.eye(2)))
    np.testing.assert_allclose(float(check.value), r.per_grasp_final[0], rtol=1e-12)
    assert len(r.history) == 7 and r.best >= r.final


def test_design_arguments_are_checked(hand):
    g = hand.grasp(hands.reference_contacts(3))
    with pytest.raises(ValueError, match=r"^objective: expected one of \('pcr', 'pgr_h2',"
                                         r" 'pgr_smooth'\), got 'volume'$"):
        design.optimize_synergies(hand, [g], 2, objective="volume", steps=1)
    with pytest.raises(ValueError, match=r"^n_synergies: expected a positive integer, got 0$"):
        design.optimize_synergies(hand, [g], 0, steps=1)
    with pytest.raises(ValueError, match=r"^init: expected shape \(21, 2\), got \(3, 2\)$"):
        design.optimize_synergies(hand, [g], 2, init=np.ones((3, 2)), steps=1)
    with pytest.raises(ValueError, match=r"^vary: expected a non-empty subset of \('t',"
                                         r" 'stiffness'\), got \('q',\)$"):
        design.optimize_contacts(hand, hands.reference_contacts(3), vary=("q",), steps=1)
    with pytest.raises(ValueError, match=r"^grasps: expected a Grasp or a non-empty sequence of"
                                         r" Grasps"):
        design.optimize_synergies(hand, [], 2, steps=1)


@pytest.mark.slow
def test_synergy_design_notebook_runs(run_small_notebook):
    ns = run_small_notebook("synergy_design.ipynb")
    for n, r in ns["results"].items():
        assert r.final > r.initial, f"n = {n}: no improvement"
    assert ns["rc"].final > ns["rc"].initial


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["pgr_h2", "pgr_smooth"])
def test_pgr_objectives_report_the_quality_of_their_matrices(hand, objective, capsys):
    g = hand.grasp(hands.reference_contacts(3))
    r = design.optimize_synergies(hand, [g], 2, objective=objective, steps=2, temperature=0.5,
                                  convention="syngrasp", progress=False)
    assert capsys.readouterr().err == ""  # no bar
    assert np.all(np.isfinite(r.history)) and r.best >= max(r.history[0], r.initial) - 1e-12

    def direct(S):
        gs = g.replace(S=jnp.asarray(S), Kz=jnp.eye(2))
        if objective == "pgr_h2":
            return float(jaxgrasp.pgr(gs, method="h2", convention="syngrasp").value)
        return float(jaxgrasp.pgr_smooth(gs, temperature=0.5, convention="syngrasp").value)

    np.testing.assert_allclose(r.initial, direct(hand.synergy_matrix(2)), rtol=1e-10)
    np.testing.assert_allclose(r.final, direct(r.params["S"]), rtol=1e-10)
