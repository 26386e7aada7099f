"""The exact search: bound pruning is exact, devices agree, no LAPACK in the engine."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import _configuration, _pgr, _prepare, _search, _states
from jaxgrasp import _newton
from jaxgrasp._linalg import (
    UNROLL_MAX, spd_solve, spd_solve_many, spd_solve_many_batched, thin_qr,
)

def _all_states(nc):
    idx = np.arange(3**nc)
    return np.stack([(idx // 3 ** (nc - 1 - j)) % 3 + 1 for j in range(nc)], 1)


@pytest.mark.slow
@pytest.mark.parametrize("convention", ["paper", "syngrasp"])
def test_pruning_is_exact_and_counts_are_true(ref_grasps, convention):
    g = ref_grasps[5]
    nc = 5
    pruned = jaxgrasp.pgr(g, convention=convention)
    full = jaxgrasp.pgr(g, convention=convention, prune=False)
    assert pruned.states.tolist() == full.states.tolist()
    np.testing.assert_allclose(float(pruned.value), float(full.value), rtol=1e-12)
    # every configuration, one by one
    st = _all_states(nc)
    gb = g.broadcast(len(st))
    each = jaxgrasp.configuration_quality(gb, st, convention=convention)
    v = np.asarray(each.value)
    # two separate solves of the best configuration (the PGR solves it again, differentiably,
    # after the search), each stopped within newton_rtol = 1e-12 of the optimum
    assert float(full.value) == pytest.approx(v.max(), rel=3e-12)
    assert full.states.tolist() == st[np.argmax(v)].tolist()  # ties: the first in permn order
    n_comp = 3 * (st == 1).sum(1) + (st == 2).sum(1)
    assert int(full.n_solved) == int((n_comp >= 6).sum())
    assert int(full.n_feasible) == int((np.asarray(each.status) != jaxgrasp.Status.INFEASIBLE)
                                       .sum())
    assert int(pruned.n_solved) <= int(full.n_solved)


def test_bound_is_below_every_optimum(ref_grasps):
    g = ref_grasps[5]
    st = _all_states(5)
    gb = g.broadcast(len(st))
    params = jaxgrasp.QualityParams(mu=0.5, fmin=0.5, fmax=20.0)
    each = jaxgrasp.configuration_quality(gb, st, params, convention="syngrasp")
    pre = _prepare.prepare(g, _prepare.flatten(g, params)[1].replace(
        mu=jnp.full(5, 0.5), fmin=jnp.full(5, 0.5), fmax=jnp.full(5, 20.0),
        k=jnp.full(5, 1e-3)), "syngrasp")
    att, sl = _search.least_bounds(pre)
    possible, lb = jax.vmap(lambda s: _search.screen_bound(s, att, sl))(jnp.asarray(st))
    feasible = np.asarray(each.status) != jaxgrasp.Status.INFEASIBLE
    assert not np.any(feasible & ~np.asarray(possible))  # the component count never lies
    cost = np.asarray(each.cost)[feasible]
    assert np.all(cost >= np.asarray(lb)[feasible])
    assert np.min(cost / np.asarray(lb)[feasible]) < 1.5  # and the bound is not vacuous


def test_linalg_kernels_match_numpy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(36, 6))
    Q, R = thin_qr(jnp.asarray(A))
    np.testing.assert_allclose(np.asarray(Q) @ np.asarray(R), A, atol=1e-13)
    np.testing.assert_allclose(np.asarray(Q).T @ np.asarray(Q), np.eye(6), atol=1e-14)
    assert np.allclose(np.tril(np.asarray(R), -1), 0)
    C = rng.normal(size=(40, 21))
    S = C.T @ C + np.eye(21)
    b = rng.normal(size=(21, 3))
    np.testing.assert_allclose(np.asarray(spd_solve_many(jnp.asarray(S), jnp.asarray(b))),
                               np.linalg.solve(S, b), rtol=1e-10, atol=1e-12)


def test_batched_elimination_matches_numpy():
    rng = np.random.default_rng(1)
    C = rng.normal(size=(5, 30, 21))
    S = np.einsum("bki,bkj->bij", C, C) + np.eye(21)
    b = rng.normal(size=(5, 21, 3))
    X = np.asarray(spd_solve_many_batched(jnp.asarray(S), jnp.asarray(b)))
    np.testing.assert_allclose(X, np.linalg.solve(S, b), rtol=1e-10, atol=1e-12)
    one = np.asarray(spd_solve_many(jnp.asarray(S[2]), jnp.asarray(b[2])))
    np.testing.assert_allclose(X[2], one, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("n", [3, UNROLL_MAX, UNROLL_MAX + 1, 24])
def test_newton_system_solve_both_forms(n):
    """spd_solve, unrolled up to UNROLL_MAX unknowns and a loop above, solves the shifted
    system, and a singular matrix still gives a finite answer (the pivots floored at rho)."""
    rng = np.random.default_rng(n)
    C = rng.normal(size=(n + 2, n))
    H, g = C.T @ C, rng.normal(size=n)
    rho = 1e-13 * np.max(np.diag(H)) + 1e-300
    x = np.asarray(jax.vmap(spd_solve)(jnp.asarray(H)[None], jnp.asarray(g)[None]))[0]
    np.testing.assert_allclose(x, np.linalg.solve(H + rho * np.eye(n), g), rtol=1e-9)
    singular = np.zeros((n, n))
    singular[0, 0] = 2.0
    x = np.asarray(spd_solve(jnp.asarray(singular), jnp.ones(n)))
    assert np.all(np.isfinite(x)) and x[0] == pytest.approx(0.5)


def _problems(grasp, n=48, seed=0):
    """Newton problems of ``n`` random feasible-looking configurations of ``grasp``."""
    params = jaxgrasp.QualityParams()
    pre = _prepare.prepare(grasp, params, "syngrasp")
    rng = np.random.default_rng(seed)
    st = rng.integers(1, 4, size=(4 * n, grasp.nc)).astype(np.int32)
    st = st[3 * (st == 1).sum(1) + (st == 2).sum(1) >= 6][:n]
    pb, _, feasible = jax.vmap(lambda x: _configuration.setup(pre, x, params.rank_rtol))(
        jnp.asarray(st))
    return pb, np.asarray(feasible), params


def test_line_search_trials_equal_the_cost(ref_grasps):
    """The trials' per-contact expansion of |f + t E dy|^2 and f_n gives V(y + t dy)."""
    pb, feasible, params = _problems(ref_grasps[6], n=16)
    st = jax.vmap(lambda p: _newton.init_state(p, params.newton_rtol))(pb)
    ts = jnp.array([0.0, 1e-3, 0.25, 1.0, 4.0, 64.0])

    def both(p, s):
        direct = jax.vmap(lambda t: p.value(s.y + t * s.dy))(ts)
        return jax.vmap(p.line(s.y, s.dy))(ts), direct

    fast, direct = map(np.asarray, jax.vmap(both)(pb, st))
    ok = feasible[:, None] & np.isfinite(direct)
    assert ok.sum() > 50
    np.testing.assert_allclose(fast[ok], direct[ok], rtol=1e-9)


