"""The ``jaxgrasp`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time

EXIT_OK, EXIT_USAGE, EXIT_UNCONVERGED = 0, 2, 3


def _demo(args) -> int:
    import numpy as np

    import jaxgrasp
    from jaxgrasp import hands

    hand = hands.paradigmatic()
    params = jaxgrasp.QualityParams(mu=args.mu, fmin=args.fmin, fmax=args.fmax, k=args.k)
    rows = []
    for nc in args.nc:
        grasp = hand.grasp(hands.reference_contacts(nc), synergies=args.synergies)
        entries = [("PCR", lambda: jaxgrasp.pcr(grasp, params, convention=args.convention))]
        for method in ("exact", "h1", "h2"):
            entries.append((
                f"PGR {method}" + (f" (h={args.h})" if method == "h2" else ""),
                lambda m=method: jaxgrasp.pgr(grasp, params, method=m, h=args.h,
                                              eta_deg=args.eta, convention=args.convention),
            ))
        for name, fn in entries:
            t0 = time.perf_counter()
            r = fn()
            r.value.block_until_ready()
            dt = time.perf_counter() - t0
            rows.append(dict(
                nc=nc, measure=name, value=float(r.value), states=np.asarray(r.states).tolist(),
                status=jaxgrasp.Status(int(r.status)).name, configurations=int(r.n_configurations),
                solved=int(r.n_solved), feasible=int(r.n_feasible), seconds=dt,
            ))
    if args.json:
        json.dump(rows, sys.stdout, indent=1)
        print()
    else:
        print(f"jaxgrasp {jaxgrasp.__version__}: paradigmatic hand, {args.synergies} synergies, "
              f"mu={args.mu}, fmin={args.fmin}, fmax={args.fmax}, k={args.k}, "
              f"convention={args.convention}")
        print(f"{'nc':>3}  {'measure':<14} {'value':>14}  {'best states':<20} {'status':<10} "
              f"{'configs':>8} {'solved':>8} {'feasible':>8} {'time [s]':>9}")
        for r in rows:
            st = "".join(str(s) for s in r["states"])
            print(f"{r['nc']:>3}  {r['measure']:<14} {r['value']:>14.6g}  {st:<20} "
                  f"{r['status']:<10} {r['configurations']:>8} {r['solved']:>8} "
                  f"{r['feasible']:>8} "
                  f"{r['seconds']:>9.2f}")
        print("states: 1 attached, 2 sliding, 3 detached; solved: the configurations the "
              "search had to solve (the others are infeasible by counting or bounded below "
              "the best); feasible: of those; time includes compilation")
    return EXIT_OK if all(r["status"] in ("CONVERGED", "INFEASIBLE") for r in rows) \
        else EXIT_UNCONVERGED


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxgrasp",
        description="Grasp robustness (PCR, PGR) of underactuated compliant hands. "
                    "Exit codes: 0 ok, 2 usage error, 3 a result did not converge.",
    )
    sub = parser.add_subparsers(dest="command")
    demo = sub.add_parser(
        "demo", help="PCR and PGR (exact, H1, H2) of the paradigmatic hand's reference grasps",
        description="PCR and PGR (exact, H1, H2) of the built-in paradigmatic hand's reference "
                    "grasps (Pozzi et al. 2017, Sec. IV).",
    )
    demo.add_argument("--nc", type=int, nargs="+", default=[3, 4, 5, 6],
                      help="reference grasps by number of contacts (3 4 5 6 8 9 10 12 15)")
    demo.add_argument("--convention", choices=("paper", "syngrasp"), default="paper")
    demo.add_argument("--synergies", type=int, default=3, help="number of Santello synergies")
    demo.add_argument("--h", type=int, default=3, help="attached contacts of H2")
    demo.add_argument("--eta", type=float, default=1.0, help="H1 margin, degrees")
    demo.add_argument("--mu", type=float, default=0.8)
    demo.add_argument("--fmin", type=float, default=1.0)
    demo.add_argument("--fmax", type=float, default=30.0)
    demo.add_argument("--k", type=float, default=1e-3, help="barrier margin")
    demo.add_argument("--json", action="store_true", help="print JSON instead of a table")
    demo.set_defaults(func=_demo)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        args = parser.parse_args(["demo"] + list(argv or sys.argv[1:]))
    try:
        return args.func(args)
    except ValueError as err:  # bad option values: a clear message, not a traceback
        print(f"jaxgrasp: error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
