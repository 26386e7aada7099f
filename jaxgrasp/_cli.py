"""The ``jaxgrasp`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time

EXIT_OK, EXIT_USAGE, EXIT_UNCONVERGED, EXIT_INTERRUPTED = 0, 2, 3, 130
COMMANDS = ("demo", "score", "merge", "example-db", "plot", "bench", "cache")

def _demo(args) -> int:
    import concurrent.futures
    import contextlib
    import functools
    import math
    import threading

    import jax
    import numpy as np

    import jaxgrasp
    from jaxgrasp import db, hands, scoring
    from jaxgrasp._cache import count_compilations, stored_program

    ncs = list(dict.fromkeys(args.nc))
    _check_demo_options(args, ncs)
    # Up to nc = 6 the searches compile for seconds and run for milliseconds: without XLA's
    # optimisations the exact search of nc 3..6 compiles 2-3x faster (2-core machine)
    # and runs in 0.4 s instead of 0.05 s. Their candidates (<= 729) fill less than one
    # chunk, so a second device gains nothing; on one device H1 also reuses the exact
    # search's compiled program (on two, H1's free-contact mask arrives sharded and the
    # search compiles again). Larger grasps get the library's defaults.
    quick = max(ncs) <= 6
    if quick:
        jax.config.update("jax_disable_most_optimizations", True)
    devices = 1 if quick else None
    cached = bool(jax.config.jax_compilation_cache_dir) and jax.config.jax_enable_compilation_cache
    span = (f"nc {ncs[0]}" if len(ncs) == 1 else
            f"nc {ncs[0]}..{ncs[-1]}" if ncs == list(range(ncs[0], ncs[-1] + 1)) else
            "nc " + ",".join(map(str, ncs)))

    def start(what):
        # stderr, so that stdout stays the table or the JSON
        print(f"{what} for {span} "
              + ("(compiled on the first run only)" if cached else "(compiling)") + " ...",
              end="", file=sys.stderr, flush=True)

    def timed(fn):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        return out, time.perf_counter() - t0

    hand = hands.paradigmatic()

    # one program for all the grasps (the kinematics' many small operations would each
    # compile on their own outside jit), stored whole like the measures' programs; q is
    # traced, and hand.q0 lies within the limits
    @functools.partial(jax.jit, static_argnames=("ncs", "synergies"))
    def build(hand, q, ncs, synergies):
        return [hand.grasp(hands.reference_contacts(nc), q=q, synergies=synergies)
                for nc in ncs]

    stack = contextlib.ExitStack()
    counted = stack.enter_context(count_compilations())  # every thread's, to the table's end
    start("reference grasps")
    grasps, dt = timed(lambda: stored_program(build, (hand, hand.q0), ncs=tuple(ncs),
                                              synergies=args.synergies))
    print(f" {dt:.1f} s", file=sys.stderr, flush=True)
    # padded to the largest nc as a database is: the padded contacts are detached in every
    # configuration and counted nowhere, so each grasp gets the result of its unpadded self
    padded = db.GraspDB(arrays=db.from_grasps(grasps), attrs={})
    grasp, mask = padded.grasps(), padded.mask
    params = jaxgrasp.QualityParams(mu=args.mu, fmin=args.fmin, fmax=args.fmax, k=args.k)
    common = dict(convention=args.convention, devices=devices, contact_mask=mask)
    methods = [("PCR", lambda: jaxgrasp.pcr(grasp, params, **common))]
    for method in ("exact", "h1", "h2"):
        methods.append((
            f"PGR {method}" + (f" (h={args.h})" if method == "h2" else ""),
            lambda m=method: jaxgrasp.pgr(grasp, params, method=m, h=args.h,
                                          eta_deg=args.eta, **common),
        ))

    if not args.json:
        print(f"jaxgrasp {jaxgrasp.__version__}: paradigmatic hand, {args.synergies} synergies, "
              f"mu={args.mu}, fmin={args.fmin}, fmax={args.fmax}, k={args.k}, "
              f"convention={args.convention}")
        print(f"{'nc':>3}  {'measure':<14} {'value':>14}  {'best states':<20} {'status':<10} "
              f"{'configs':>8} {'solved':>8} {'feasible':>8} {'time [s]':>9}", flush=True)
    # On one device, H2's search (which shares no program with the others) is traced and
    # compiled on a second thread (XLA compiles a program on one core) while PCR, exact and
    # H1 (which reuses the programs of both) run in turn on the first; the rows are still
    # printed in order. Programs that span several devices run one at a time.
    futures = {name: concurrent.futures.Future() for name, _ in methods}

    def run_in_turn(names):
        for name in names:
            try:
                futures[name].set_result(timed(dict(methods)[name]))
            except BaseException as err:  # noqa: BLE001 - raised again by the main thread
                futures[name].set_exception(err)

    names = [name for name, _ in methods]
    for group in (names[:-1], names[-1:]) if quick else (names,):
        # daemon threads: Ctrl-C ends the command without waiting for a compilation
        threading.Thread(target=run_in_turn, args=(group,), daemon=True).start()
    rows, results = [], {}
    for name, _ in methods:
        start(name)
        r, dt = futures[name].result()
        results[name] = r
        print(f" {dt:.1f} s", file=sys.stderr, flush=True)
        value, states, status = (np.asarray(x) for x in (r.value, r.states, r.status))
        counts = {k: np.asarray(getattr(r, f)) for k, f in (
            ("configurations", "n_configurations"), ("solved", "n_solved"),
            ("feasible", "n_feasible"))}
        # None (null, an empty cell) where the status says the engine's values are stand-ins
        known, with_counts = scoring.has_states(status), scoring.has_counts(status)
        batch = []
        for i, nc in enumerate(ncs):
            v = float(value[i])
            batch.append(dict(
                nc=nc, measure=name, value=v if math.isfinite(v) else None,
                # the real contacts come first
                states=states[i, :nc].tolist() if known[i] else None,
                status=jaxgrasp.Status(int(status[i])).name,
                **{k: int(c[i]) if with_counts[i] else None for k, c in counts.items()},
                seconds=dt,
            ))
        rows += batch
        if not args.json:
            for j, row in enumerate(batch):
                st = "".join(str(s) for s in row["states"] or ())
                v = "nan" if row["value"] is None else f"{row['value']:.6g}"
                t = f"{dt:>9.2f}" if j == 0 else ""
                c, so, fe = ("" if row[k] is None else row[k]
                             for k in ("configurations", "solved", "feasible"))
                print(f"{row['nc']:>3}  {row['measure']:<14} {v:>14}  {st:<20} "
                      f"{row['status']:<10} {c:>8} {so:>8} {fe:>8} {t}".rstrip(), flush=True)
    stack.close()
    n = counted.compiled
    print(f"programs: {n} compiled" + (f", {counted.loaded} read from the compilation cache"
                                       if counted.loaded else ""),
          file=sys.stderr, flush=True)
    if args.figure:
        from jaxgrasp import plot

        plot.demo_figure(rows, args.figure, convention=args.convention)
    if args.json:
        json.dump(rows, sys.stdout, indent=1, allow_nan=False)
        print()
    else:
        # the command that realises the exact PGR's forces of the largest grasp
        sq = jaxgrasp.squeeze(grasp, results["PGR exact"], params,
                              convention=args.convention, contact_mask=mask)
        last = len(ncs) - 1
        dz = np.asarray(sq.dz[last])
        print(f"squeeze (nc {ncs[last]}, PGR exact): dz = ["
              + " ".join(f"{x:.4g}" for x in dz) + "] (synergy units), residual "
              f"{float(sq.residual[last]):.1e}, {jaxgrasp.Status(int(sq.status[last])).name}"
              if np.all(np.isfinite(dz)) else
              f"squeeze (nc {ncs[last]}, PGR exact): none "
              f"({jaxgrasp.Status(int(sq.status[last])).name})")
        print("states: 1 attached, 2 sliding, 3 detached (none for an INFEASIBLE, "
              "NONFINITE or INVALID result); solved: the configurations the search had to "
              "solve (the others are infeasible by counting or bounded below the best); "
              "feasible: of those (no counts for NONFINITE or INVALID); time: one call for all "
              "nc of a method, compilation included (H2's call runs beside the others)")
        if args.figure:
            print(f"figure: {args.figure}")
    return EXIT_OK if all(r["status"] in ("CONVERGED", "INFEASIBLE") for r in rows) \
        else EXIT_UNCONVERGED


def _check_demo_options(args, ncs) -> None:
    """The demo's options, before anything compiles: the library's own checks (main() puts
    their argument names in option names)."""
    from jaxgrasp import hands
    from jaxgrasp._checks import check_eta, check_h
    from jaxgrasp._params import check_param_rules
    from jaxgrasp.hands._paradigmatic import N_SYNERGIES
    from jaxgrasp.hands._serial import check_synergy_count

    for nc in ncs:
        hands.reference_contacts(nc)  # an unknown nc
    check_h(args.h, min(ncs))  # H2 of every --nc
    check_eta(args.eta)
    check_synergy_count(args.synergies, N_SYNERGIES)  # the hand is not built: it compiles
    check_param_rules({k: getattr(args, k) for k in PARAMS})


def _score(args) -> int:
    import os

    from jaxgrasp import _distributed, scoring

    # what needs neither the database nor the devices, before a distributed launch; the
    # library checks the rest before it writes anything
    scoring.check_output(args.out, args.method, args.chunk, resume=args.resume,
                         overwrite=args.overwrite)
    launch = _distributed.launch_options(args.distributed, args.coordinator,
                                         args.num_processes, args.process_id)
    params = {k: getattr(args, k) for k in PARAMS}
    if args.format == "db" and os.path.isdir(args.db):
        raise ValueError(f"DB: {args.db} is a folder, not a database file; for a dataset "
                         "folder pass --format dexgraspbench or --format dexgraspnet")
    if args.format != "db":
        args.db = _dataset_db(args)
    options = dict(method=args.method, h=args.h, convention=args.convention, chunk=args.chunk,
                   resume=args.resume, overwrite=args.overwrite, params=params,
                   devices=args.devices, lam=args.lam, progress=not args.quiet)
    if args.resume and not launch.distributed and not (
            os.path.exists(args.out) or scoring.checkpoint_path(args.out).exists()):
        print(f"jaxgrasp: --resume: no earlier output {args.out}; starting a fresh run",
              file=sys.stderr)
    try:
        if not launch.distributed:
            summary = scoring.score(args.db, args.out, **options)
        else:
            _distributed.initialize(launch)
            try:
                summary = scoring.score_distributed(args.db, args.out, **options)
            finally:
                _distributed.shutdown()
    except scoring.ScoreInterrupted as stop:
        s = stop.summary
        of = "" if str(stop.out) == str(args.out) else f" (for {args.out})"
        print(f"jaxgrasp: interrupted: {s['scored_rows']} of {s['grasps']} grasps are "
              f"committed to {stop.out}{of}; to score the rest, run the same command with "
              "--resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    # strict JSON (no NaN); stdout, or stderr with --quiet
    print(json.dumps(summary, allow_nan=False), file=sys.stderr if args.quiet else sys.stdout)
    # process 0 of several answers for the merged output, the others for their parts
    bad = {k: v for k, v in summary.get("merged", summary).get("status", {}).items()
           if k not in ("CONVERGED", "INFEASIBLE")}
    return EXIT_UNCONVERGED if bad else EXIT_OK


def _dataset_db(args) -> str:
    """The jaxgrasp database of a dataset folder (``--format``), ``OUT.grasps.h5``: written
    (atomically) unless a resumed run finds it; rows keep the dataset's order."""
    import pathlib

    if not (args.margin >= 0 and args.margin < 0.1):
        raise ValueError(f"margin: expected a distance in [0, 0.1) m, got {args.margin}")
    path = pathlib.Path(str(args.out) + ".grasps.h5")
    if args.resume and path.exists():
        print(f"jaxgrasp: --resume: scoring the grasps of {path}", file=sys.stderr)
        return str(path)
    try:
        from jaxgrasp import datasets
        from jaxgrasp.mujoco import _datasets
    except ImportError as err:
        raise ValueError(f"format: {args.format} needs the mujoco extra ({err})") from None
    from jaxgrasp import db

    try:
        grasps = datasets.read(args.db, format=args.format)
    except (ValueError, FileNotFoundError) as err:
        # the readers name their argument "root": on the command line it is DB
        text = str(err).removeprefix("root: ")
        raise ValueError(f"DB (--format {args.format}): {text}") from None
    arrays, reasons = _datasets.dataset_grasps(grasps, margin=args.margin,
                                               progress=not args.quiet)
    bad = [e for e in grasps.error if e]
    empty = sum(1 for e, r in zip(grasps.error, reasons) if r and not e)
    print(f"jaxgrasp: {len(grasps)} grasp files in {args.db}: {len(bad)} unreadable, {empty} "
          "without contacts (both scored INFEASIBLE: quality 0)"
          + (f"; the first unreadable: {bad[0]}" if bad else ""), file=sys.stderr)
    db.write(path, arrays, source=f"{args.format}:{pathlib.Path(args.db).resolve()}",
             hand=str(grasps.hand_xml), units="m, N, N m/rad")
    return str(path)


