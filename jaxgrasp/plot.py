"""Figures of scoring results (matplotlib, written to files; used by ``jaxgrasp plot``)."""

from __future__ import annotations

import pathlib

import numpy as np

from jaxgrasp._io import atomic_path


def _floor(v):
    """Values for a log axis: zeros and tiny values (infeasible, ~1e-12) at 1e-13."""
    return np.clip(np.nan_to_num(v, nan=1e-13), 1e-13, None)


def results_figure(results, out, labels=None):
    """Histogram of each results file, PGR-vs-PCR style scatter of the first two (rows
    matched by database index), and the median per object id; saved atomically to ``out``.

    Args:
      results: paths of ``jaxgrasp score`` outputs (``.h5`` or ``.csv``).
      out: figure path (the extension picks the format).
      labels: one label per results file (default: the file stems).

    Returns:
      The path written.
    """
    plt = _pyplot()
    from jaxgrasp.scoring import read_results

    paths = [pathlib.Path(r) for r in results]
    if labels and len(labels) != len(paths):
        raise ValueError(f"labels: expected {len(paths)} labels, got {len(labels)}")
    data = [read_results(p) for p in paths]
    runs = [_run_name(d) for d in data]
    labels = list(labels) if labels else [p.name for p in paths]
    has_ids = "object_id" in data[0]
    ncols = 1 + (len(data) >= 2) + has_ids
    fig, axes = plt.subplots(1, ncols, figsize=(4.2 * ncols, 3.4), squeeze=False)
    axes = axes[0]
    bins = np.logspace(-13, 3, 49)
    # thinner and dashed for each later file: equal histograms stay visible, one on another
    styles = ["-", "--", ":", "-."]
    for j, (d, lab) in enumerate(zip(data, labels)):
        axes[0].hist(_floor(d["value"]), bins=bins, histtype="step",
                     lw=max(2.2 - 0.6 * j, 0.8), ls=styles[j % len(styles)],
                     label=f"{lab} (n={len(d['value'])})")
    axes[0].set_xscale("log")
    axes[0].set_xlabel("robustness 1/V (values < 1e-13 at 1e-13)")
    axes[0].set_ylabel("grasps")
    axes[0].legend(fontsize=7)
    k = 1
    if len(data) >= 2:
        a, b = data[0], data[1]
        common, ia, ib = np.intersect1d(a["index"], b["index"], return_indices=True)
        ax = axes[k]
        ax.loglog(_floor(a["value"][ia]), _floor(b["value"][ib]), ".", ms=3, alpha=0.5)
        lim = [1e-13, max(1.0, float(np.nanmax(_floor(b["value"][ib]), initial=1.0)) * 2)]
        ax.plot(lim, lim, "k--", lw=0.8)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_title(f"{len(common)} grasps in both", fontsize=9)
        k += 1
    if has_ids:
        ax = axes[k]
        for j, (d, lab) in enumerate(zip(data, labels)):
            ids = np.asarray(d["object_id"])
            names = sorted(set(ids.tolist()))
            med = [float(np.nanmedian(_floor(d["value"][ids == s]))) for s in names]
            x = np.arange(len(names)) + 0.8 * (j / len(data) - 0.4)
            ax.bar(x, med, width=0.8 / len(data), label=lab)
            ax.set_xticks(np.arange(len(names)), names, rotation=45, ha="right", fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("median per object")
        # above the axes: a legend inside would cover bars
        ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0),
                  ncol=len(data), frameon=False)
    fig.suptitle("; ".join(f"{lab}: {r or 'method not recorded (CSV / Parquet file)'}"
                           for lab, r in zip(labels, runs)), fontsize=9, y=0.99)
    fig.tight_layout()
    return _save(fig, out)


def _run_name(d) -> str | None:
    """The measure and convention of a results file's run (HDF5 files record them)."""
    run = d.get("run")
    if not run:
        return None
    method = "PCR" if run["method"] == "pcr" else f"PGR {run['method']}"
    if run["method"] == "h2":
        method += f" h={run['h']}"
    return f"{method}, {run['convention']} convention"


