"""The field's datasets judged as they are: DexGraspBench (BODex's Shadow grasps) and
DexGraspNet, each grasp read, its contacts taken at the grasp posture, scored by every
measure in batched calls, and replayed in MuJoCo; then how well each measure predicts the
replay's outcome.

    python benchmarks/datasets.py --dexgraspbench PATH --dexgraspnet PATH --out DIR \\
        [--limit N] [--workers K] [--exact-max-nc 12] [--resume]

Writes ``DIR/datasets.csv`` (one row per grasp) and ``DIR/datasets.md`` (success rates per
dataset and object; per measure the ROC AUC for predicting success with a 95 % bootstrap
interval, and Spearman's rho; the measures ranked). Either path may be left out. The
replays are kept in ``DIR/replays.pkl`` and each bucket of exact searches in
``DIR/exact_ncK.pkl`` as they finish: ``--resume`` reuses those of a run with the same
inputs, options and jaxgrasp version. See
``docs/datasets.md`` for the model choices.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _prediction  # noqa: E402

# the contact margin (m) of the scored grasp: DexGraspBench's contact threshold
MARGIN = 0.002
# DexGraspBench's q1 takes fingertip contacts within 5 mm, with half the friction
Q1_MARGIN, Q1_FRICTION_FACTOR = 0.005, 0.5
# the friction of each dataset's replay: DexGraspBench's 0.6, DexGraspNet's 3.0
MU = {"dexgraspbench": 0.6, "dexgraspnet": 3.0}
EXACT_MAX_NC = 12  # exact PGR up to 3^12 configurations a grasp, H2 above
EXACT_BUCKETS = (8, 9, 10, 11, 12, 13, 14, 15)  # upper contact counts of the exact calls
LEVER = 0.05  # m: a contact's force limit is the servo's torque limit over 5 cm
MEASURES = ("pcr", "pgr", "pgr_h2", "fc_l1", "q1_dgb", "sigma_min_G", "isotropy", "nc")
WITH_STATUS = ("pcr", "pgr", "pgr_h2")
COLUMNS = ("dataset", "object", "scale", "index", "source", "success", "reason", "nc",
           *[c for m in MEASURES if m != "nc"
             for c in ((m, f"{m}_status") if m in WITH_STATUS else (m,))],
           "pgr_method", "displacement", "rotation", "bodies", "error")


def _read(name, path, limit):
    from jaxgrasp import datasets

    gs = datasets.read(path, format=name)
    return gs if limit is None else gs.select(slice(0, limit))


#: what the exact results depend on beside the replays' inputs (the keys of kept buckets)
SCORING = dict(contact_stiffness="DEFAULT_CONTACT_STIFFNESS", fmin="0.01 weight",
               fmax="servo_fmax")


def _keep(path, key, value) -> None:
    """Pickle (key, value) to ``path`` atomically: an interrupted write leaves the old file."""
    import pickle

    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        pickle.dump((key, value), f)
    os.replace(tmp, path)


def _load(path, key):
    """The value :func:`_keep` wrote to ``path`` under the same key, else None."""
    import pickle

    try:
        with open(path, "rb") as f:
            stored, value = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError):
        return None
    return value if stored == key else None


def _worker_init(specs):
    global _SETS
    _SETS = {name: _read(name, path, limit) for name, path, limit in specs}


def _scene(name, gs, i):
    """The scene of a row as its dataset's replay builds it (its servos set Kq and S)."""
    if name == "dexgraspnet":
        from jaxgrasp.mujoco import _dexgraspnet as N

        return N.dexgraspnet_scene_for(gs, i)
    from jaxgrasp.mujoco import _datasets as D

    return D.scene_for(gs, i)