def _merge(args) -> int:
    from jaxgrasp import scoring

    summary = scoring.merge(args.out, overwrite=args.overwrite, keep_parts=args.keep_parts)
    print(json.dumps(summary, allow_nan=False))
    bad = {k: v for k, v in summary["status"].items() if k not in ("CONVERGED", "INFEASIBLE")}
    return EXIT_UNCONVERGED if bad else EXIT_OK


def _example_db(args) -> int:
    from jaxgrasp import db

    path = db.example_db(args.out, n=args.n, nc_range=(args.nc_min, args.nc_max),
                         synergies=args.synergies, seed=args.seed)
    print(f"wrote {args.n} grasps ({args.nc_min}..{args.nc_max} contacts) to {path}")
    return EXIT_OK


def _plot(args) -> int:
    from jaxgrasp import plot

    path = plot.results_figure(args.results, args.out, labels=args.labels)
    print(f"wrote {path}")
    return EXIT_OK


def _cache_command(args) -> int:
    """``jaxgrasp cache info`` / ``jaxgrasp cache clear`` (the logic is in ``_cache``)."""
    from jaxgrasp import _cache

    if args.cache_action == "clear":
        print(_cache.describe_cleared(_cache.clear_cache()))
    else:
        print(_cache.describe_info(_cache.cache_info()))
    return EXIT_OK


