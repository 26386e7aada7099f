"""Batched scoring at scale: no deadlock at batch >= 2048, chunked == unchunked, smoke bench."""

import csv
import json
import os
import pathlib
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands

ROOT = pathlib.Path(__file__).resolve().parents[1]

_BIG_BATCH = r"""
import jax, jax.numpy as jnp, numpy as np
import jaxgrasp
from jaxgrasp import hands
jaxgrasp.setup()
g = hands.paradigmatic().grasp(hands.reference_contacts(6))
n = 4096
gb = g.broadcast(n)
gb = gb.replace(J=gb.J * (1 + 0.01 * jnp.sin(jnp.arange(n, dtype=jnp.float64)))[:, None, None])
r = jaxgrasp.pcr(gb, chunk=4096)
assert np.all(np.asarray(r.status) == 0)
print("ok", float(r.value[0]))
"""


@pytest.mark.slow
def test_large_vmapped_batch_does_not_hang():
    """jaxlib 0.10.2 was seen to deadlock in vmapped LAPACK programs at batch >= 2048.

    The library sets the XLA flag that cures it; run in a fresh process (the flag only acts
    before JAX's CPU backend starts) with a hard timeout.
    """
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", _BIG_BATCH], capture_output=True, text=True,
                         timeout=600, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("ok")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="Linux only")
def test_a_compiled_search_maps_few_code_regions(hand):
    # with XLA's default fusion emitters a PGR program maps ~2,200 JIT code regions and a
    # process dies at the 65,530 map limit after ~30 programs (see jaxgrasp._config)
    def maps():
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)

    g = hand.grasp(hands.reference_contacts(5))
    before = maps()
    r = jaxgrasp.pgr(g, method="h2", h=4, chunk=3)  # a program no other test compiles
    assert int(r.status) == 0
    assert maps() - before < 1200


@pytest.mark.slow
def test_chunked_equals_unchunked(hand):
    g = hand.grasp(hands.reference_contacts(4))
    n = 10
    gb = g.broadcast(n)
    gb = gb.replace(J=gb.J * (1 + 0.05 * jnp.arange(n, dtype=jnp.float64))[:, None, None])
    a = jaxgrasp.pcr(gb, chunk=4)
    b = jaxgrasp.pcr(gb, chunk=16)
    np.testing.assert_allclose(np.asarray(a.value), np.asarray(b.value), rtol=1e-10)
    ex_small = jaxgrasp.pgr(g, method="exact", chunk=7, prune=False)
    ex_big = jaxgrasp.pgr(g, method="exact", chunk=81, prune=False)
    np.testing.assert_allclose(float(ex_small.value), float(ex_big.value), rtol=1e-10)
    assert ex_small.states.tolist() == ex_big.states.tolist()
    assert int(ex_small.n_feasible) == int(ex_big.n_feasible)


@pytest.mark.slow
def test_benchmark_smoke(tmp_path):
    """benchmarks/run.py --quick runs every part of the suite and writes what it promises."""
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick",
                          "--nc", "3", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    for name in ("pgr_scaling", "pcr_throughput"):
        for ext in ("md", "csv", "png"):
            assert (tmp_path / f"{name}.{ext}").stat().st_size > 0
    table = (tmp_path / "pgr_scaling.md").read_text()
    assert "Machine:" in table and "24.75" in table

    def rows(name):
        with open(tmp_path / f"{name}.csv") as f:
            return list(csv.DictReader(f))

    # the search's ideas change the time, never the answer
    ideas = rows("ideas")
    assert len(ideas) == 2 * len({r["devices"] for r in ideas}) >= 2
    assert len({(r["value"], r["states"], r["status"]) for r in ideas}) == 1
    assert ideas[0]["status"] == "CONVERGED"
    # every method on both example databases, every grasp scored: converged, or infeasible
    # (H1's free contacts may leave no configuration of a grasp feasible)
    db = rows("db_scoring")
    assert [(r["database"].split()[0], r["method"]) for r in db] == [
        ("random", m) for m in ("pcr", "h2", "h1", "exact")] + [
        ("power", m) for m in ("pcr", "h2", "h1")]
    for r in db:
        status = json.loads(r["status"])
        assert sum(status.values()) == int(r["grasps"]) and status["CONVERGED"] > 0, r
        assert set(status) <= {"CONVERGED", "INFEASIBLE"}, r
        assert float(r["nc3_exact_solved_per_s"]) > 0
