"""jaxgrasp benchmark suite: PGR scaling with nc and PCR throughput with batch size.

Usage (from the repository root):

    python benchmarks/run.py            # the suite, nc = 3 ... 15 (about 20 min on 2 cores)
    python benchmarks/run.py --compare REV [--rounds 2]   # the latency figures of git
                                        # revision REV and of the working tree side by side
    python benchmarks/run.py --quick    # a smoke run at tiny sizes (not measurements: it
                                        # reads the compilation cache)
    python benchmarks/run.py --nc 12 15 --only pgr_scaling --out /tmp/bench   # a part

Writes benchmarks/results/{pgr_scaling,pcr_throughput}.{md,csv,png}, ideas.{md,csv} (the
exact search with bound pruning and device sharding switched off and on), db_scoring.{md,csv}
(``jaxgrasp score`` on example databases, see benchmarks/db_scoring.py; ``--baseline REF``
scores them with git revision REF side by side) and machine.md.
Times exclude compilation (reported separately: first call minus the median of the runs);
each time is the median of --repeats runs. The SciPy baseline is SynGrasp's algorithm
(per-configuration Nelder-Mead, TolX = TolFun = 1e-3, y0 = 0.5) on the same model, timed on
a sample of --scipy-sample random configurations (the median of --repeats timings) side by
side and extrapolated per configuration.

``--compare REV`` runs nothing of the above: it unpacks revision REV into a temporary folder
(nothing is written into the repository) and times, in separate processes alternating old
and new for ``--rounds`` rounds, batched PCR nc = 15 (20,000 grasps), H2 nc = 15 one grasp
and exact nc = 12 (syngrasp convention) with the compilation cache off, ``jaxgrasp demo``
first and second run with a fresh cache, and ``jaxgrasp score`` of a 200-grasp example
database; it prints a markdown table of old, new and new / old (medians; see
benchmarks/compare.py). Run it before a change that may affect speed is submitted, on an
otherwise idle machine (two rounds took 17 and 25 minutes on 2 cores with other jobs running).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the independent NumPy/SciPy reference
sys.path.insert(0, str(HERE))  # the sibling scripts (db_scoring)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgrasp  # noqa: E402
from jaxgrasp import hands  # noqa: E402
# the results helpers every script shares (syngrasp_basis.py imports them from here)
from _report import machine, new_results_folder, write, write_report  # noqa: E402,F401

# the environment as the user gave it, for the processes of --compare (setup adds XLA_FLAGS)
_USER_ENV = dict(os.environ)
jaxgrasp.setup()


def peak_rss_gb() -> float:
    try:
        import resource
    except ImportError:  # not POSIX
        return float("nan")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # Linux: kB


def timed(fn, repeats):
    t0 = time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs)
    return out, med, max(first - med, 0.0)


def scipy_per_config(grasp, n_sample, seed=0, repeats=1):
    """SciPy seconds per configuration (median of ``repeats`` timings of the same
    ``n_sample`` random configurations) and its largest relative difference from ours."""
    import reference_impl as ref
    from conftest import as_numpy

    gn = as_numpy(grasp)
    rng = np.random.default_rng(seed)
    configs = rng.integers(1, 4, size=(n_sample, grasp.nc))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        vals = [ref.syngrasp_nelder_mead(gn, st) for st in configs]
        times.append((time.perf_counter() - t0) / n_sample)
    dt = statistics.median(times)
    ours = jaxgrasp.configuration_quality(
        grasp.broadcast(n_sample),
        configs, convention="syngrasp")
    ours = np.asarray(ours.value)
    vals = np.asarray(vals)
    big = vals > 1e-6
    rel = np.max(np.abs(ours[big] - vals[big]) / vals[big]) if big.any() else 0.0
    return dt, float(rel)


def pgr_scaling(ncs, repeats, scipy_sample, out):
    hand = hands.paradigmatic()
    rows = []
    for nc in ncs:
        g = hand.grasp(hands.reference_contacts(nc))
        row = dict(nc=nc, configurations=3**nc)
        for method in jaxgrasp.quality.METHODS:
            reps = repeats if (method != "exact" or nc <= 12) else 1
            r, t, tc = timed(lambda m=method: jaxgrasp.pgr(g, method=m, convention="syngrasp"),
                             reps)
            row[f"{method}_s"] = t
            row[f"{method}_compile_s"] = tc
            row[f"{method}_value"] = float(r.value)
            row[f"{method}_status"] = jaxgrasp.Status(int(r.status)).name
            if method == "exact":
                row["exact_solved"] = int(r.n_solved)
        row["exact_us_per_config"] = row["exact_s"] / 3**nc * 1e6
        row["peak_rss_gb"] = peak_rss_gb()  # of the process so far
        if scipy_sample:
            dt, rel = scipy_per_config(g, scipy_sample, repeats=repeats)
            row["scipy_s_per_config"] = dt
            row["scipy_exact_extrapolated_s"] = dt * 3**nc
            row["speedup_per_config"] = dt / (row["exact_s"] / 3**nc)
            row["scipy_max_rel_diff"] = rel
        rows.append(row)
        print(row, flush=True)
    write(rows, out / "pgr_scaling")
    plot_scaling(rows, out / "pgr_scaling.png")
    return rows


def ideas(nc, repeats, out):
    """Exact PGR with the search's ideas switched off and on, side by side in one run."""
    g = hands.paradigmatic().grasp(hands.reference_contacts(nc))
    n_dev = len(jax.local_devices())
    rows = []
    for devices in sorted({1, n_dev}):
        for prune in (False, True):
            r, t, tc = timed(lambda: jaxgrasp.pgr(g, convention="syngrasp", prune=prune,
                                                  devices=devices), repeats)
            rows.append(dict(nc=nc, devices=devices, prune=prune, seconds=t, compile_s=tc,
                             solved=int(r.n_solved), value=float(r.value),
                             states="".join(map(str, r.states.tolist())),
                             status=jaxgrasp.Status(int(r.status)).name))
            print(rows[-1], flush=True)
    base = rows[0]["seconds"]
    for row in rows:
        row["speedup"] = base / row["seconds"]
    write(rows, out / "ideas")
    return rows