def demo_figure(rows, out, convention=None):
    """Bar chart of the ``jaxgrasp demo`` rows (PCR and PGR exact / H1 / H2 per nc, log
    scale), saved atomically to ``out``; returns the path.

    A log axis has no place for 0: an INFEASIBLE result (value 0) is marked with an x and
    the word "infeasible" at the foot of its slot instead of a bar, a missing value (None or
    NaN: INVALID, NONFINITE) with "n/a". The legend sits beside the axes, so it covers no
    bar; the title names the convention.

    Args:
      rows: dicts with ``nc``, ``measure``, ``value`` and ``status`` (the demo's rows).
      out: figure path (the extension picks the format).
      convention: "paper" or "syngrasp", named in the title (None: not named).
    """
    plt = _pyplot()
    ncs = sorted({r["nc"] for r in rows})
    measures = list(dict.fromkeys(r["measure"] for r in rows))
    cell = {(r["nc"], r["measure"]): r for r in rows}
    finite = [float(r["value"]) for r in rows
              if r["value"] is not None and np.isfinite(r["value"]) and r["value"] > 0]
    top = max(finite, default=1.0) * 3.0
    foot = min(min(finite, default=1.0) / 100.0, top / 1e4)
    fig, ax = plt.subplots(figsize=(2.8 + 1.4 * len(ncs), 3.4), layout="constrained")
    width = 0.8 / len(measures)
    for j, m in enumerate(measures):
        color = f"C{j}"
        xs = np.arange(len(ncs)) + (j - (len(measures) - 1) / 2) * width
        for x, nc in zip(xs, ncs):
            r = cell.get((nc, m))
            if r is None:
                continue
            v = r["value"]
            if v is not None and np.isfinite(v) and v > 0:
                ax.bar(x, v - foot, bottom=foot, width=width, color=color)
                continue
            infeasible = r.get("status") == "INFEASIBLE" or v == 0
            ax.plot(x, foot * 3.0, marker="x" if infeasible else "o", mfc="none", ms=7,
                    mew=1.5, color=color, ls="none")
            ax.text(x, foot * 9.0, "infeasible" if infeasible else "n/a", rotation=90,
                    rotation_mode="anchor", ha="left", va="center", fontsize=7, color=color)
    ax.set_xticks(np.arange(len(ncs)), [f"nc = {nc}" for nc in ncs])
    ax.set_yscale("log")
    ax.set_ylim(foot, top)
    ax.set_ylabel("robustness 1/V")
    title = "paradigmatic hand, reference grasps"
    if convention:
        title += f", {convention} convention"
    ax.set_title(title, fontsize=9)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color=f"C{j}", label=m) for j, m in enumerate(measures)]
    handles.append(Line2D([], [], marker="x", color="0.3", ls="none",
                          label="infeasible (value 0)"))
    if any(r["value"] is None or not np.isfinite(r["value"]) for r in rows):
        handles.append(Line2D([], [], marker="o", mfc="none", color="0.3", ls="none",
                              label="n/a (no value)"))
    fig.legend(handles=handles, loc="outside right upper", fontsize=7, frameon=False)
    return _save(fig, out)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def sweep_figure(rows, out, x="nz", title=None):
    """One panel per contact count: each method's value against ``x`` ("nz", the number of
    activated synergies, or "mu"), log scale; the rows of :func:`jaxgrasp.paper.sweep` (one
    convention; at other values of the remaining variable, one line each). Saved
    atomically to ``out``; returns the path. The paper's Fig. 2(c, d), 3 and 6 analogues."""
    if x not in ("nz", "mu"):
        raise ValueError(f"x: expected 'nz' or 'mu', got {x!r}")
    other = "mu" if x == "nz" else "nz"
    plt = _pyplot()
    ncs = sorted({r["nc"] for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, len(ncs), figsize=(3.3 * len(ncs) + 2.0, 3.2), squeeze=False,
                             sharey=True, layout="constrained")
    labels = {"pcr": "PCR", "exact": "PGR exact", "h1": "PGR H1", "h2": "PGR H2 (h=3)",
              "h2-4": "PGR H2 (h=4)"}
    # each later line thinner, dashed and with smaller markers, so that a line equal to an
    # earlier one (PCR = PGR at nc = 3, H2 with h = 3 and 4 at many nz) stays visible on it
    styles = ["-", "--", "-.", ":", (0, (5, 1, 1, 1))]
    for ax, nc in zip(axes[0], ncs):
        j = 0
        for m in methods:
            sel = [r for r in rows if r["nc"] == nc and r["method"] == m]
            for o in sorted({r[other] for r in sel}):
                pts = sorted((r[x], r["value"]) for r in sel if r[other] == o)
                lab = labels.get(m, m) + (f", {other}={o:g}" if len({r[other] for r in sel}) > 1
                                          else "")
                ax.plot([p[0] for p in pts], _floor([p[1] for p in pts]),
                        ls=styles[j % len(styles)], marker="o", ms=max(5 - j, 2),
                        lw=max(2.4 - 0.4 * j, 0.8), label=lab)
                j += 1
        ax.set_yscale("log")
        ax.set_title(f"nc = {nc}", fontsize=9)
        ax.set_xlabel("activated synergies" if x == "nz" else "friction coefficient mu")
        if x == "nz":
            from matplotlib.ticker import MaxNLocator

            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("robustness 1/V (< 1e-13 at 1e-13)")
    # one legend for all panels, beside them: inside a panel it covers lines
    handles, names = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside right center", fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, out)


def sigma_min_figure(rows, out):
    """sigma_min(G) against nc, one line per synergy count (rows of
    :func:`jaxgrasp.paper.sigma_min_table`; the paper's Fig. 7); returns the path."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.4, 3.2))
    for i, n in enumerate(sorted({r["nz"] for r in rows})):
        pts = sorted((r["nc"], r["sigma_min_G"]) for r in rows if r["nz"] == n)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "os^dv"[i % 5] + "-", ms=max(8 - 2 * i, 3),
                mfc="none", label=f"{n} synergies")
    ax.set_xlabel("contacts nc")
    ax.set_ylabel("sigma_min(G)")
    ax.set_title("paradigmatic hand, reference grasps", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out)


def _save(fig, out):
    import matplotlib.pyplot as plt

    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=110, format=pathlib.Path(out).suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return pathlib.Path(out)
