"""benchmarks/sim_success.py --quick: grasps simulated, stored, read back, scored and
labelled by physics; the report files and every number in them."""

from __future__ import annotations

import csv
import json
import math
import pathlib

import pytest

pytest.importorskip("mujoco")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _main(monkeypatch):
    """benchmarks/sim_success.py's main, run in this process: its runs share compiled
    programs (the --stored run below reuses those of the first). Its process pool spawns
    workers that import the script by name, so the benchmarks folder stays on sys.path."""
    import importlib

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")  # main's setting, undone after the test
    return importlib.import_module("sim_success").main


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_quick_run_writes_finite_scores_and_labels(tmp_path, monkeypatch, capsys):
    main = _main(monkeypatch)
    # cwd: MuJoCo writes MUJOCO_LOG.TXT into the working directory when a simulation warns;
    # --no-meshes: the test extras do not install robosuite's object meshes
    monkeypatch.chdir(tmp_path)
    main(["--quick", "--no-meshes", "--out", str(tmp_path), "--bootstrap", "50"])
    for name in ("sim_success.md", "sim_success.csv", "sim_success.png",
                 "sim_success_grasps.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    stored = json.loads((tmp_path / "sim_success_grasps.json").read_text())
    assert len(stored) == 24 and {s["hand"] for s in stored} == {"shadow", "ability",
                                                                 "schunk_svh"}
    with open(tmp_path / "sim_success.csv") as f:
        header = next(csv.reader(f))
    assert len(set(header)) == len(header), f"repeated columns in {header}"
    with open(tmp_path / "sim_success.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows, "no grasp closed with two contacts"
    by_i = {s["i"]: s for s in stored}
    for row in rows:
        nc = int(row["nc"])
        assert nc >= 2 and "qpos" in by_i[int(row["i"])]
        for key, value in row.items():
            if key in ("hand", "shape", "size"):
                continue
            if key.endswith("_status"):  # every PCR and PGR solved to a true result
                if key == "pgr_exact_status" and nc > 6:
                    assert value == ""
                else:
                    assert value in ("CONVERGED", "INFEASIBLE"), (key, value)
                continue
            # documented gaps: the exact PGR only where nc <= 6 with --quick (10 in the
            # default run), L-infinity where nc <= 10
            if (key == "pgr_exact" and nc > 6) or (key == "fc_linf" and nc > 10):
                assert value == "nan"
                continue
            assert math.isfinite(float(value)), (key, value)
        levels = [float(row[f"force{d}"]) for d in ("+x", "-x", "+y", "-y", "+z", "-z")]
        assert all(v == 0 or 0.25 <= v <= 10 for v in levels)
        assert int(row["success"]) == int(min(levels) >= 1) and float(row["weakest"]) == min(
            levels)
    md = (tmp_path / "sim_success.md").read_text()
    assert "ROC AUC" in md and "| all | pgr_h2 |" in md and "## Label: holds 1 weight x" in md
    # the worst over the six pushes is at most the value under the weight alone
    for row in rows:
        for m in ("pcr", "pgr_h2"):
            assert float(row[f"{m}_6push"]) <= float(row[m]) * (1 + 1e-9) + 1e-12
    # the stored grasps read back (grasps_from_qpos) score to the same numbers
    again = tmp_path / "again"
    main(["--quick", "--stored", str(tmp_path / "sim_success_grasps.json"), "--out", str(again),
          "--bootstrap", "50"])
    assert (again / "sim_success.csv").read_text() == (tmp_path / "sim_success.csv").read_text()
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:
        main(["--relabel"])
    assert refused.value.code == 2 and "--relabel" in capsys.readouterr().err