def pcr_throughput(nc, sizes, repeats, out):
    hand = hands.paradigmatic()
    g = hand.grasp(hands.reference_contacts(nc))
    rows = []
    for n in sizes:
        gb = g.broadcast(n)
        scale = 1.0 + 0.01 * jnp.sin(jnp.arange(n, dtype=jnp.float64))
        gb = gb.replace(J=gb.J * scale[:, None, None])  # distinct problems
        r, t, tc = timed(lambda: jaxgrasp.pcr(gb), repeats)
        conv = float(np.mean(np.asarray(r.status) == 0))
        rows.append(dict(nc=nc, batch=n, seconds=t, grasps_per_s=n / t, compile_s=tc,
                         converged_fraction=conv))
        print(rows[-1], flush=True)
    write(rows, out / "pcr_throughput")
    plot_throughput(rows, out / "pcr_throughput.png")
    return rows


def plot_scaling(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    nc = [r["nc"] for r in rows]
    for m in jaxgrasp.quality.METHODS:
        ax.semilogy(nc, [r[f"{m}_s"] for r in rows], "o-", label=f"jaxgrasp {m}")
    if "scipy_exact_extrapolated_s" in rows[0]:
        ax.semilogy(nc, [r["scipy_exact_extrapolated_s"] for r in rows], "k--",
                    label="SciPy Nelder-Mead, exact (per config x 3^nc)")
    ax.set_xlabel("number of contacts nc")
    ax.set_ylabel("time [s] (after compilation)")
    ax.set_title("PGR computation time (cf. Pozzi et al. 2017, Fig. 5)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_throughput(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog([r["batch"] for r in rows], [r["grasps_per_s"] for r in rows], "o-")
    ax.set_xlabel("batch size (grasps)")
    ax.set_ylabel("PCR grasps / s")
    ax.set_title(f"Batched PCR throughput, nc = {rows[0]['nc']}")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run at tiny sizes")
    ap.add_argument("--nc", type=int, nargs="+", help="contact counts for pgr_scaling")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scipy-sample", type=int, default=200)
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help="results folder (default: a new folder bench-<date>-<time> in the "
                         "working directory; the committed results are benchmarks/results, "
                         "written only when named here)")
    ap.add_argument("--only", nargs="+",
                    choices=("pgr_scaling", "ideas", "pcr_throughput", "db_scoring"),
                    help="run only these parts of the suite")
    ap.add_argument("--baseline", default=None,
                    help="db_scoring: also score with the package of this git revision, side "
                         "by side")
    ap.add_argument("--compare", metavar="REV", default=None,
                    help="instead of the suite: the latency figures of git revision REV and "
                         "of the working tree side by side (benchmarks/compare.py)")
    ap.add_argument("--rounds", type=int, default=2,
                    help="--compare: rounds, old and new alternating (default 2)")
    args = ap.parse_args(argv)
    if args.compare is not None:
        import compare

        text = compare.compare(args.compare, args.rounds, base_env=_USER_ENV)
        if args.out is not None:
            write_report(args.out, "compare.md", f"Machine: {machine()}\n\n{text}")
        else:
            print(text)
        return
    args.out = new_results_folder(args.out)
    if args.quick:
        ncs, sizes, args.repeats, args.scipy_sample = args.nc or [3, 4], [1, 16], 1, 3
        jaxgrasp.enable_compilation_cache()  # a smoke run: its compile times mean nothing
    else:
        ncs, sizes = args.nc or [3, 4, 5, 6, 8, 9, 10, 12, 15], [1, 10, 100, 1000, 10000, 100000]
    (args.out / "machine.md").write_text(f"Machine: {machine()}\n")
    parts = args.only or ("pgr_scaling", "ideas", "pcr_throughput", "db_scoring")
    if "pgr_scaling" in parts:
        pgr_scaling(ncs, args.repeats, args.scipy_sample, args.out)
    if "ideas" in parts:
        ideas(3 if args.quick else 12, args.repeats, args.out)
    if "pcr_throughput" in parts:
        pcr_throughput(15 if not args.quick else 3, sizes, args.repeats, args.out)
    if "db_scoring" in parts:
        import db_scoring

        n = 600 if args.quick else 20000
        rows, _ = db_scoring.run(args.out, n, min(n, 2000), args.baseline, args.quick)
        write(rows, args.out / "db_scoring")


if __name__ == "__main__":
    main()
