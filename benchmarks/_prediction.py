"""How well a grasp-quality measure predicts a binary outcome: a grasp held (1) or failed (0)
when it is replayed in a physics simulation.

Definitions (``s`` a measure's scores, ``y`` the 0/1 outcomes, NaN scores dropped with their
outcomes):

- ROC AUC, the Mann-Whitney statistic: the probability that a random held grasp scores above
  a random failed one, ties counted 1/2,
  ``AUC = (R1 - n1 (n1 + 1) / 2) / (n1 n0)``, with ``R1`` the sum of the held grasps' average
  ranks (``scipy.stats.rankdata``) among all ``n1 + n0`` grasps. Equal to the pairwise count
  ``sum_ij ([s_i > s_j] + [s_i = s_j] / 2) / (n1 n0)`` over held ``i`` and failed ``j``; it
  depends only on the order of the scores, so a monotone increasing transform leaves it
  unchanged. Undefined (NaN) without both classes.
- Percentile bootstrap: the grasps are resampled with replacement, ``n`` of ``n``, and the
  AUC computed on each resample; a resample that misses a class has no AUC and is skipped.
  The interval at level ``L`` is the ``(1 - L) / 2`` and ``(1 + L) / 2`` quantiles of the
  resampled AUCs.
- Spearman rho: the Pearson correlation of the average ranks of the two sides
  (``scipy.stats.spearmanr``); with a 0/1 side it measures the same ordering as the AUC, on
  another scale. Undefined (NaN) when either side is constant.

``report`` writes these statistics as Markdown, per data set: the success rate per object and
the measures ranked by AUC. ``read_rows`` / ``write_rows`` are the CSV tables it reads.
"""

from __future__ import annotations

import csv
import math
import numbers
import os
import pathlib
import secrets
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from scipy import stats

# one bootstrap chunk holds at most this many resampled grasps (resamples x grasps), which
# bounds the memory of the vectorised count (a few arrays of this size) whatever n_boot is
_CHUNK_ELEMENTS = 2_000_000

_MISSING = "n/a"


# --- statistics ---------------------------------------------------------------------------


def _as_labels(labels, name: str = "labels") -> np.ndarray:
    """``labels`` as a 1-D bool array; ValueError for anything but 0/1 (bool, int or float)."""
    y = np.asarray(labels)
    if y.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {y.shape}")
    if y.dtype == bool:
        return y
    if not np.issubdtype(y.dtype, np.number):
        raise ValueError(f"{name}: expected 0/1 values, got dtype {y.dtype}")
    bad = y[(y != 0) & (y != 1)]
    if bad.size:
        raise ValueError(f"{name}: expected 0/1 values, got {bad[0].item()!r}")
    return y == 1


