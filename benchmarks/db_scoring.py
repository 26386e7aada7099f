"""Database scoring as users run it: ``jaxgrasp score`` on example databases, every method.

Two databases of the paradigmatic hand (``jaxgrasp example-db``): random grasps of 3 ... 6
contacts and power grasps of 9 ... 15 contacts. Each (database, method) is scored by the
``jaxgrasp score`` command in a fresh process; the throughput is the summary's
``steady_grasps_per_s``: the rows of the chunks after the first (which compiles the program)
over those chunks' own seconds, empty with the summary's reason (``steady_note``) where
fewer than three chunks ran. With
``--baseline REF`` the same commands run side by side in the same run with the package of
git revision REF (a temporary worktree), on a smaller database of the same layout (the old
exact search is slow). The configurations solved per second (the results' ``n_solved``
over the steady time) are set beside those of the exact search of the 12-contact reference
grasp, measured in the same run. ``--quick`` is a smoke run (tiny databases of the smallest
contact count, the 3-contact grasp, the compilation cache in use): its numbers are not
measurements.

Usage (from the repository root):

    python benchmarks/db_scoring.py --out /tmp/bench [--baseline REF] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))  # the results helpers (_report), also when imported

from _report import new_results_folder, write  # noqa: E402

DATABASES = {"random": (3, 6), "power": (9, 15)}
# --quick (a smoke run): the smallest contact count of each database, and the programs
# read from and written to the compilation cache, so its times with compilation mean nothing
QUICK_DATABASES = {"random": (3, 3), "power": (9, 9)}
METHODS = {"random": ("pcr", "h2", "h1", "exact"), "power": ("pcr", "h2", "h1")}


def _env(package_root, quick=False):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(package_root)
    if not quick:
        env["JAXGRASP_CACHE_DIR"] = "off"  # compile in every run: times are after compilation
    return env


def make_db(package_root, path, n, nc_range, seed=0):
    subprocess.run([sys.executable, "-m", "jaxgrasp", "example-db", str(path), "--n", str(n),
                    "--nc-min", str(nc_range[0]), "--nc-max", str(nc_range[1]),
                    "--seed", str(seed)], check=True, env=_env(package_root),
                   capture_output=True, cwd=pathlib.Path(path).parent)


def score(package_root, db, out, method, timeout, quick=False):
    """One ``jaxgrasp score`` run: its summary, the wall time and the configurations solved."""
    cmd = [sys.executable, "-m", "jaxgrasp", "score", str(db), "--out", str(out),
           "--method", method, "--quiet", "--overwrite"]
    t0 = time.perf_counter()
    # cwd outside both trees: ``python -m`` puts the working directory first on sys.path
    proc = subprocess.run(cmd, env=_env(package_root, quick), capture_output=True, text=True,
                          timeout=timeout, cwd=pathlib.Path(out).parent)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    line = [s for s in (proc.stdout + proc.stderr).splitlines() if s.startswith("{")][-1]
    summary = json.loads(line)
    import h5py
    import numpy as np

    with h5py.File(out, "r") as f:
        solved = int(np.sum(f["n_solved"][()]))
    return summary, wall, solved


def exact_configs_per_s(nc=12, repeats=3):
    """Configurations solved per second by the exact search of the nc-contact reference grasp
    (with the median time of ``repeats`` runs after the first)."""
    import jax
    import jaxgrasp
    from jaxgrasp import hands

    jaxgrasp.setup()
    g = hands.paradigmatic().grasp(hands.reference_contacts(nc))
    r = jaxgrasp.pgr(g, convention="syngrasp")
    jax.block_until_ready(r)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(jaxgrasp.pgr(g, convention="syngrasp"))
        times.append(time.perf_counter() - t0)
    return int(r.n_solved) / statistics.median(times), statistics.median(times)


def run(out, n, n_baseline, baseline, quick, timeout=1800):
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jaxgrasp-db-bench-"))
    trees = {"this": ROOT}
    if baseline:
        wt = tmp / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt),
                        baseline], check=True, capture_output=True)
        trees["baseline"] = wt
    rows = []
    try:
        for name, nc_range in (QUICK_DATABASES if quick else DATABASES).items():
            size = {"this": n, "baseline": n_baseline}
            if name == "power":
                size = {k: max(v // 10, 64) for k, v in size.items()}
            dbs = {}
            for sz in sorted(set(size[k] for k in trees)):
                dbs[sz] = tmp / f"{name}-{sz}.h5"
                make_db(ROOT, dbs[sz], sz, nc_range)
            for method in METHODS[name]:
                for tree, root in trees.items():
                    db = dbs[size[tree]]
                    summary, wall, solved = score(root, db, tmp / "res.h5", method, timeout,
                                                  quick)
                    # None (strict JSON) when too few chunks give no steady rate
                    steady = summary["steady_grasps_per_s"]
                    steady = float("nan") if steady is None else steady
                    row = dict(database=f"{name} nc {nc_range[0]}-{nc_range[1]}", method=method,
                               code=tree if tree == "this" else f"baseline {baseline}",
                               grasps=summary["grasps"],
                               steady_grasps_per_s=steady,
                               grasps_per_s_with_compile=summary["grasps_per_s"],
                               wall_s=wall, solved=solved,
                               # solved per grasp at the steady rate
                               solved_per_s=solved / summary["grasps"]
                               * steady,
                               status=json.dumps(summary["status"]),
                               steady_note=summary.get("steady_grasps_per_s_missing", ""))
                    rows.append(row)
                    print(row, flush=True)
        ref_nc = 3 if quick else 12
        cps, t_ref = exact_configs_per_s(ref_nc, 1 if quick else 3)
    finally:
        if baseline:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(trees["baseline"])], capture_output=True)
    for row in rows:
        row[f"nc{ref_nc}_exact_solved_per_s"] = cps
    return rows, t_ref


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help="results folder (default: a new bench-<date>-<time> folder)")
    ap.add_argument("--n", type=int, default=20000, help="grasps of the random database")
    ap.add_argument("--n-baseline", type=int, default=2000,
                    help="grasps of the database the baseline scores")
    ap.add_argument("--baseline", default=None, help="git revision to compare with")
    ap.add_argument("--quick", action="store_true", help="tiny databases")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.n_baseline = 600, 600
    args.out = new_results_folder(args.out)
    rows, _ = run(args.out, args.n, args.n_baseline, args.baseline, args.quick)
    write(rows, args.out / "db_scoring")


if __name__ == "__main__":
    main()