def _bench(argv) -> int:
    """``jaxgrasp bench ARGS``: benchmarks/run.py of the source tree with ARGS (its own
    ``--help``, ``--quick``, ...)."""
    import pathlib
    import runpy

    script = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "run.py"
    if not script.exists():
        raise ValueError("bench: the benchmark suite is part of the source tree, not of the "
                         "installed package: in a clone of the repository run "
                         "`python benchmarks/run.py --help`, or install the clone with "
                         "`pip install -e .` and run `jaxgrasp bench`")
    sys.argv = ["jaxgrasp bench"] + list(argv)
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as done:  # argparse's --help and usage errors
        return done.code if isinstance(done.code, int) else EXIT_USAGE
    return EXIT_OK


PARAMS = ("mu", "fmin", "fmax", "k")


def _add_params(p):
    from jaxgrasp._params import DEFAULTS

    for name, what in zip(PARAMS, ("friction coefficient", "minimum normal force",
                                   "maximum force", "barrier margin")):
        p.add_argument(f"--{name}", type=float, default=DEFAULTS[name],
                       help=f"{what} (default {DEFAULTS[name]:g})")


def build_parser() -> argparse.ArgumentParser:
    from jaxgrasp import scoring

    parser = argparse.ArgumentParser(
        prog="jaxgrasp",
        description="Grasp robustness (PCR, PGR) of underactuated compliant hands. "
                    "Without a command, `jaxgrasp [options]` runs `demo` with those options. "
                    "Exit codes: 0 ok, 2 usage error, 3 a result did not converge, 130 "
                    "interrupted (Ctrl-C).",
    )
    sub = parser.add_subparsers(dest="command")
    demo = sub.add_parser(
        "demo", help="PCR and PGR (exact, H1, H2) of the paradigmatic hand's reference grasps",
        description="PCR and PGR (exact, H1, H2) of the built-in paradigmatic hand's reference "
                    "grasps (Pozzi et al. 2017, Sec. IV): each measure for all --nc in one "
                    "call, its rows printed when it is done. The first run compiles (about "
                    "22 s of CPU time for nc 3..6; nc <= 6 compiles without XLA's "
                    "optimisations); the compiled programs are cached (JAXGRASP_CACHE_DIR, "
                    "'off' to disable), so later runs take a few seconds. "
                    "--figure PATH also draws the results; no figure by default.",
    )
    demo.add_argument("--nc", type=int, nargs="+", default=[3, 4, 5, 6],
                      help="reference grasps by number of contacts (3 4 5 6 8 9 10 12 15)")
    demo.add_argument("--convention", choices=("paper", "syngrasp"), default="paper",
                      help="the paper's model or SynGrasp 2.2's (default: paper)")
    demo.add_argument("--synergies", type=int, default=3,
                      help="number of Santello synergies (default 3)")
    demo.add_argument("--h", type=int, default=3, help="attached contacts of H2 (default 3)")
    demo.add_argument("--eta", type=float, default=1.0, help="H1 margin, degrees (default 1)")
    _add_params(demo)
    demo.add_argument("--json", action="store_true",
                      help="print JSON instead of a table (strict: a NaN value is null)")
    demo.add_argument("--figure", default=None, metavar="PATH",
                      help="write a bar chart of the results to PATH (.png, .pdf, .svg); "
                           "default: no figure")
    demo.set_defaults(func=_demo)

    sc = sub.add_parser(
        "score", help="score a grasp database (HDF5 / NPZ) in chunks, resumably",
        description="Score every grasp of a database (jaxgrasp.db layout) with PCR or PGR, in "
                    "chunks with a progress bar; results go to an HDF5 file (committed-chunk "
                    "marker, readable after a kill) or a CSV / Parquet file written atomically "
                    "at the end. "
                    "Per-grasp mu/fmin/fmax in the database override the options. Exit codes: "
                    "0 ok, 2 usage or file error, 3 some grasp did not converge or was "
                    "non-finite (flagged in its status).")
    sc.add_argument("db", help="database file (.h5 or .npz), or a dataset folder with --format")
    sc.add_argument("--format", choices=("db", "dexgraspbench", "dexgraspnet"), default="db",
                    help="what DB is: a jaxgrasp database (default), a DexGraspBench checkout "
                         "or graspdata folder, or a DexGraspNet checkout; a dataset's grasps "
                         "(contacts at the grasp posture, MuJoCo) are written to "
                         "OUT.grasps.h5 and scored from there (needs the mujoco extra)")
    sc.add_argument("--margin", type=float, default=0.002,
                    help="with --format: contact distance margin in m (default 0.002, "
                         "DexGraspBench's contact threshold)")
    sc.add_argument("--out", required=True, help="results file (.h5, .csv or .parquet)")
    sc.add_argument("--method", choices=scoring.METHODS, default="exact",
                    help="pcr, or the PGR by exact search or heuristic h1 / h2 (default: exact)")
    sc.add_argument("--h", type=int, default=3, help="attached contacts of H2 (default 3)")
    sc.add_argument("--convention", choices=("paper", "syngrasp"), default="paper",
                    help="the paper's model or SynGrasp 2.2's (default: paper)")
    sc.add_argument("--chunk", type=int, default=1024,
                    help="grasps per chunk (default 1024; a chunk of a PGR method is one work "
                         "queue of configurations; a database of fewer grasps is one chunk "
                         "of the power of two at or above its size, at least "
                         f"{scoring.chunk_for(1024, 1)}; each grasp's result is its own, "
                         "to the rounding of the batch size's program)")
    sc.add_argument("--resume", action="store_true",
                    help="continue an interrupted run (Ctrl-C stops once the chunk being "
                         "scored is committed, a second Ctrl-C at once; exit 130): its .h5 "
                         "output or the OUT.ckpt.h5 checkpoint of a CSV / Parquet output; "
                         "without either, a fresh run")
    sc.add_argument("--overwrite", action="store_true",
                    help="replace an existing output (and checkpoint); not with --resume")
    sc.add_argument("--devices", type=int, default=None, help="local devices (default all)")
    sc.add_argument("--lam", action="store_true", help="also store the contact forces")
    sc.add_argument("--quiet", action="store_true", help="no progress bar")
    from jaxgrasp._distributed import DISTRIBUTED_MODES

    sc.add_argument("--distributed", choices=DISTRIBUTED_MODES, default="auto",
                    help="several processes under jax.distributed, each scoring its block of "
                         "chunks into OUT.part-<I>-of-<N>.h5, process 0 merging them into OUT "
                         "at the end. auto (default): when --coordinator / --num-processes / "
                         "--process-id are given or this is one of several tasks of a SLURM "
                         "step (srun) or an Open MPI launch (mpirun); on: always (JAX detects "
                         "the cluster); off: never")
    sc.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                    help="address of process 0's coordination service")
    sc.add_argument("--num-processes", default=None, metavar="N", help="number of processes")
    sc.add_argument("--process-id", default=None, metavar="I",
                    help="this process, 0 .. N-1")
    _add_params(sc)
    sc.set_defaults(func=_score)

    mg = sub.add_parser(
        "merge", help="merge the part files of a multi-process score run",
        description="Join the complete part files OUT.part-<I>-of-<N>.h5 of `jaxgrasp score "
                    "--out OUT` under several processes into OUT (.h5, .csv or .parquet, "
                    "written atomically): the file one process would have written. Refuses "
                    "a missing, incomplete or mismatched part, naming it. Exit codes as for "
                    "score.")
    mg.add_argument("out", help="the --out of the score run (.h5, .csv or .parquet)")
    mg.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    mg.add_argument("--keep-parts", action="store_true",
                    help="keep the part files (default: removed once OUT is written)")
    mg.set_defaults(func=_merge)

    ex = sub.add_parser("example-db", help="write an example database (paradigmatic hand)",
                        description="Write an example grasp database: the paradigmatic hand "
                                    "with random contact sets, SynGrasp's default object.")
    ex.add_argument("out", help="output file (.h5 or .npz)")
    ex.add_argument("--n", type=int, default=1000, help="grasps (default 1000)")
    ex.add_argument("--nc-min", type=int, default=3,
                    help="fewest contacts of a grasp (default 3)")
    ex.add_argument("--nc-max", type=int, default=6,
                    help="most contacts of a grasp (default 6)")
    ex.add_argument("--synergies", type=int, default=3,
                    help="number of Santello synergies (default 3)")
    ex.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ex.set_defaults(func=_example_db)

    pl = sub.add_parser("plot", help="draw results: histograms, scatter, per-object summary",
                        description="Histogram of each results file's values, a scatter of "
                                    "the first two against each other (e.g. PGR vs PCR), "
                                    "and the per-object medians.")
    pl.add_argument("results", nargs="+", help="results files of `jaxgrasp score`")
    pl.add_argument("--out", required=True, help="figure file (.png, .pdf, .svg)")
    pl.add_argument("--labels", nargs="+", default=None, help="one label per results file")
    pl.set_defaults(func=_plot)

    ca = sub.add_parser("cache", help="the compilation cache: what it holds, or remove it",
                        description="info: the cache folder (JAXGRASP_CACHE_DIR), whether it "
                                    "passes the trust check, its stored programs, JAX cache "
                                    "entries and size against JAXGRASP_CACHE_MAX_BYTES, and "
                                    "the version key. clear: remove the cache's versioned "
                                    "folders (every version) and say what was removed.")
    ca.add_argument("cache_action", choices=("info", "clear"), help="info or clear")
    ca.set_defaults(func=_cache_command)

    # listed for the help only: main() hands `bench ...` to the suite before parsing
    sub.add_parser("bench", help="run the benchmark suite of a checkout (benchmarks/run.py; "
                                 "`jaxgrasp bench --help` lists its options, --quick a smoke "
                                 "run)", add_help=False)
    return parser


