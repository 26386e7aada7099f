"""`jaxgrasp demo`: one padded batch per measure gives each grasp its own result."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import jaxgrasp
from jaxgrasp import scoring

LABELS = {"PCR": None, "PGR exact": "exact", "PGR h1": "h1", "PGR h2 (h=3)": "h2"}


def _demo(*args, cache):
    env = dict(os.environ, JAXGRASP_CACHE_DIR=str(cache))
    r = subprocess.run([sys.executable, "-m", "jaxgrasp", "demo", "--nc", "3", "4",
                        "--convention", "syngrasp", *args],
                       capture_output=True, text=True, env=env, cwd=cache.parent, timeout=600)
    assert r.returncode == 0, r.stderr
    return r


def _strict(text):
    def refuse(token):
        raise AssertionError(f"not strict JSON: {token}")
    return json.loads(text, parse_constant=refuse)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_demo_batch_equals_per_nc_calls(tmp_path, ref_grasps):
    fig = tmp_path / "demo.png"
    r = _demo("--json", "--figure", fig, cache=tmp_path / "cache")
    rows = _strict(r.stdout)
    assert [(x["measure"], x["nc"]) for x in rows] == [(m, nc) for m in LABELS for nc in (3, 4)]
    for label in LABELS:
        assert f"{label} for nc 3..4 (compiled on the first run only) ..." in r.stderr
    for row in rows:
        grasp, method = ref_grasps[row["nc"]], LABELS[row["measure"]]
        # the calls of test_reference_values (one compiled program each per session)
        ref = (jaxgrasp.pcr(grasp, convention="syngrasp") if method is None else
               jaxgrasp.pgr(grasp, method=method, h=3, convention="syngrasp"))
        # the padded contact of nc = 3 is dropped from the states; none where the result
        # has none
        assert row["states"] == (ref.states.tolist() if scoring.has_states(ref.status)
                                 else None), row
        assert row["status"] == jaxgrasp.Status(int(ref.status)).name
        assert row["configurations"] == int(ref.n_configurations)
        # the demo compiles nc <= 6 without XLA's optimisations: rounding differs
        assert row["value"] == pytest.approx(float(ref.value), rel=1e-8), row
    assert fig.stat().st_size > 5_000

    # the second run reads every program from the cache, and prints the table
    r = _demo(cache=tmp_path / "cache")
    assert "programs: 0 compiled, " in r.stderr, r.stderr
    table = [x.split() for x in r.stdout.splitlines() if x[:3].strip() in ("3", "4")]
    assert [(int(x[0]), x[2] if x[1] == "PGR" else x[1]) for x in table] == \
        [(nc, m) for m in ("PCR", "exact", "h1", "h2") for nc in (3, 4)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "demo.png"]  # no default


@pytest.mark.parametrize("args,words", [
    (["--mu", "0"], "--mu: expected a friction coefficient > 0, got 0"),
    (["--fmin", "5", "--fmax", "2"], "--fmax: expected a maximum force > fmin, got 2 (fmin = 5)"),
    (["--eta", "0"], "--eta: expected a positive angle in degrees, got 0.0"),
    (["--nc", "3", "--h", "4"], "--h: expected an integer in [1, nc=3], got 4"),
    (["--synergies", "99"], "--synergies: expected an integer in [0, 15], got 99"),
])
def test_demo_options_are_checked_before_anything(args, words):
    """A bad option is refused before the header is printed or anything compiles."""
    import contextlib
    import io

    from jaxgrasp._cache import count_compilations
    from jaxgrasp._cli import main

    out, err = io.StringIO(), io.StringIO()
    with count_compilations() as seen, contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(err):
        rc = main(["demo", *args])
    assert rc == 2 and out.getvalue() == "" and seen.programs == 0, err.getvalue()
    assert err.getvalue() == f"jaxgrasp: error: {words}\n"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_gives_no_states_for_an_infeasible_result(tmp_path):
    # a margin of 89 degrees fixes every contact of H1 sliding: one configuration, rank < 6
    r = subprocess.run([sys.executable, "-m", "jaxgrasp", "demo", "--nc", "3", "--eta", "89",
                        "--json"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = {x["measure"]: x for x in _strict(r.stdout)}
    h1 = rows["PGR h1"]
    assert h1["status"] == "INFEASIBLE" and h1["value"] == 0.0 and h1["states"] is None, h1
    assert h1["configurations"] == 1 and h1["feasible"] == 0  # counted, so kept
    assert rows["PCR"]["states"] == [1, 1, 1]
