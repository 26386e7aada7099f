"""The engine against an independent NumPy/SciPy reference, and the model's invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands
from conftest import as_numpy
import reference_impl as ref


def _batch(g, n):
    return g.broadcast(n)


def test_ill_conditioned_configuration(ref_grasps):
    """BF nc=5 [3,3,1,1,2] (syngrasp): G_s is 6x7 of rank 6, so E has one column."""
    g = ref_grasps[5]
    f0, E, rank, feasible = jaxgrasp.internal_force_basis(g, [3, 3, 1, 1, 2],
                                                          convention="syngrasp")
    assert feasible and rank == 1 and E.shape == (15, 1)
    r = jaxgrasp.configuration_quality(g, [3, 3, 1, 1, 2], convention="syngrasp")
    assert int(r.status) == jaxgrasp.Status.CONVERGED
    assert 1e-13 < float(r.value) < 1e-11  # about 1.6e-12, not SynGrasp's noise value 35


@pytest.mark.parametrize("convention", ["paper", "syngrasp"])
def test_internal_forces_are_internal(ref_grasps, convention):
    g = ref_grasps[5]
    rng = np.random.default_rng(1)
    G = np.asarray(g.grasp_matrix())
    frames = np.asarray(g.contact_frames())
    # random configurations until 8 feasible ones are checked (an infeasible one has no
    # basis to check), with a sliding contact among them
    checked, sliding = 0, 0
    for _ in range(200):
        if checked == 8:
            break
        states = rng.integers(1, 4, size=5)
        f0, E, rank, feasible = jaxgrasp.internal_force_basis(g, states, convention=convention)
        E = np.asarray(E)
        if not feasible:
            continue
        checked += 1
        sliding += int(np.any(states == 2) and rank > 0)
        np.testing.assert_allclose(E.T @ E, np.eye(rank), atol=1e-12)
        n_comp = 3 * np.sum(states == 1) + np.sum(states == 2)
        assert rank <= min(g.nz, n_comp - 6)
        # world forces of the basis directions produce no net wrench
        for j in range(rank):
            f = E[:, j].reshape(5, 3)
            lam = np.zeros((5, 3))
            for i, s in enumerate(states):
                if s == 1:
                    lam[i] = frames[i] @ f[i] if convention == "paper" else f[i]
                elif s == 2:
                    lam[i] = f[i, 0] * (frames[i][:, 0] if convention == "paper"
                                         else np.array([0, 0, 1.0]))
            assert np.abs(G @ lam.ravel()).max() < 1e-10 * np.abs(G).max()
    assert checked == 8 and sliding >= 1, (checked, sliding)


@pytest.mark.parametrize("convention", ["paper", "syngrasp"])
def test_against_numpy_reference(ref_grasps, convention):
    g = ref_grasps[4]
    gn = as_numpy(g)
    rng = np.random.default_rng(2 if convention == "paper" else 3)
    configs = [np.ones(4, int)] + [rng.integers(1, 4, size=4) for _ in range(11)]
    batch = jaxgrasp.configuration_quality(_batch(g, len(configs)), np.stack(configs),
                                           convention=convention)
    n_checked = 0
    for i, st in enumerate(configs):
        want, lam = ref.configuration_quality(gn, st, convention)
        got = float(batch.value[i])
        if want == 0.0:
            assert got == 0.0 and int(batch.status[i]) == jaxgrasp.Status.INFEASIBLE
            continue
        assert int(batch.status[i]) == jaxgrasp.Status.CONVERGED
        np.testing.assert_allclose(got, want, rtol=1e-6)
        n_checked += 1
    assert n_checked >= 5


@pytest.mark.slow
def test_vmap_equals_loop(hand):
    rng = np.random.default_rng(4)
    grasps = []
    for _ in range(3):
        contacts = [(f, 4, float(t)) for f, t in zip((1, 2, 3, 4), rng.uniform(0.2, 0.9, 4))]
        grasps.append(hand.grasp(contacts))
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *grasps)
    batched = jaxgrasp.pcr(stacked)
    for i, g in enumerate(grasps):
        single = jaxgrasp.pcr(g)
        np.testing.assert_allclose(float(batched.value[i]), float(single.value), rtol=1e-10)
        np.testing.assert_allclose(np.asarray(batched.lam[i]), np.asarray(single.lam),
                                   rtol=1e-9, atol=1e-9)
    bp = jaxgrasp.pgr(stacked, method="exact")
    for i, g in enumerate(grasps):
        sp = jaxgrasp.pgr(g, method="exact")
        np.testing.assert_allclose(float(bp.value[i]), float(sp.value), rtol=1e-10)
        assert bp.states[i].tolist() == sp.states.tolist()


@pytest.mark.slow
@pytest.mark.parametrize("nc", [4, 5])
def test_orderings(ref_grasps, nc):
    g = ref_grasps[nc]
    p = jaxgrasp.pcr(g)
    ex = jaxgrasp.pgr(g, method="exact")
    h1 = jaxgrasp.pgr(g, method="h1")
    h2 = jaxgrasp.pgr(g, method="h2", h=3)
    assert float(ex.value) >= float(p.value)
    assert float(ex.value) >= float(h2.value) - 1e-9 * float(ex.value)
    assert float(ex.value) >= float(h1.value) - 1e-9 * float(ex.value)
    for r in (p, ex, h1, h2):
        assert int(r.status) in (jaxgrasp.Status.CONVERGED, jaxgrasp.Status.INFEASIBLE)


@pytest.mark.slow
def test_monotone_in_mu(ref_grasps):
    g = ref_grasps[4]
    mus = np.array([0.3, 0.5, 0.8, 1.2, 2.0])
    r = jaxgrasp.pcr(_batch(g, len(mus)), jaxgrasp.QualityParams(mu=mus[:, None]))
    v = np.asarray(r.value)
    assert np.all(np.asarray(r.status) == 0)
    assert np.all(np.diff(v) >= -1e-9 * v[1:]), v


@pytest.mark.slow
def test_monotone_in_synergies(hand):
    contacts = hands.reference_contacts(4)
    values = [float(jaxgrasp.pcr(hand.grasp(contacts, synergies=n)).value) for n in (1, 2, 3, 5)]
    assert all(b >= a * (1 - 1e-9) for a, b in zip(values, values[1:])), values


def test_equilibrium_with_external_wrench(hand):
    w = np.array([0.0, 0.0, -2.0, 5.0, 0.0, 0.0])
    g = hand.grasp(hands.reference_contacts(5), w=w)
    r = jaxgrasp.pcr(g)
    assert int(r.status) == jaxgrasp.Status.CONVERGED
    G = np.asarray(g.grasp_matrix())
    np.testing.assert_allclose(G @ np.asarray(r.lam), -w, atol=1e-9)
    best = jaxgrasp.pgr(g, method="h2", h=3)
    np.testing.assert_allclose(G @ np.asarray(best.lam), -w, atol=1e-9)
    det = np.asarray(best.states) == 3
    assert np.all(np.asarray(best.lam).reshape(5, 3)[det] == 0.0)


def test_convergence_certificate(ref_grasps):
    r = jaxgrasp.pgr(ref_grasps[5], method="exact")
    params = jaxgrasp.QualityParams()
    assert int(r.status) == jaxgrasp.Status.CONVERGED
    assert float(r.decrement) <= params.newton_rtol
    assert int(r.n_unconverged) == 0
    assert 0 < int(r.n_steps) <= params.max_steps


@pytest.mark.slow
def test_no_recompile(ref_grasps):
    """New values of the grasp and of the params, another chunk or device count for one
    grasp (one grasp is one chunk on one device) and one configuration of the same grasp
    reuse the compiled PCR program."""
    from jaxgrasp._cache import count_compilations, release_stored_programs

    g = ref_grasps[3]
    moved = g.replace(points=g.points + 1.0)
    first = jaxgrasp.pcr(g)
    with count_compilations() as seen:
        jaxgrasp.pcr(moved)
        jaxgrasp.pcr(g, jaxgrasp.QualityParams(mu=0.5))
        again = jaxgrasp.pcr(g, chunk=7, devices=1)
    assert seen.programs == 0, seen.names
    with count_compilations() as seen:  # (its states go through a few small eager programs)
        one = jaxgrasp.configuration_quality(g, [1] * g.nc, devices=2)
    assert "jit(quality_batched)" not in seen.names, seen.names
    assert float(again.value) == float(one.value) == float(first.value)
    release_stored_programs()
    with count_compilations() as seen:  # the counter does see a new program
        jaxgrasp.pcr(g.broadcast(3))
    assert "jit(quality_batched)" in seen.names


def test_pgr_resolves_its_best_with_the_pcr_program(ref_grasps):
    """The search program returns the best configuration; its re-solve is the program of one
    configuration per grasp, the PCR's: compiled once for both, and the PGR equals the
    quality of its best configuration to the last bit."""
    from jaxgrasp._cache import count_compilations, release_stored_programs

    g = ref_grasps[4].replace(points=ref_grasps[4].points * 1.02)
    jax.clear_caches()
    release_stored_programs()
    jaxgrasp.pcr(g)
    with count_compilations() as seen:
        r = jaxgrasp.pgr(g, method="h2")
    assert "jit(pgr_table)" in seen.names
    assert "jit(quality_batched)" not in seen.names
    best = jaxgrasp.configuration_quality(g, r.states)
    for name in ("value", "lam", "y", "cost", "n_steps"):
        np.testing.assert_array_equal(getattr(r, name), getattr(best, name))
    assert int(r.status) == int(best.status) == jaxgrasp.Status.CONVERGED


def test_exact_and_h1_share_one_compiled_search(ref_grasps):
    from jaxgrasp._cache import count_compilations, release_stored_programs

    g = ref_grasps[4]
    scaled = g.replace(points=g.points * 1.01)
    # so that the first search is built here (compiled or read from a cache), whatever ran
    # before
    jax.clear_caches()
    release_stored_programs()
    with count_compilations() as first:
        jaxgrasp.pgr(g, method="exact")
    with count_compilations() as seen:
        jaxgrasp.pgr(g, method="h1")
        jaxgrasp.pgr(scaled, method="exact")
    assert "jit(pgr_enumerate)" in first.names
    assert "jit(pgr_enumerate)" not in seen.names


def test_both_conventions_share_one_compiled_program(ref_grasps, syngrasp_values):
    """The convention is data of the programs, not part of their signature: after the paper
    convention's PCR and exact PGR, SynGrasp's builds nothing new and still gets its own
    values (SynGrasp 2.2's BF result for nc = 4)."""
    from jaxgrasp._cache import count_compilations

    g = ref_grasps[4]
    paper = jaxgrasp.pgr(g, convention="paper")
    jaxgrasp.pcr(g, convention="paper")
    with count_compilations() as seen:
        syn = jaxgrasp.pgr(g, convention="syngrasp")
        jaxgrasp.pcr(g, convention="syngrasp")
    assert seen.programs == 0, seen.names
    want = syngrasp_values["values"]["4"]["BF"]
    np.testing.assert_allclose(float(syn.value), want["pgr"], rtol=1e-6)
    assert syn.states.tolist() == want["best_states"]
    paper_want = syngrasp_values["paper_convention"]["values"]["4"]["BF"]
    np.testing.assert_allclose(float(paper.value), paper_want["pgr"], rtol=1e-6)
    assert abs(float(syn.value) - float(paper.value)) > 1e-3 * float(paper.value)