@pytest.mark.slow
def test_pooled_newton_equals_each_problem_alone(ref_grasps):
    """The refilled pool (and its drain pool) only reorders the work."""
    pb, feasible, params = _problems(ref_grasps[6])
    alone = jax.vmap(lambda p: _newton.minimize(p, rtol=params.newton_rtol,
                                                max_steps=params.max_steps))(pb)
    pooled = _newton.minimize_batch(pb, rtol=params.newton_rtol, max_steps=params.max_steps,
                                    pool=8, min_pool=8)
    assert feasible.sum() > 20
    np.testing.assert_array_equal(np.asarray(pooled.status), np.asarray(alone.status))
    assert np.max(np.abs(np.asarray(pooled.n_steps) - np.asarray(alone.n_steps))) <= 1
    v_p, v_a = np.asarray(pooled.value)[feasible], np.asarray(alone.value)[feasible]
    np.testing.assert_allclose(v_p, v_a, rtol=1e-10)
    assert np.max(np.asarray(alone.n_steps)) > np.median(np.asarray(alone.n_steps))  # stragglers


def test_engine_calls_no_lapack(ref_grasps):
    """Two host devices running LAPACK custom calls at once deadlock on jaxlib 0.10.2."""
    g = ref_grasps[4]
    flat, fp, _, mask, _ = _prepare.flatten(g, jaxgrasp.QualityParams(), np.ones(4, bool))
    free = jnp.ones((1, 4), bool)
    paper = _states.convention_code("paper")
    texts = [
        str(jax.make_jaxpr(lambda: _pgr.pgr_enumerate(
            flat, fp, free, mask, paper, chunk=81, prune=True, n_dev=1))()),
        str(jax.make_jaxpr(lambda: _configuration.quality_batched(
            flat, fp, _states.all_attached(mask), paper, chunk=8, n_dev=1))()),
    ]
    lapack = ("cholesky", "qr", "geqrf", "householder_product", "svd", "eigh", "lu",
              "triangular_solve", "schur")
    for text in texts:
        assert "while" in text  # the whole search is in the traced program
        for name in lapack:
            # a primitive is applied as "outputs = name[params] args" (variables may be
            # called qr too, but never follow "= ")
            assert f"= {name}[" not in text and f"= {name} " not in text, name


@pytest.mark.slow
def test_two_host_devices_agree_with_one(ref_grasps):
    """Candidates and grasp batches shard over two CPU devices; results are identical."""
    assert len(jax.local_devices()) >= 2, jax.local_devices()  # conftest: at least 2
    g = ref_grasps[5]  # as in the pruning tests above: the default-device programs are shared
    for method, conv in [("exact", "paper"), ("exact", "syngrasp"), ("h1", "syngrasp"),
                         ("h2", "paper")]:
        a = jaxgrasp.pgr(g, method=method, convention=conv, devices=1)
        b = jaxgrasp.pgr(g, method=method, convention=conv, devices=2)
        assert a.states.tolist() == b.states.tolist(), (method, conv)
        assert float(a.value) == float(b.value), (method, conv, float(a.value), float(b.value))
        assert int(a.status) == int(b.status) == 0
    n = 5
    gb = g.broadcast(n)
    gb = gb.replace(J=gb.J * (1 + 0.05 * jnp.arange(n, dtype=jnp.float64))[:, None, None])
    a = jaxgrasp.pgr(gb, devices=1)
    b = jaxgrasp.pgr(gb, devices=2)
    assert np.array_equal(np.asarray(a.states), np.asarray(b.states))
    # the best configurations are re-solved (differentiably) as one batch in programs
    # compiled for 1 and 2 devices: the last bits may differ
    np.testing.assert_allclose(np.asarray(a.value), np.asarray(b.value), rtol=1e-12, atol=0)
    a = jaxgrasp.pcr(gb, devices=1, chunk=2)
    b = jaxgrasp.pcr(gb, devices=2, chunk=2)
    # differently composed batches round differently in the last bits
    np.testing.assert_allclose(np.asarray(a.value), np.asarray(b.value), rtol=1e-12, atol=0)
    np.testing.assert_allclose(np.asarray(a.lam), np.asarray(b.lam), rtol=0, atol=1e-12)
    assert np.array_equal(np.asarray(a.status), np.asarray(b.status))