def _replay_rows(task):
    """One object-and-scale group of rows (a worker process): contacts, tip contacts for
    q1 and the replay, as NumPy."""
    from jaxgrasp.mujoco import _datasets as D

    name, rows = task
    gs = _SETS[name]
    out = []
    for i in rows:
        t0 = time.perf_counter()
        scene = _scene(name, gs, i)
        stage = "grasp"
        D.set_state(scene, gs.wrist_pose[stage][i], gs.postures[stage][i], gs.object_pose[i])
        arrays, bodies, n_raw, pen = D.grasp_arrays(scene, margin=MARGIN)
        ho, _ = D.scene_contacts(scene, Q1_MARGIN)
        tips = [c for c in ho if scene.model.body(c[0]).name.endswith("distal")
                and abs(c[1]) <= Q1_MARGIN]
        tip = D.merge_per_body(tips)[:2] if tips else None
        q1 = q1_dgb(tip, MU[name])
        if name == "dexgraspbench":
            rep = D.bench_replay(scene, {s: gs.wrist_pose[s][i] for s in gs.stages},
                                 {s: gs.postures[s][i] for s in gs.stages}, gs.object_pose[i])
        else:
            from jaxgrasp.mujoco import _dexgraspnet as N

            rep = N.dexgraspnet_replay(scene, gs.wrist_pose[stage][i], gs.postures[stage][i],
                                       gs.object_pose[i])
        out.append(dict(i=i, arrays=arrays, bodies=bodies, n_raw=n_raw, pen=pen, q1=q1,
                        replay=rep, seconds=time.perf_counter() - t0))
    return name, out


def replay_all(sets, specs, workers, progress):
    """{dataset: {row: result}} from ``workers`` processes, one task per object and scale."""
    tasks = []
    for name, gs in sets.items():
        ok = np.flatnonzero(gs.ok)
        keys = [(gs.object_id[i], float(gs.scale[i])) for i in ok]
        for key in dict.fromkeys(keys):
            rows = [int(i) for i, k in zip(ok, keys) if k == key]
            for c in range(0, len(rows), 25):
                tasks.append((name, rows[c: c + 25]))
    results = {name: {} for name in sets}
    total = sum(len(r) for _, r in tasks)
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                initargs=(specs,)) as pool, progress(total, "replay") as bar:
        for name, out in pool.map(_replay_rows, tasks):
            for r in out:
                results[name][r["i"]] = r
            bar.update(len(out))
    return results


def _status_names(r):
    import jaxgrasp as jg

    return np.array([jg.Status(int(x)).name for x in np.asarray(r.status)])


