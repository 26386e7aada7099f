"""Convergence report: Newton steps, decrements, gradient norms and statuses of PCR and PGR
on the paradigmatic reference grasps and on random grasps.

    python benchmarks/convergence.py [--random 1000] [--pgr 256] [--out benchmarks/results]

Random grasps of nc = 3, 4, 6 and 8 contacts (``--random`` of each for PCR, ``--pgr`` of
each for the PGR methods), the unconverged candidates of the reference grasps' exact PGR
found by solving every configuration and listed with their states, status, value and
relative decrement. Writes ``convergence.md`` (and prints it).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxgrasp
from jaxgrasp import Status, hands

jaxgrasp.setup()

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _report import machine, write_report  # noqa: E402


def random_grasps(n, nc=4, nq=8, nz=3, seed=0):
    """Random ball grasps (as tests/test_properties.py): contacts on a sphere of radius 30,
    inward normals, random J (scale 30) and S, a small external wrench."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, nc, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = rng.normal(size=(n, 3))
    w = np.concatenate([rng.normal(size=(n, 3)), 10 * rng.normal(size=(n, 3))], 1) * 0.5
    return jaxgrasp.make_grasp(c[:, None] + 30 * d, -d, rng.normal(size=(n, 3 * nc, nq)) * 30,
                               rng.normal(size=(n, nq, nz)), center=c, w=w)


def summarise(name, r):
    st = np.asarray(r.status).ravel()
    steps = np.asarray(r.n_steps).ravel()
    dec = np.asarray(r.decrement).ravel()
    gn = np.asarray(r.grad_norm).ravel()
    conv = st == Status.CONVERGED
    counts = ", ".join(f"{Status(int(s)).name} {int(np.sum(st == s))}" for s in np.unique(st))
    q = lambda x: ("-" if not x.size else  # noqa: E731
                   " / ".join(f"{v:.3g}" for v in np.quantile(x, [0.5, 0.99, 1.0])))
    unconv = np.asarray(r.n_unconverged).ravel()
    return (f"| {name} | {st.size} | {counts} | {q(steps[conv])} | {q(dec[conv])} | "
            f"{q(gn[conv])} | {int(unconv.sum())} |")


def _unconverged(g, conv, nc, best):
    """Rows for every feasible configuration of ``g`` whose solve does not converge."""
    table = jaxgrasp.all_configurations(nc)
    gb = g.broadcast(len(table))
    r = jaxgrasp.configuration_quality(gb, table, convention=conv)
    st = np.asarray(r.status)
    return [f"| reference nc={nc} ({conv}) | {''.join(map(str, table[i]))} | "
            f"{Status(int(st[i])).name} | {int(r.n_steps[i])} | {float(r.value[i]):.3g} | "
            f"{float(r.decrement[i]):.2g} | {best:.4g} |"
            for i in np.where((st != Status.CONVERGED) & (st != Status.INFEASIBLE))[0]]


def _histogram(hist, r):
    """Add the Newton steps of the converged results of ``r`` to ``hist`` (bins of 5)."""
    st = np.asarray(r.status).ravel()
    for s in np.asarray(r.n_steps).ravel()[st == Status.CONVERGED]:
        b = f"{5 * (int(s) // 5)}-{5 * (int(s) // 5) + 4}"
        hist[b] = hist.get(b, 0) + 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--random", type=int, default=1000)
    ap.add_argument("--pgr", type=int, default=256)
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    rows, unconv = [], []
    t0 = time.perf_counter()
    hand = hands.paradigmatic()
    for nc in (3, 4, 5, 6, 8, 9, 10):
        g = hand.grasp(hands.reference_contacts(nc))
        for conv in ("paper", "syngrasp"):
            rows.append(summarise(f"reference nc={nc} PCR ({conv})", jaxgrasp.pcr(g, convention=conv)))
            r = jaxgrasp.pgr(g, convention=conv)
            rows.append(summarise(f"reference nc={nc} PGR exact ({conv})", r))
            if int(r.n_unconverged):
                unconv += _unconverged(g, conv, nc, float(r.value))
        jax.clear_caches()  # a long run compiles many programs: free the old ones
    hist = {}
    for nc in (3, 4, 6, 8):
        gs = random_grasps(args.random, nc=nc, seed=nc)
        r = jaxgrasp.pcr(gs)
        rows.append(summarise(f"random nc={nc} PCR", r))
        _histogram(hist, r)
        gp = jax.tree_util.tree_map(lambda x: x[:args.pgr], gs)
        # every method; the exact search (3^nc) only up to nc = 6
        for m in (m for m in jaxgrasp.quality.METHODS if nc <= 6 or m != "exact"):
            res = [jaxgrasp.pgr(jax.tree_util.tree_map(lambda x: x[i:i + 64], gp), method=m)
                   for i in range(0, args.pgr, 64)]
            r = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *res)
            rows.append(summarise(f"random nc={nc} PGR {m}", r))
            _histogram(hist, r)
        jax.clear_caches()
    steps = sorted(hist, key=lambda b: int(b.split('-')[0]))
    text = "\n".join([
        f"Machine: {machine()}", "",
        "Statuses of the returned optimum; steps, relative decrement (delta^2 / 2V) and "
        "|grad V| of the converged ones as median / 99th percentile / max; unconverged "
        "candidates: PGR candidates (all configurations searched) whose solve did not "
        "converge, summed.", "",
        "| problem | grasps | statuses | Newton steps | decrement | grad norm | "
        "unconverged candidates |",
        "|---|---|---|---|---|---|---|", *rows, "",
        "Unconverged candidates of the reference searches (every configuration solved). "
        "A PGR stays CONVERGED only when each such candidate's upper estimate "
        "value / (1 - 10 decrement) is below the best value found; otherwise its status "
        "is UNCONVERGED_CANDIDATES.", "", "| grasp | states | status | steps | value | decrement | best PGR |",
        "|---|---|---|---|---|---|---|", *unconv, "",
        "Newton steps of the converged optima of all the random problems above:", "",
        "| steps | " + " | ".join(str(k) for k in steps) + " |",
        "|---|" + "---|" * len(steps),
        "| problems | " + " | ".join(str(hist[k]) for k in steps) + " |", "",
        f"({time.perf_counter() - t0:.0f} s, compilation included)"])
    write_report(args.out, "convergence.md", text)


if __name__ == "__main__":
    main()
