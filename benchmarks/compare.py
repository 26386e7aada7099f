"""The user-facing latency figures of a git revision and of the working tree, side by side.

``python benchmarks/run.py --compare REV [--rounds N]`` (from the repository root). REV is
unpacked beside the working tree (``git archive`` into a temporary folder that is removed
at the end; nothing is written into the repository) and each version is imported through
``PYTHONPATH`` in processes of its own, run from a temporary folder. Each round runs every
figure for both versions, the old one first in odd rounds and the new one first in even
rounds:

* in one process, the compilation cache off (``JAXGRASP_CACHE_DIR=off``), each the median of
  repeated calls after a first call that compiles: batched PCR of the 15-contact reference
  grasp (20,000 grasps, grasps per second, 3 calls), H2 PGR of the 15-contact grasp alone
  (milliseconds, 30 calls), exact PGR of the 12-contact grasp in the SynGrasp convention
  (seconds, 3 calls);
* ``jaxgrasp demo`` (its defaults) with a fresh compilation cache, a first and a second run
  (wall seconds of the command, interpreter start included);
* ``jaxgrasp score`` (default method, exact) on an example database of 200 grasps written by
  that version's ``jaxgrasp example-db --n 200``, the cache off (wall seconds).

The table gives each version's values round by round and new / old of their medians (for
grasps per second above 1 is faster, for times below 1). Other processes on the machine
change the figures: compare only the two columns of one table. ``JAXGRASP_CPU_DEVICES``
and ``XLA_FLAGS`` are passed to both versions as they are.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: (key, what, unit, higher is better)
FIGURES = (
    ("pcr_batch", "batched PCR, nc = 15, 20,000 grasps", "grasps/s", True),
    ("h2_15", "H2 PGR, nc = 15, one grasp", "ms", False),
    ("exact_12", "exact PGR, nc = 12, syngrasp convention", "s", False),
    ("demo_first", "`jaxgrasp demo`, first run (fresh cache)", "s", False),
    ("demo_second", "`jaxgrasp demo`, second run", "s", False),
    ("score", "`jaxgrasp score` of a 200-grasp example database (exact, cache off)", "s",
     False),
)

# runs against old revisions too: no jaxgrasp name newer than the oldest one compared
# (``setup`` is asked for, ``Grasp.broadcast`` and the method-name constants are not used)
_LATENCY = r"""
import json, statistics, time
import jaxgrasp
if hasattr(jaxgrasp, "setup"):
    jaxgrasp.setup()
import jax, jax.numpy as jnp
from jaxgrasp import hands

def median_time(fn, repeats):
    jax.block_until_ready(fn())
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)

hand = hands.paradigmatic()
g15 = hand.grasp(hands.reference_contacts(15))
n = 20000
gb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), g15)
scale = 1.0 + 0.01 * jnp.sin(jnp.arange(n, dtype=jnp.float64))  # distinct problems
gb = gb.replace(J=gb.J * scale[:, None, None])
out = {"pcr_batch": n / median_time(lambda: jaxgrasp.pcr(gb), 3),
       "h2_15": 1e3 * median_time(lambda: jaxgrasp.pgr(g15, method="h2"), 30)}
g12 = hand.grasp(hands.reference_contacts(12))
out["exact_12"] = median_time(lambda: jaxgrasp.pgr(g12, convention="syngrasp"), 3)
print(json.dumps(out))
"""

_TIMEOUT = 1800


def unpack(rev: str, folder: pathlib.Path) -> str:
    """Write the package of git revision ``rev`` into ``folder``; return its short hash."""
    short = subprocess.run(["git", "rev-parse", "--short", f"{rev}^{{commit}}"], cwd=ROOT,
                           check=True, capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", "--format=tar", short, "jaxgrasp"], cwd=ROOT,
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    return short


def _run(cmd, tree, cache, work, base_env) -> tuple[float, str]:
    """Run ``cmd`` with the package of ``tree``: (wall seconds, stdout)."""
    t0 = time.perf_counter()
    env = dict(base_env, PYTHONPATH=str(tree), JAXGRASP_CACHE_DIR=str(cache))
    proc = subprocess.run(cmd, env=env, cwd=work, text=True, capture_output=True,
                          timeout=_TIMEOUT)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3):  # 3: some grasp did not converge (a result)
        raise RuntimeError(f"{' '.join(map(str, cmd))} with {tree} failed "
                           f"({proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall, proc.stdout


def one_round(tree: pathlib.Path, work: pathlib.Path, base_env: dict) -> dict:
    """Every figure of :data:`FIGURES` for the package in ``tree``."""
    py = sys.executable
    _, out = _run([py, "-c", _LATENCY], tree, "off", work, base_env)
    figures = json.loads(out.strip().splitlines()[-1])
    cache = pathlib.Path(tempfile.mkdtemp(prefix="cache-", dir=work))
    demo = [py, "-m", "jaxgrasp", "demo", "--figure", ""]
    figures["demo_first"] = _run(demo, tree, cache, work, base_env)[0]
    figures["demo_second"] = _run(demo, tree, cache, work, base_env)[0]
    shutil.rmtree(cache, ignore_errors=True)
    figures["score"] = _run([py, "-m", "jaxgrasp", "score", "db.h5", "--out", "scores.h5",
                             "--quiet", "--overwrite"], tree, "off", work, base_env)[0]
    return figures


def compare(rev: str, rounds: int = 2, base_env: dict | None = None) -> str:
    """The markdown table of :data:`FIGURES` for ``rev`` and the working tree."""
    if rounds < 1:
        raise ValueError(f"rounds: expected a positive integer, got {rounds!r}")
    base_env = dict(os.environ if base_env is None else base_env)
    base_env.pop("PYTHONPATH", None)
    with tempfile.TemporaryDirectory(prefix="jaxgrasp-compare-") as tmp:
        tmp = pathlib.Path(tmp)
        (tmp / "old").mkdir()
        label = unpack(rev, tmp / "old")
        trees = {"old": tmp / "old", "new": ROOT}
        for name, tree in trees.items():
            (tmp / f"work-{name}").mkdir()
            _run([sys.executable, "-m", "jaxgrasp", "example-db", "db.h5", "--n", "200"],
                 tree, "off", tmp / f"work-{name}", base_env)
        seen = {"old": [], "new": []}
        for r in range(rounds):
            for name in ("old", "new") if r % 2 == 0 else ("new", "old"):
                print(f"round {r + 1}/{rounds}: {name}", file=sys.stderr, flush=True)
                seen[name].append(one_round(trees[name], tmp / f"work-{name}", base_env))
    return table(seen, label)


def _fmt(v: float) -> str:
    return f"{v / 1e3:.1f}k" if v >= 1e4 else f"{v:.3g}"


def table(seen: dict, label: str) -> str:
    """Markdown: each figure's values per round for old and new, and new / old of the
    medians."""
    lines = [f"| figure | {label} (old) | working tree (new) | new / old |",
             "|---|---|---|---|"]
    for key, what, unit, higher in FIGURES:
        old = [f[key] for f in seen["old"]]
        new = [f[key] for f in seen["new"]]
        ratio = statistics.median(new) / statistics.median(old)
        better = "higher is better" if higher else "lower is better"
        lines.append(f"| {what} ({unit}, {better}) | {' / '.join(map(_fmt, old))} | "
                     f"{' / '.join(map(_fmt, new))} | {ratio:.2f} |")
    return "\n".join(lines)