#: the library's argument names that differ from the options' destinations
_ARGUMENT_OPTIONS = {"eta_deg": "eta"}


def _options(parser, command) -> dict:
    """``{dest: option}`` of a command's options (``"mu": "--mu"``)."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.option_strings[-1] for a in sub.choices[command]._actions
            if a.option_strings and a.dest != "help"}


def _cli_message(err, options=None) -> str:
    """The library's error in the command line's words: a message that starts with
    argument names (``"mu: ..."``, ``"resume, overwrite: ..."``) starts with the command's
    option names (``"--mu: ..."``); resume and overwrite are the options."""
    from jaxgrasp import scoring

    if isinstance(err, scoring.OutputExistsError):
        text = (f"out: {err.what()}; pass --resume to continue it or --overwrite to "
                "replace it")
    elif isinstance(err, scoring.ResumeError):
        text = f"{err.reason}; pass --overwrite to score it again"
    else:
        text = str(err)
    head, sep, rest = text.partition(": ")
    names = [_ARGUMENT_OPTIONS.get(x, x) for x in head.split(", ")]
    if sep and options and all(x in options for x in names):
        return ", ".join(options[x] for x in names) + sep + rest
    return text


def main(argv=None) -> int:
    """Run the command line ``argv`` (default: the process's own arguments)."""
    rc = _main(argv)
    if rc == EXIT_INTERRUPTED and argv is None:
        # the process's own command, stopped by Ctrl-C and answered, its files closed: it
        # ends here. A chunk or program abandoned by a second Ctrl-C may still be compiling
        # on a daemon thread, which the interpreter's shutdown would abort inside XLA
        # (SIGABRT), and a further Ctrl-C during JAX's exit handlers would print a traceback
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc


def _main(argv) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:
        # the suite parses its own options (--help, --quick, ...); benchmarks measure
        # compilation, so they get no compilation cache
        try:
            return _bench(argv[1:])
        except ValueError as err:
            print(f"jaxgrasp: error: {err}", file=sys.stderr)
            return EXIT_USAGE
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        # a word where a command goes is a command misspelt, not an argument of the demo
        import difflib

        close = difflib.get_close_matches(argv[0], COMMANDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        print(f"jaxgrasp: error: unknown command {argv[0]!r} (expected one of "
              f"{', '.join(COMMANDS)}, or demo options){hint}", file=sys.stderr)
        return EXIT_USAGE
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["demo"] + argv  # `jaxgrasp [demo options]` is `jaxgrasp demo [options]`
    parser = build_parser()
    args = parser.parse_args(argv)
    # the command owns its process: jaxgrasp's settings, and the compilation cache so that
    # later runs reuse its compiled programs
    import jaxgrasp

    try:
        if args.command != "cache":  # `cache` reads or removes the folder, configures nothing
            jaxgrasp.setup(compilation_cache=True)
        return args.func(args)
    except (ValueError, OSError) as err:  # bad options or files: a message, not a traceback
        print(f"jaxgrasp: error: {_cli_message(err, _options(parser, args.command))}",
              file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # Ctrl-C outside a command's own handling
        hint = ("; what is committed stays: to score the rest, run the same command with "
                "--resume" if args.command == "score" else "")
        print(f"\njaxgrasp: interrupted{hint}", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
