"""benchmarks/_prediction.py: ROC AUC, its bootstrap interval and Spearman rho against
brute-force and SciPy references, the CSV tables it reads and writes, and its report."""

from __future__ import annotations

import importlib
import math
import pathlib
import sys

import numpy as np
import pytest
from scipy import stats

ROOT = pathlib.Path(__file__).resolve().parents[1]

# benchmarks/ is a folder of scripts, not a package: imported by name, as the other tests do
sys.path.insert(0, str(ROOT / "benchmarks"))
try:
    prediction = importlib.import_module("_prediction")
finally:
    sys.path.pop(0)


def _pairwise_auc(scores, labels):
    """P(positive > negative) + P(tie) / 2 by counting every (positive, negative) pair."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    wins = sum((p > q) + 0.5 * (p == q) for p in pos for q in neg)
    return wins / (len(pos) * len(neg))


def _tied_data(seed, n=60):
    """Scores with many ties (a few integer levels) and labels with both classes."""
    rng = np.random.default_rng(seed)
    labels = rng.random(n) < 0.4
    labels[:2] = True, False
    scores = rng.integers(0, 5, n) + labels * rng.integers(0, 2, n)
    return scores.astype(float), labels.astype(int)


# --- roc_auc ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_auc_equals_pairwise_count_with_ties(seed):
    scores, labels = _tied_data(seed)
    assert len(np.unique(scores)) < len(scores) // 4  # ties are exercised
    assert prediction.roc_auc(scores, labels) == pytest.approx(
        _pairwise_auc(scores, labels), abs=1e-12)


def test_auc_of_perfect_predictor_and_its_negation():
    rng = np.random.default_rng(0)
    labels = rng.random(50) < 0.5
    scores = labels + rng.random(50) * 0.5  # every positive above every negative
    assert prediction.roc_auc(scores, labels) == 1.0
    assert prediction.roc_auc(-scores, labels) == 0.0
    assert prediction.roc_auc(np.zeros(50), labels) == 0.5  # all tied


@pytest.mark.parametrize("transform", [lambda x: 3 * x - 7, np.exp, lambda x: x ** 3,
                                       np.arctan])
def test_auc_invariant_under_monotone_transform(transform):
    scores, labels = _tied_data(7)
    scores = scores + np.random.default_rng(7).normal(size=len(scores)) * 0.1
    scores[::5] = scores[1::5][: len(scores[::5])]  # some exact ties survive the transform
    assert prediction.roc_auc(transform(scores), labels) == pytest.approx(
        prediction.roc_auc(scores, labels), abs=1e-12)


def test_auc_drops_nan_scores_with_their_labels():
    scores = np.array([0.2, np.nan, 0.9, 0.4, np.nan, 0.1])
    labels = np.array([0, 1, 1, 1, 0, 0])
    keep = ~np.isnan(scores)
    assert prediction.roc_auc(scores, labels) == prediction.roc_auc(scores[keep], labels[keep])
    assert prediction.roc_auc(scores, labels) == _pairwise_auc(scores[keep], labels[keep])


def test_auc_without_both_classes_is_nan():
    assert math.isnan(prediction.roc_auc([0.1, 0.2, 0.3], [1, 1, 1]))
    assert math.isnan(prediction.roc_auc([0.1, 0.2, 0.3], [0, 0, 0]))
    # the only negative has a NaN score: no negative is left
    assert math.isnan(prediction.roc_auc([0.1, 0.2, np.nan], [1, 1, 0]))
    assert math.isnan(prediction.roc_auc([], []))


def test_auc_rejects_bad_labels_and_shapes():
    with pytest.raises(ValueError, match="labels: expected 0/1 values, got 2"):
        prediction.roc_auc([0.1, 0.2, 0.3], [0, 1, 2])
    with pytest.raises(ValueError, match="scores: expected 3 values"):
        prediction.roc_auc([0.1, 0.2], [0, 1, 1])
    with pytest.raises(ValueError, match="labels: expected a 1-D array"):
        prediction.roc_auc([[0.1, 0.2]], [[0, 1]])


# --- bootstrap ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_resampled_auc_equals_auc_of_each_resample(seed):
    scores, labels = _tied_data(seed, n=40)
    idx = np.random.default_rng(seed).integers(0, 40, size=(200, 40))
    idx[0] = np.flatnonzero(labels)[0]  # a resample with one class only
    got = prediction.resampled_auc(scores, labels, idx)
    want = [prediction.roc_auc(scores[i], labels[i]) for i in idx]
    assert math.isnan(got[0]) and math.isnan(want[0])
    np.testing.assert_allclose(got[1:], want[1:], rtol=0, atol=1e-12)


def _synthetic(n, seed):
    rng = np.random.default_rng(seed)
    labels = rng.random(n) < 0.4
    return rng.normal(size=n) + labels, labels


def test_bootstrap_interval_contains_estimate_and_narrows_with_data():
    widths = []
    for n in (100, 3000):
        scores, labels = _synthetic(n, seed=n)
        auc, low, high = prediction.bootstrap_auc(scores, labels, n_boot=1000, seed=1)
        assert auc == prediction.roc_auc(scores, labels)
        assert 0 <= low < auc < high <= 1
        widths.append(high - low)
    # the width shrinks as 1/sqrt(n): 30 times the grasps, about 5.5 times narrower
    assert widths[1] < widths[0] / 3


def test_bootstrap_is_reproducible_and_level_widens_it():
    scores, labels = _synthetic(300, seed=3)
    a = prediction.bootstrap_auc(scores, labels, n_boot=500, seed=4)
    assert a == prediction.bootstrap_auc(scores, labels, n_boot=500, seed=4)
    assert a != prediction.bootstrap_auc(scores, labels, n_boot=500, seed=5)
    wide = prediction.bootstrap_auc(scores, labels, n_boot=500, seed=4, level=0.99)
    assert wide[1] < a[1] and wide[2] > a[2]


def test_bootstrap_of_perfect_and_constant_scores():
    labels = np.array([0, 1] * 10)
    assert prediction.bootstrap_auc(labels * 2.0, labels, n_boot=200) == (1.0, 1.0, 1.0)
    assert prediction.bootstrap_auc(-2.0 * labels, labels, n_boot=200) == (0.0, 0.0, 0.0)
    assert prediction.bootstrap_auc(np.ones(20), labels, n_boot=200) == (0.5, 0.5, 0.5)


def test_bootstrap_nan_handling():
    scores, labels = _synthetic(200, seed=6)
    with_nan = scores.copy()
    with_nan[::7] = np.nan
    keep = ~np.isnan(with_nan)
    assert prediction.bootstrap_auc(with_nan, labels, n_boot=300) == (
        prediction.bootstrap_auc(scores[keep], labels[keep], n_boot=300))
    assert all(math.isnan(x) for x in prediction.bootstrap_auc([0.1, 0.2], [1, 1]))
    # one positive, one negative: a resample has both with probability 1/2, the rest skipped
    auc, low, high = prediction.bootstrap_auc([0.1, 0.9], [0, 1], n_boot=100)
    assert (auc, low, high) == (1.0, 1.0, 1.0)


def test_bootstrap_rejects_bad_options():
    with pytest.raises(ValueError, match="n_boot"):
        prediction.bootstrap_auc([0.1, 0.2], [0, 1], n_boot=0)
    with pytest.raises(ValueError, match="level"):
        prediction.bootstrap_auc([0.1, 0.2], [0, 1], level=95)


# --- spearman -----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_spearman_equals_scipy(seed):
    scores, labels = _tied_data(seed)
    values = np.random.default_rng(seed).normal(size=len(scores)) + scores
    for other in (labels, values, np.round(values)):
        assert prediction.spearman(scores, other) == pytest.approx(
            stats.spearmanr(scores, other).statistic, abs=1e-12)


def test_spearman_nan_and_constant():
    x = np.array([1.0, np.nan, 3.0, 2.0, 5.0, 4.0])
    y = np.array([2.0, 1.0, np.nan, 1.0, 3.0, 0.0])
    keep = ~(np.isnan(x) | np.isnan(y))
    assert prediction.spearman(x, y) == pytest.approx(
        stats.spearmanr(x[keep], y[keep]).statistic, abs=1e-12)
    assert math.isnan(prediction.spearman([1.0, 2.0, 3.0], [1, 1, 1]))
    assert math.isnan(prediction.spearman([2.0, 2.0, 2.0], [0, 1, 1]))
    assert math.isnan(prediction.spearman([1.0, np.nan], [0, 1]))


# --- CSV ----------------------------------------------------------------------------------


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    floats = [0.1, 1 / 3, 1e-300, -2.5e17, *rng.normal(size=5)]
    rows = [dict(name=f'g{i}, "quoted"\nline', x=x, n=i, ok=i % 2 == 0, blank=None)
            for i, x in enumerate(floats)]
    rows[0]["x"] = np.float64(0.1)  # a NumPy float is written as its value, not its repr
    rows[1]["n"] = np.int64(1)
    rows[2].pop("blank")  # a missing key is an empty cell
    rows[3]["x"] = math.nan
    path = tmp_path / "t.csv"
    prediction.write_rows(path, rows, ["name", "x", "n", "ok", "blank"])
    back = prediction.read_rows(path)
    assert len(back) == len(rows)
    for row, got in zip(rows, back):
        assert list(got) == ["name", "x", "n", "ok", "blank"]
        assert got["name"] == row["name"]
        assert got["n"] == str(int(row["n"]))
        assert got["ok"] == ("1" if row["ok"] else "0")
        assert got["blank"] == ""
        if math.isnan(row["x"]):
            assert got["x"] == ""
        else:
            assert float(got["x"]) == row["x"]  # exactly: repr(float) round-trips
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]


class _Unprintable:
    def __str__(self):
        raise RuntimeError("cannot format")


def test_failed_write_leaves_existing_file_unchanged(tmp_path):
    path = tmp_path / "t.csv"
    prediction.write_rows(path, [dict(a=1.5, b="x")], ["a", "b"])
    before = path.read_bytes()
    rows = [dict(a=float(i), b="y") for i in range(100)] + [dict(a=0.0, b=_Unprintable())]
    with pytest.raises(RuntimeError, match="cannot format"):
        prediction.write_rows(path, rows, ["a", "b"])
    assert path.read_bytes() == before
    with pytest.raises(ValueError, match=r"rows\[0\]: key 'c' is not in columns"):
        prediction.write_rows(path, [dict(a=1.0, c=2.0)], ["a", "b"])
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]  # no temporary file left


def test_failed_write_after_opening_removes_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "t.csv"
    prediction.write_rows(path, [dict(a=1.5)], ["a"])
    before = path.read_bytes()

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(prediction.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        prediction.write_rows(path, [dict(a=2.5)], ["a"])
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]


# --- report -------------------------------------------------------------------------------


def _table(seed=0):
    """Two data sets; in "bench": mug 4 grasps (3 replayed, 2 held), box 3 (2 replayed,
    0 held) and many grasps of "ball" that make the measures' statistics meaningful."""
    rng = np.random.default_rng(seed)
    rows = []

    def add(dataset, obj, success, perfect, rand, status=""):
        rows.append(dict(dataset=dataset, object=obj, success=success,
                         perfect="" if perfect is None else repr(perfect), perfect_status=status,
                         random="" if rand is None else repr(rand), random_status=status))

    for s in ("1", "1", "0", ""):
        add("bench", "mug", s, float(s or 0) + rng.random() * 0.5, rng.random())
    for s in ("0", "0", ""):
        add("bench", "box", s, rng.random() * 0.5, rng.random())
    for _ in range(60):
        s = int(rng.random() < 0.5)
        add("bench", "ball", str(s), s + rng.random() * 0.5, rng.random())
    add("bench", "ball", "1", None, None, status="INFEASIBLE")
    add("bench", "ball", "0", None, 0.3, status="NONFINITE")
    for s in (1, 0, 1):
        add("net", "cup", s, s + 0.1, rng.random())
    return rows


