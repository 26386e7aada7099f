"""SynGrasp's internal-force basis on the power grasps: how many configurations get spurious
controllable directions, and what its Nelder-Mead makes of them.

    python benchmarks/syngrasp_basis.py [--nc 9 10] [--solve 200]

SynGrasp 2.2 forms ``G_K^R = K G^T inv(G K G^T)`` with an explicit inverse and takes the
range of P with the absolute tolerance ``eps * |P|_F * 1e6``; on ill-conditioned
configurations rounding noise then counts as extra columns of E (SynGrasp 2.2's own code).
For every configuration of the reference grasp (syngrasp convention, 3 synergies, unit
stiffness) this script compares that rank with the true one (``min(rank P, m - 6)``, SVD
with a relative tolerance of 1e-9), and runs SynGrasp's Nelder-Mead (y0 = 0.5,
TolX = TolFun = 1e-3, 5000 evaluations) with the noisy basis on up to ``--solve``
configurations with spurious directions. Writes ``results/syngrasp_basis.md``.
"""

from __future__ import annotations

import argparse
import itertools
import pathlib
import sys
import time

import numpy as np
import scipy.optimize as sopt

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))
import reference_impl as ref  # noqa: E402
from run import machine, write_report  # noqa: E402

import jaxgrasp  # noqa: E402
from jaxgrasp import hands  # noqa: E402

jaxgrasp.setup()

EPS = np.finfo(float).eps


def problem(g, states):
    """SynGrasp's E (explicit inverse, absolute tolerance), the true rank, the cost data."""
    nc = len(states)
    G = ref.grasp_matrix(g["points"], g["center"])
    cols, ks, info = ref.selection(g["normals"], g["stiffness"], states, "syngrasp")
    m = len(cols)
    if m < 6:
        return None
    B = np.zeros((3 * nc, m))
    for i, s, start in info:
        w = 3 if s == 1 else 1
        B[3 * i:3 * i + 3, start:start + w] = np.column_stack(cols[start:start + w])
    Gc, Jc, K = G @ B, B.T @ g["J"], np.diag(ks)
    if np.linalg.matrix_rank(K @ Gc.T) < 6:  # MATLAB rank: tolerance max(size) eps sigma_max
        return None
    GKR = K @ Gc.T @ np.linalg.inv(Gc @ K @ Gc.T)
    Pq = (np.eye(m) - GKR @ Gc) @ K @ Jc
    Uq = Jc.T @ Pq
    X = np.linalg.solve(Uq + g["Kq"], g["Kq"])
    Y = np.linalg.solve(g["S"].T @ Uq @ X @ g["S"] + g["Kz"], g["Kz"])
    P = Pq @ X @ g["S"] @ Y
    u, s, _ = np.linalg.svd(P, full_matrices=False)
    noisy = int(np.sum(s > EPS * np.linalg.norm(P) * 1e6))
    true = min(int(np.sum(s > 1e-9 * s[0])) if s[0] > 0 else 0, m - 6)
    return dict(E=u[:, :noisy], noisy=noisy, true=true, info=info, f0=np.zeros(m))


def nelder_mead(g, pb):
    def V(y):
        return ref.cost(pb["f0"] + pb["E"] @ y, pb["info"], g["normals"], "syngrasp", 0.8,
                        1.0, 30.0, 1e-3)
    r = sopt.minimize(V, np.full(pb["E"].shape[1], 0.5), method="Nelder-Mead",
                      options=dict(xatol=1e-3, fatol=1e-3, maxiter=50000, maxfev=5000))
    return 1.0 / r.fun


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--nc", type=int, nargs="+", default=[9, 10])
    ap.add_argument("--solve", type=int, default=200)
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    hand = hands.paradigmatic()
    lines = []
    t0 = time.perf_counter()
    for nc in args.nc:
        grasp = hand.grasp(hands.reference_contacts(nc))
        g = dict(points=np.asarray(grasp.points), normals=np.asarray(grasp.normals),
                 center=np.asarray(grasp.center), J=np.asarray(grasp.J),
                 S=np.asarray(grasp.S), stiffness=np.ones((nc, 3)), Kq=np.asarray(grasp.Kq),
                 Kz=np.asarray(grasp.Kz))
        feasible, spurious = 0, []
        for states in itertools.product((1, 2, 3), repeat=nc):
            pb = problem(g, states)
            if pb is None:
                continue
            feasible += 1
            if pb["noisy"] > pb["true"]:
                spurious.append((states, pb))
        rng = np.random.default_rng(0)
        pick = (rng.choice(len(spurious), args.solve, replace=False)
                if len(spurious) > args.solve else np.arange(len(spurious)))
        solved = sorted(((nelder_mead(g, spurious[i][1]), spurious[i][0],
                          spurious[i][1]["noisy"], spurious[i][1]["true"]) for i in pick),
                        reverse=True)
        ours = jaxgrasp.pgr(grasp, convention="syngrasp")
        lines += [f"## nc = {nc}", "",
                  f"- feasible configurations: {feasible}; with spurious directions "
                  f"(SynGrasp's rank > the true rank): {len(spurious)}",
                  f"- our exact PGR (syngrasp convention, converged): {float(ours.value):.4f} "
                  f"{''.join(map(str, ours.states.tolist()))}",
                  f"- SynGrasp's Nelder-Mead with its noisy basis on {len(pick)} of them; "
                  "the best five:", "",
                  "| states | SynGrasp rank | true rank | 'quality' with the noisy basis |",
                  "|---|---|---|---|",
                  *[f"| {''.join(map(str, s))} | {a} | {b} | {q:.4g} |"
                    for q, s, a, b in solved[:5]], ""]
    text = "\n".join([f"Machine: {machine()}", "", __doc__.split("\n\n", 2)[2].strip(), "",
                      *lines, f"({time.perf_counter() - t0:.0f} s)"])
    write_report(args.out, "syngrasp_basis.md", text)


if __name__ == "__main__":
    main()