def _as_scores(scores, n: int | None = None, name: str = "scores") -> np.ndarray:
    """``scores`` as a 1-D float array (of length ``n`` when given)."""
    try:
        s = np.asarray(scores, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected numbers, got {e}") from None
    if s.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {s.shape}")
    if n is not None and len(s) != n:
        raise ValueError(f"{name}: expected {n} values (one per label), got {len(s)}")
    return s


def _clean(scores, labels) -> tuple[np.ndarray, np.ndarray]:
    """(scores, labels) with the NaN scores and their labels dropped."""
    y = _as_labels(labels)
    s = _as_scores(scores, len(y))
    keep = ~np.isnan(s)
    return s[keep], y[keep]


def roc_auc(scores, labels) -> float:
    """The ROC AUC of ``scores`` for ``labels``: P(a positive scores above a negative), ties 1/2.

    Args:
        scores: (n,) floats; NaN entries are dropped together with their labels.
        labels: (n,) 0/1 (bool, int or float).

    Returns:
        The Mann-Whitney AUC in [0, 1]; NaN when no positive or no negative is left.

    >>> roc_auc([0.1, 0.4, 0.4, 0.9], [0, 0, 1, 1])
    0.875
    """
    s, y = _clean(scores, labels)
    n1 = int(y.sum())
    n0 = len(y) - n1
    if n1 == 0 or n0 == 0:
        return math.nan
    r1 = float(stats.rankdata(s)[y].sum())
    return (r1 - n1 * (n1 + 1) / 2) / (n1 * n0)


def resampled_auc(scores, labels, index) -> np.ndarray:
    """The ROC AUC of each resample ``scores[index[b]], labels[index[b]]``, without sorting
    any resample.

    The scores are grouped once into their distinct values (ascending); a resample is then
    its count of positives and negatives per value, and its Mann-Whitney count is
    ``sum_v pos_v (neg_below_v + neg_v / 2)``, the same number as :func:`roc_auc` of the
    resample.

    Args:
        scores: (n,) floats, no NaN (drop them first).
        labels: (n,) 0/1.
        index: (B, m) integers in [0, n), one resample per row.

    Returns:
        (B,) AUCs; NaN for a resample without both classes.
    """
    y = _as_labels(labels)
    s = _as_scores(scores, len(y))
    if np.isnan(s).any():
        raise ValueError("scores: NaN values; drop them (with their labels) before resampling")
    idx = np.asarray(index)
    if idx.ndim != 2 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"index: expected a 2-D integer array, got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(s)):
        raise ValueError(f"index: expected values in [0, {len(s)}), got "
                         f"[{idx.min()}, {idx.max()}]")
    n_res = idx.shape[0]
    groups, value_of = np.unique(s, return_inverse=True)
    g = len(groups)
    # key b * g + v: resample b, distinct value v; bincount gives the (B, g) count tables
    key = (value_of[idx] + g * np.arange(n_res)[:, None]).ravel()
    total = np.bincount(key, minlength=n_res * g).reshape(n_res, g)
    pos = np.bincount(key, weights=y[idx].ravel(), minlength=n_res * g).reshape(n_res, g)
    neg = total - pos
    neg_below = np.cumsum(neg, axis=1) - neg
    u = (pos * (neg_below + 0.5 * neg)).sum(axis=1)
    n1, n0 = pos.sum(axis=1), neg.sum(axis=1)
    both = (n1 > 0) & (n0 > 0)
    out = np.full(n_res, np.nan)
    out[both] = u[both] / (n1[both] * n0[both])
    return out


def bootstrap_auc(scores, labels, *, n_boot: int = 2000, seed: int = 0,
                  level: float = 0.95) -> tuple[float, float, float]:
    """The ROC AUC and its percentile bootstrap interval over grasps resampled with replacement.

    Args:
        scores: (n,) floats; NaN entries are dropped together with their labels.
        labels: (n,) 0/1.
        n_boot: number of resamples drawn; those missing a class are skipped.
        seed: seed of ``numpy.random.default_rng``; the same seed gives the same interval.
        level: the interval's coverage, in (0, 1).

    Returns:
        (auc, low, high); all NaN when the AUC is undefined, (auc, NaN, NaN) when no resample
        has both classes.

    >>> auc, low, high = bootstrap_auc([0.1, 0.4, 0.4, 0.9, 0.2, 0.7], [0, 0, 1, 1, 0, 1])
    >>> low <= auc <= high
    True
    """
    if isinstance(n_boot, bool) or not isinstance(n_boot, numbers.Integral) or n_boot < 1:
        raise ValueError(f"n_boot: expected a positive integer, got {n_boot!r}")
    if not 0 < level < 1:
        raise ValueError(f"level: expected a coverage in (0, 1), got {level!r}")
    s, y = _clean(scores, labels)
    auc = roc_auc(s, y)
    if math.isnan(auc):
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    n = len(s)
    per_chunk = max(1, _CHUNK_ELEMENTS // n)
    boots = []
    for start in range(0, int(n_boot), per_chunk):
        b = min(per_chunk, int(n_boot) - start)
        boots.append(resampled_auc(s, y, rng.integers(n, size=(b, n))))
    boot = np.concatenate(boots)
    boot = boot[~np.isnan(boot)]
    if not boot.size:
        return auc, math.nan, math.nan
    low, high = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return auc, float(low), float(high)


def spearman(scores, labels_or_values) -> float:
    """Spearman's rank correlation of ``scores`` with ``labels_or_values``.

    Args:
        scores: (n,) floats.
        labels_or_values: (n,) floats (0/1 outcomes or any values); the pairs where either
            side is NaN are dropped.

    Returns:
        rho in [-1, 1]; NaN when fewer than two pairs are left or either side is constant.

    >>> round(spearman([1.0, 2.0, 3.0, 4.0], [0, 0, 1, 1]), 6)
    0.894427
    """
    x = _as_scores(scores)
    v = _as_scores(labels_or_values, len(x), name="labels_or_values")
    keep = ~(np.isnan(x) | np.isnan(v))
    x, v = x[keep], v[keep]
    # a constant side has no ranks to correlate (scipy warns and returns NaN)
    if len(x) < 2 or np.all(x == x[0]) or np.all(v == v[0]):
        return math.nan
    return float(stats.spearmanr(x, v).statistic)


# --- CSV tables ---------------------------------------------------------------------------


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's machine name."""
    import platform

    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def read_rows(path) -> list[dict]:
    """The rows of the CSV file ``path``, one dict of strings per row keyed by the header."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _cell(value) -> str:
    """One CSV cell: empty for None and NaN, ``repr(float)`` for reals (the shortest string
    that reads back as the same float), 1/0 for booleans, ``str`` otherwise."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "1" if value else "0"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        x = float(value)
        return "" if math.isnan(x) else repr(x)
    return str(value)


def _cells(rows: Iterable[Mapping], columns: Sequence[str]) -> list[list[str]]:
    """Every row as its cells in the order of ``columns``; a key not in ``columns`` is an
    error, so that a misspelt column is not dropped silently."""
    known = set(columns)
    out = []
    for i, row in enumerate(rows):
        extra = [k for k in row if k not in known]
        if extra:
            raise ValueError(f"rows[{i}]: key {extra[0]!r} is not in columns")
        out.append([_cell(row.get(c)) for c in columns])
    return out


def _names(values, what: str, kind: str) -> list:
    """``values`` as a list of unique strings; ValueError naming ``what`` otherwise."""
    values = list(values)
    if not values or not all(isinstance(v, str) for v in values):
        raise ValueError(f"{what}: expected a non-empty list of {kind}, got {values!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"{what}: expected unique names, got {values!r}")
    return values


def write_rows(path, rows: Iterable[Mapping], columns: Sequence[str]) -> None:
    """Write ``rows`` to the CSV file ``path`` under the header ``columns``, atomically.

    Every cell is formatted before the file is opened, and the table goes to a temporary file
    in the same folder that replaces ``path`` only once complete (``os.replace``): a failure
    at any point leaves an existing ``path`` as it was.

    Args:
        path: the file to write.
        rows: dicts keyed by column names; a missing key or None is an empty cell, NaN too.
        columns: the header, unique strings.
    """
    columns = _names(columns, "columns", "strings")
    cells = _cells(rows, columns)
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    # O_EXCL: never writes through a file that already exists; 0o666 leaves the mode to umask
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with open(fd, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(columns)
            w.writerows(cells)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --- report -------------------------------------------------------------------------------


def _field(row: Mapping, i: int, key: str):
    if key not in row:
        raise ValueError(f"rows[{i}]: no column {key!r}")
    return row[key]


def _success(value, i: int) -> int | None:
    """A row's outcome: 1 held, 0 failed, None not replayed (empty or None)."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if x not in (0.0, 1.0):
        raise ValueError(f"rows[{i}]['success']: expected 0, 1 or empty, got {value!r}")
    return int(x)


def _value(value, i: int, key: str) -> float:
    """A measure's value: NaN (no value) for empty or None, the float otherwise."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"rows[{i}][{key!r}]: expected a number or empty, "
                         f"got {value!r}") from None


def _cell_md(text) -> str:
    return str(text).replace("|", "\\|")


def _num(x: float, digits: int = 3) -> str:
    return _MISSING if math.isnan(x) else f"{x:.{digits}f}"


def _interval(low: float, high: float) -> str:
    return _MISSING if math.isnan(low) else f"[{low:.3f}, {high:.3f}]"


def _rate_table(rows: list[dict]) -> list[str]:
    """The success-rate table: per object (sorted) and overall."""
    lines = ["| object | grasps | replayed | held | rate (%) |", "|---|---:|---:|---:|---:|"]

    def line(name, sel):
        replayed = [r["success"] for r in sel if r["success"] is not None]
        held = sum(replayed)
        rate = _num(100 * held / len(replayed), 1) if replayed else _MISSING
        return f"| {_cell_md(name)} | {len(sel)} | {len(replayed)} | {held} | {rate} |"

    for obj in sorted({r["object"] for r in rows}):
        lines.append(line(obj, [r for r in rows if r["object"] == obj]))
    lines.append(line("all objects", rows))
    return lines


def _measure_stats(rows: list[dict], m: str, n_boot: int, seed: int) -> dict:
    """AUC, interval, rho and counts of measure ``m`` over the replayed ``rows``."""
    v = np.array([r["values"][m] for r in rows], float)
    y = np.array([r["success"] for r in rows], float)
    has = ~np.isnan(v)
    auc, low, high = bootstrap_auc(v[has], y[has], n_boot=n_boot, seed=seed)
    no_value = {}
    for r in rows:
        if math.isnan(r["values"][m]):
            status = r["status"][m] or "no status"
            no_value[status] = no_value.get(status, 0) + 1
    return dict(measure=m, used=int(has.sum()), auc=auc, low=low, high=high,
                rho=spearman(v[has], y[has]), no_value=no_value)


def _ranking(table: list[dict]) -> list[str]:
    """The measures by AUC, descending (undefined AUCs last), then by name."""
    table = sorted(table, key=lambda t: (math.isnan(t["auc"]), -np.nan_to_num(t["auc"]),
                                         t["measure"]))
    lines = ["| measure | grasps used | AUC | 95 % interval | Spearman rho |",
             "|---|---:|---:|---|---:|"]
    lines += [f"| {_cell_md(t['measure'])} | {t['used']} | {_num(t['auc'])} | "
              f"{_interval(t['low'], t['high'])} | {_num(t['rho'])} |" for t in table]
    return lines + [""] + _best_sentence([t for t in table if not math.isnan(t["auc"])])


def _best_sentence(ranked: list[dict]) -> list[str]:
    if not ranked:
        return ["No measure has an AUC (it needs held and failed grasps with a value)."]
    best = ranked[0]
    head = (f"Highest AUC: {best['measure']} ({_num(best['auc'])}, 95 % interval "
            f"{_interval(best['low'], best['high'])})")
    if len(ranked) == 1:
        return [head + "; no second measure has an AUC."]
    second = ranked[1]
    other = (f"{second['measure']} ({_num(second['auc'])}, "
             f"{_interval(second['low'], second['high'])})")
    if math.isnan(best["low"]) or math.isnan(second["low"]):
        return [head + f"; its interval cannot be compared with that of {other}."]
    # best['auc'] >= second['auc']: the intervals overlap unless the best one lies above
    overlap = best["low"] <= second["high"] and second["low"] <= best["high"]
    return [head + f"; its interval {'overlaps' if overlap else 'does not overlap'} that of "
            f"the second, {other}."]


def _missing_note(table: list[dict], replayed: int, not_replayed: int) -> list[str]:
    parts = []
    for t in table:
        k = sum(t["no_value"].values())
        by_status = ", ".join(f"{s} {c}" for s, c in sorted(t["no_value"].items()))
        parts.append(f"{t['measure']} {k}" + (f" ({by_status})" if k else ""))
    return [f"Each measure's statistics use the {replayed} replayed grasps (success 0 or 1) "
            f"where it has a value; {not_replayed} grasps with an empty success (not replayed) "
            "are left out. An empty or NaN value is no value, whatever its status. Replayed "
            "grasps without a value, by status: " + "; ".join(parts) + "."]


def _parse(rows: Sequence[Mapping], measures: list[str]) -> list[dict]:
    """The rows as dicts of parsed fields; ValueError naming the row and column."""
    out = []
    for i, row in enumerate(rows):
        out.append(dict(
            dataset=str(_field(row, i, "dataset")), object=str(_field(row, i, "object")),
            success=_success(_field(row, i, "success"), i),
            values={m: _value(_field(row, i, m), i, m) for m in measures},
            # the status only explains a missing value, so a table may leave it out
            status={m: str(row.get(m + "_status") or "") for m in measures}))
    return out


def report(rows: Sequence[Mapping], measures: Sequence[str], *, n_boot: int = 2000,
           seed: int = 0) -> str:
    """The Markdown report: per data set, success rates per object and the measures by AUC.

    Args:
        rows: dicts with ``dataset``, ``object``, ``success`` ("0"/"1", 0/1, or empty: not
            replayed), and per measure ``m`` a value ``m`` (a number or float string; empty:
            no value) and optionally a status ``m + "_status"``.
        measures: the measure names, each a value column of every row.
        n_boot, seed: the bootstrap of :func:`bootstrap_auc` (the same for every measure).

    Returns:
        The Markdown text.
    """
    measures = _names(measures, "measures", "names")
    parsed = _parse(rows, measures)
    lines = ["# Grasp-quality measures as predictors of replay success", "",
             "AUC: the probability that a held grasp scores above a failed one (ties count "
             "1/2). 95 % interval: percentile bootstrap over grasps resampled with "
             f"replacement ({n_boot} resamples, seed {seed}; resamples without both outcomes "
             "skipped). Spearman rho: rank correlation of the value with success (0/1)."]
    for ds in sorted({r["dataset"] for r in parsed}):
        sel = [r for r in parsed if r["dataset"] == ds]
        replayed = [r for r in sel if r["success"] is not None]
        table = [_measure_stats(replayed, m, n_boot, seed) for m in measures]
        lines += ["", f"## {ds}", "", "### Success rate", "", *_rate_table(sel), "",
                  "### Measures by ROC AUC", "", *_ranking(table), "",
                  *_missing_note(table, len(replayed), len(sel) - len(replayed))]
    return "\n".join(lines) + "\n"