def _section(text, dataset):
    return text.split(f"## {dataset}\n", 1)[1].split("\n## ", 1)[0]


def test_report_success_rates_per_object():
    rows = _table()
    text = prediction.report(rows, ["random", "perfect"], n_boot=200)
    bench = _section(text, "bench")
    assert "| mug | 4 | 3 | 2 | 66.7 |" in bench
    assert "| box | 3 | 2 | 0 | 0.0 |" in bench
    ball = [r for r in rows if r["dataset"] == "bench" and r["object"] == "ball"]
    held = sum(r["success"] == "1" for r in ball)
    assert f"| ball | {len(ball)} | {len(ball)} | {held} | {100 * held / len(ball):.1f} |" in bench
    n_bench = sum(r["dataset"] == "bench" for r in rows)
    assert (f"| all objects | {n_bench} | {n_bench - 2} | {held + 2} | "
            f"{100 * (held + 2) / (n_bench - 2):.1f} |") in bench
    assert "| cup | 3 | 3 | 2 | 66.7 |" in _section(text, "net")


def test_report_ranks_perfect_measure_first():
    rows = _table()
    text = prediction.report(rows, ["random", "perfect"], n_boot=200)
    bench = _section(text, "bench")
    lines = bench.splitlines()
    perfect = next(i for i, s in enumerate(lines) if s.startswith("| perfect |"))
    rand = next(i for i, s in enumerate(lines) if s.startswith("| random |"))
    assert perfect < rand
    # perfect: the replayed grasps less the two without a value (INFEASIBLE, NONFINITE)
    replayed = sum(r["dataset"] == "bench" and r["success"] != "" for r in rows)
    assert lines[perfect].startswith(f"| perfect | {replayed - 2} | 1.000 | [1.000, 1.000] |")
    assert lines[rand].startswith(f"| random | {replayed - 1} |")
    assert "Highest AUC: perfect (1.000" in bench
    assert "does not overlap that of the second, random" in bench
    assert "INFEASIBLE 1, NONFINITE 1" in bench
    assert "2 grasps with an empty success" in bench
    # the same call gives the same text (the bootstrap is seeded)
    assert text == prediction.report(rows, ["random", "perfect"], n_boot=200)


def test_report_names_bad_fields():
    rows = _table()
    rows[3]["success"] = "yes"
    with pytest.raises(ValueError, match=r"rows\[3\]\['success'\]"):
        prediction.report(rows, ["perfect"], n_boot=10)
    rows = _table()
    rows[5]["perfect"] = "high"
    with pytest.raises(ValueError, match=r"rows\[5\]\['perfect'\]"):
        prediction.report(rows, ["perfect"], n_boot=10)
    with pytest.raises(ValueError, match=r"rows\[0\]: no column 'missing'"):
        prediction.report(_table(), ["missing"], n_boot=10)
