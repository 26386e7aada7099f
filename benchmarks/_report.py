"""What every benchmark script writes: the machine line, a results folder, tables, reports.

The suite (run.py) and the scripts it runs (db_scoring.py) or sits beside (convergence.py,
syngrasp_basis.py) import these from here, so no script imports another to reach them.
"""

from __future__ import annotations

import csv
import os
import pathlib
import platform


def machine() -> str:
    """CPU, cores, OS, Python, JAX and its devices, in one line."""
    import jax

    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor() or cpu
    dev = jax.devices()[0]
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}, "
            f"Python {platform.python_version()}, JAX {jax.__version__}, device "
            f"{dev.platform}:{getattr(dev, 'device_kind', '')} x{len(jax.devices())}")


def new_results_folder(out=None) -> pathlib.Path:
    """``out`` (created if needed), or by default a new folder ``bench-<date>-<time>`` of the
    working directory: a run never replaces results it was not told to replace."""
    if out is None:
        import time

        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = pathlib.Path.cwd() / f"bench-{stamp}"
        k = 1
        while out.exists():
            out, k = pathlib.Path.cwd() / f"bench-{stamp}-{k}", k + 1
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"results: {out}", flush=True)
    return out


def write_report(out, name, text):
    """Write ``text`` to ``out/name`` (creating ``out``) and print it."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / name).write_text(text + "\n")
    print(text)


def write(rows, stem):
    """``rows`` (dicts) as ``stem.csv`` and a Markdown table ``stem.md`` under the machine
    line; the columns are every key, in order of first appearance."""
    stem = pathlib.Path(stem)
    keys = list(rows[0].keys())
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = [f"Machine: {machine()}", "", "| " + " | ".join(keys) + " |",
             "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k, "")) for k in keys) + " |" for r in rows]
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