def score_all(grasps, fmax, weight, mu, progress, exact_max_nc: int = EXACT_MAX_NC,
              exact_cache=None):
    """{measure: (values, statuses or None)} over ``grasps`` (NumPy dicts), each measure in
    batched calls: PCR and PGR H2 one padded call each, PGR exact one padded call per bucket
    of contact counts up to ``exact_max_nc`` (H2 above). ``exact_cache(bucket, rows[,
    result])`` reads (one argument pair) or keeps (three) a bucket's exact results."""
    import jax.numpy as jnp

    import jaxgrasp as jg
    from jaxgrasp import measures
    n = len(grasps)
    from jaxgrasp.mujoco import DEFAULT_CONTACT_STIFFNESS

    # the contact stiffness `jaxgrasp score --format` gives a dataset's grasps
    gs = [jg.make_grasp(**a, contact_stiffness=DEFAULT_CONTACT_STIFFNESS) for a in grasps]
    nc = np.array([g.nc for g in gs])
    out = {m: (np.full(n, np.nan), np.full(n, "", dtype=object)) for m in WITH_STATUS}
    method = np.where(nc <= exact_max_nc, "exact", "h2").astype(object)
    params = lambda idx: jg.QualityParams(mu=mu[idx][:, None],  # noqa: E731
                                          fmin=0.01 * weight[idx][:, None],
                                          fmax=fmax[idx][:, None])
    timings = {}
    with progress(n, "scoring") as bar:
        idx = np.arange(n)
        batch, mask = jg.stack(gs)
        t0 = time.perf_counter()
        r = jg.pcr(batch, params(idx), contact_mask=mask)
        out["pcr"][0][:], out["pcr"][1][:] = np.asarray(r.value), _status_names(r)
        timings["pcr"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = jg.pgr(batch, params(idx), method="h2", h=min(3, int(nc.min())), contact_mask=mask)
        out["pgr_h2"][0][:], out["pgr_h2"][1][:] = np.asarray(r.value), _status_names(r)
        timings["pgr_h2"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        # one padded call per bucket of contact counts (EXACT_BUCKETS): a grasp padded to
        # far more contacts than it has pays for the padded search's larger rounds
        sel_all = np.flatnonzero(method == "exact")
        lo = 0
        for hi in EXACT_BUCKETS:
            sel = sel_all[(nc[sel_all] > lo) & (nc[sel_all] <= min(hi, exact_max_nc))]
            lo_prev, lo = lo + 1, hi
            if not sel.size:
                continue
            cached = exact_cache(hi, sel) if exact_cache else None
            t1 = time.perf_counter()
            if cached is None:
                b, m = jg.stack([gs[i] for i in sel])
                # one device: XLA aborts a two-device program whose devices reach their
                # all-reduce more than 40 s apart, as uneven exact searches of 11-12
                # contacts do
                r = jg.pgr(b, params(sel), method="exact", contact_mask=m, devices=1)
                cached = (np.asarray(r.value), _status_names(r))
                if exact_cache:
                    exact_cache(hi, sel, cached)
            out["pgr"][0][sel], out["pgr"][1][sel] = cached
            timings[f"exact_nc{lo_prev}-{min(hi, exact_max_nc)}"] = time.perf_counter() - t1
            bar.update(sel.size)
        rest = np.flatnonzero(method != "exact")
        out["pgr"][0][rest], out["pgr"][1][rest] = out["pgr_h2"][0][rest], out["pgr_h2"][1][rest]
        bar.update(n - sel_all.size)
        timings["pgr_exact"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out["fc_l1"] = (np.asarray(measures.ferrari_canny(batch, mu, norm="L1",
                                                          contact_mask=mask), float), None)
        timings["fc_l1"] = time.perf_counter() - t0
        out["sigma_min_G"] = (np.asarray(measures.sigma_min_G(batch, contact_mask=mask)), None)
        out["isotropy"] = (np.asarray(measures.isotropy_index(batch, contact_mask=mask)), None)
        out["nc"] = (nc.astype(float), None)
    out["pgr_method"] = (method, None)
    return out, timings


def _normal_frame(n) -> np.ndarray:
    """(3, 3) columns: the normal, then DexGraspBench's tangent (y, or z where the normal is
    within 0.99 of y, made orthogonal) and their cross product."""
    base = np.array([0.0, 0.0, 1.0]) if abs(n[1]) > 0.99 else np.array([0.0, 1.0, 0.0])
    t = base - (base @ n) * n
    t /= max(np.linalg.norm(t), 1e-12)
    return np.stack([n, t, np.cross(n, t)], axis=1)


def q1_dgb(tip, mu: float, edges: int = 8) -> float:
    """DexGraspBench's q1 (``src/task/eval_func/fc_metric/q1.py``), restated as an epsilon
    (their file reports 2 - epsilon): the fingertip contacts within 5 mm merged per body,
    ``edges`` cone edges of half the replay's friction, moments about the contacts' centroid
    over their mean distance to it; the L1 hull of the primitive wrenches and the origin,
    epsilon its smallest facet distance from the origin (0 when the origin is a vertex, i.e.
    outside the primitives' hull, or when qhull fails)."""
    from scipy.spatial import ConvexHull, QhullError

    if tip is None:
        return 0.0
    p, nrm = tip
    rel = p - p.mean(axis=0)
    rel = rel / (np.linalg.norm(rel, axis=1).mean() + 1e-6)
    a = 2 * np.pi * np.arange(edges) / edges
    f = np.stack([np.ones(edges), Q1_FRICTION_FACTOR * mu * np.sin(a),
                  Q1_FRICTION_FACTOR * mu * np.cos(a)], axis=1)  # (edges, 3) in the frame
    wrenches = []
    for pi, ni in zip(rel, nrm):
        R = _normal_frame(ni / np.linalg.norm(ni))
        G = np.vstack([R, np.cross(pi, R.T).T])  # (6, 3): force and moment of each axis
        wrenches.append(f @ G.T)
    pts = np.vstack(wrenches + [np.zeros((1, 6))])
    try:
        eq = ConvexHull(pts).equations
    except (QhullError, ValueError):
        return 0.0
    return float(min(2.0, np.min(np.abs(eq[:, 6]) / np.linalg.norm(eq[:, :6], axis=1))))


def end_to_end(specs, fmax_of, progress) -> dict:
    """Seconds of scoring every dataset end to end in this process, its programs compiled:
    reading, contacts at the grasp posture, PCR, PGR H2 and Ferrari-Canny L1, in batched
    calls as :func:`score_all` makes them (the same padded shapes: nothing compiles)."""
    import jaxgrasp as jg
    from jaxgrasp import measures

    t = {"read": 0.0, "contacts": 0.0}
    found, fmax, weight, mu = [], [], [], []
    for name, path, limit in specs:
        t0 = time.perf_counter()
        gs = _read(name, path, limit)
        t["read"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        from jaxgrasp.mujoco import _datasets as D

        for i in np.flatnonzero(gs.ok):
            scene = _scene(name, gs, i)
            D.set_state(scene, gs.wrist_pose["grasp"][i], gs.postures["grasp"][i],
                        gs.object_pose[i])
            a, *_ = D.grasp_arrays(scene, margin=MARGIN)
            if a is not None and len(a["points"]) >= 2:
                found.append(a)
                fmax.append(fmax_of[name])
                weight.append(float(np.linalg.norm(a["w"][:3])))
                mu.append(MU[name])
        t["contacts"] += time.perf_counter() - t0
    fmax, weight, mu = map(np.array, (fmax, weight, mu))
    t0 = time.perf_counter()
    from jaxgrasp.mujoco._datasets import padded_arrays

    arrays = padded_arrays(found, [""] * len(found))
    batch = jg.make_grasp(**{k: arrays[k] for k in ("points", "normals", "J", "S", "Kq",
                                                     "center", "w", "contact_stiffness")})
    mask = arrays["mask"]
    params = jg.QualityParams(mu=mu[:, None], fmin=0.01 * weight[:, None], fmax=fmax[:, None])
    t["batch"] = time.perf_counter() - t0
    for what, fn in (("pcr", lambda: jg.pcr(batch, params, contact_mask=mask).value),
                     ("pgr_h2", lambda: jg.pgr(batch, params, method="h2", h=3,
                                               contact_mask=mask).value),
                     ("fc_l1", lambda: measures.ferrari_canny(batch, mu, norm="L1",
                                                              contact_mask=mask))):
        t0 = time.perf_counter()
        np.asarray(fn())
        t[what] = time.perf_counter() - t0
    t["grasps"] = len(found)
    return t


def _bar(total, what):
    from tqdm import tqdm

    return tqdm(total=total, desc=what, unit="grasp", file=sys.stderr, smoothing=0.1)


def servo_fmax(gs) -> float:
    """A contact force limit (N) from the hand's servo force limits over ``LEVER``."""
    import mujoco

    from jaxgrasp.mujoco._presets import resolve_meshes

    spec = mujoco.MjSpec.from_file(str(gs.hand_xml))
    resolve_meshes(spec, gs.hand_xml)
    m = spec.compile()
    lim = m.actuator_forcelimited.astype(bool)
    torque = np.abs(m.actuator_forcerange[lim, 1])
    return float(np.median(torque) if torque.size else 1.0) / LEVER


def _fc_line(rows, name) -> str:
    """A table row: how our Ferrari-Canny L1 and DexGraspBench's q1 rank the same grasps."""
    pairs = np.array([(float(r["fc_l1"]), float(r["q1_dgb"])) for r in rows
                      if r["dataset"] == name and r.get("fc_l1") not in (None, "")
                      and r.get("q1_dgb") not in (None, "")]).reshape(-1, 2)
    rho = _prediction.spearman(pairs[:, 0], pairs[:, 1]) if len(pairs) > 2 else float("nan")
    return (f"| {name} | {len(pairs)} | {rho:.3f} | {int(np.sum(pairs[:, 0] > 0))} | "
            f"{int(np.sum(pairs[:, 1] > 0))} |")


def add_dataset_arguments(ap) -> None:
    """The options this benchmark and benchmarks/squeeze.py share."""
    ap.add_argument("--dexgraspbench", type=pathlib.Path, help="DexGraspBench checkout")
    ap.add_argument("--dexgraspnet", type=pathlib.Path, help="DexGraspNet checkout")
    ap.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    ap.add_argument("--limit", type=int, default=None,
                    help="the first N grasps of each dataset (by object, then file)")
    ap.add_argument("--workers", type=int, default=2, help="replay processes (default 2)")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples (default 2000)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_dataset_arguments(ap)
    ap.add_argument("--exact-max-nc", type=int, default=EXACT_MAX_NC,
                    help=f"exact PGR up to this many contacts, H2 above (default {EXACT_MAX_NC})")
    ap.add_argument("--resume", action="store_true",
                    help="reuse DIR/replays.pkl and the exact results of an interrupted run "
                         "with the same inputs")
    args = ap.parse_args(argv)
    specs = [(n, str(p), args.limit) for n, p in
             (("dexgraspbench", args.dexgraspbench), ("dexgraspnet", args.dexgraspnet))
             if p is not None]
    if not specs:
        ap.error("give --dexgraspbench PATH, --dexgraspnet PATH or both")
    if not args.out.is_dir():
        ap.error(f"--out: no folder {args.out}")
    if args.limit is not None and args.limit < 1:
        ap.error(f"--limit: expected a positive count, got {args.limit}")

    import jaxgrasp as jg

    jg.setup()
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    sets = {n: _read(n, p, lim) for n, p, lim in specs}
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    key = dict(specs=[(n, str(pathlib.Path(p).resolve()), lim) for n, p, lim in specs],
               margin=MARGIN, q1=(Q1_MARGIN, Q1_FRICTION_FACTOR), mu=MU,
               version=jg.__version__)
    replays = _load(args.out / "replays.pkl", key) if args.resume else None
    resumed = replays is not None
    if replays is None:
        replays = replay_all(sets, specs, args.workers, _bar)
        _keep(args.out / "replays.pkl", key, replays)
    else:
        print(f"--resume: the replays of {args.out / 'replays.pkl'}", file=sys.stderr)
    t_replay = time.perf_counter() - t0
    rows, grasps, fmax, weight, mus, where = [], [], [], [], [], []
    for name, gs in sets.items():
        fm = servo_fmax(gs)
        for i in range(len(gs)):
            r = replays[name].get(i)
            row = dict(dataset=name, object=gs.object_id[i], scale=gs.scale[i], index=i,
                       source=gs.source[i], error=gs.error[i])
            if r is not None:
                rep = r["replay"]
                row.update(success=int(rep.success), reason=rep.reason,
                           displacement=rep.displacement, rotation=rep.rotation,
                           bodies=" ".join(r["bodies"]), q1_dgb=r["q1"],
                           nc=0 if r["arrays"] is None else len(r["arrays"]["points"]))
                if r["arrays"] is not None and len(r["arrays"]["points"]) >= 2:
                    where.append(len(rows))
                    grasps.append(r["arrays"])
                    fmax.append(fm)
                    mus.append(MU[name])
                    weight.append(float(np.linalg.norm(r["arrays"]["w"][:3])))
            rows.append(row)
    fmax_of = {name: servo_fmax(gs) for name, gs in sets.items()}
    t0 = time.perf_counter()

    def exact_cache(bucket, rows, result=None):
        path = args.out / f"exact_nc{bucket}.pkl"
        if result is not None:
            return _keep(path, dict(key, rows=rows.tolist(), **SCORING), result)
        return _load(path, dict(key, rows=rows.tolist(), **SCORING)) if args.resume else None

    scores, timings = score_all(grasps, np.array(fmax), np.array(weight), np.array(mus), _bar,
                                args.exact_max_nc, exact_cache)
    t_score = time.perf_counter() - t0
    for m, (values, status) in scores.items():
        for k, at in enumerate(where):
            rows[at][m] = values[k]
            if status is not None:
                rows[at][f"{m}_status"] = status[k]
    for row in rows:  # a grasp with fewer than two contacts holds nothing by these measures
        if row.get("nc") is not None and row["nc"] < 2:
            for m in MEASURES:
                row.setdefault(m, 0.0 if m != "nc" else row["nc"])
            for m in WITH_STATUS:
                row[f"{m}_status"] = "FEWER_THAN_2_CONTACTS"
    e2e = end_to_end(specs, fmax_of, _bar)
    _prediction.write_rows(args.out / "datasets.csv", rows, COLUMNS)
    seconds = [r["seconds"] for per in replays.values() for r in per.values()]
    n_exact = int(sum(1 for r in rows if r.get("pgr_method") == "exact"))
    n_scored = len(grasps)
    lines = [
        "# The datasets as they are: replay and measures",
        "",
        f"Machine: {_prediction.cpu_name()}, {os.cpu_count()} cores; "
        f"`--workers {args.workers}`" + (f", `--limit {args.limit}`" if args.limit else "")
        + ".",
        "",
        f"Total {time.perf_counter() - t_start:.0f} s: reading {t_read:.1f} s, contacts and "
        + (f"replay kept from an earlier run (`--resume`; {np.median(seconds):.2f} s per "
           "grasp there, median in one process)" if resumed else
           f"replay {t_replay:.0f} s ({np.median(seconds):.2f} s per grasp, median in one "
           "process)")
        + f", scoring {t_score:.1f} s for {n_scored} grasps (compilation included): "
        + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()) + ".",
        "",
        f"Scoring end to end in one process, its programs compiled (reading, contacts, PCR, "
        f"PGR H2, Ferrari-Canny L1 of {e2e['grasps']} grasps): "
        f"{e2e['grasps'] / sum(v for k, v in e2e.items() if k != 'grasps'):.0f} grasps/s ("
        + ", ".join(f"{k} {v:.2f} s" for k, v in e2e.items() if k != "grasps")
        + f"); PGR exact, compilation included: {n_exact / timings['pgr_exact']:.1f} grasps/s "
        f"({n_exact} grasps of at most {args.exact_max_nc} contacts in {timings['pgr_exact']:.1f} s).",
        "",
        _prediction.report(rows, [m for m in MEASURES], n_boot=args.boot),
        "## Our Ferrari-Canny L1 beside DexGraspBench's q1",
        "",
        "| dataset | grasps | Spearman rho (fc_l1, q1_dgb) | fc_l1 > 0 | q1_dgb > 0 |",
        "|---|---:|---:|---:|---:|",
        *[_fc_line(rows, name) for name in sets],
    ]
    text = "\n".join(lines) + "\n"
    tmp = args.out / ".datasets.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, args.out / "datasets.md")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
