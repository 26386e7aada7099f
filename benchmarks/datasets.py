"""The field's datasets judged as they are: DexGraspBench (BODex's Shadow grasps) and
DexGraspNet, each grasp read, its contacts taken at the grasp posture, scored by every
measure in batched calls, and replayed in MuJoCo; then how well each measure predicts the
replay's outcome.

    python benchmarks/datasets.py --dexgraspbench PATH --dexgraspnet PATH --out DIR \\
        [--limit N] [--workers K]

Writes ``DIR/datasets.csv`` (one row per grasp) and ``DIR/datasets.md`` (success rates per
dataset and object; per measure the ROC AUC for predicting success with a 95 % bootstrap
interval, and Spearman's rho; the measures ranked). Either path may be left out. See
``docs/datasets.md`` for the model choices.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import pathlib
import platform
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _prediction  # noqa: E402

# the contact margin (m) of the scored grasp: DexGraspBench's contact threshold
MARGIN = 0.002
# DexGraspBench's q1 takes fingertip contacts within 5 mm, with half the friction
Q1_MARGIN, Q1_FRICTION_FACTOR = 0.005, 0.5
MU = 0.6  # the replay's friction
EXACT_MAX_NC = 12  # exact PGR up to 3^12 configurations a grasp, H2 above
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


def _worker_init(specs):
    global _SETS
    _SETS = {name: _read(name, path, limit) for name, path, limit in specs}


def _replay_rows(task):
    """One object-and-scale group of rows (a worker process): contacts, tip contacts for
    q1 and the replay, as NumPy."""
    from jaxgrasp.mujoco import _datasets as D

    name, rows = task
    gs = _SETS[name]
    out = []
    for i in rows:
        t0 = time.perf_counter()
        scene = D.scene_for(gs, i)
        stage = "grasp"
        D.set_state(scene, gs.wrist_pose[stage][i], gs.postures[stage][i], gs.object_pose[i])
        arrays, bodies, n_raw, pen = D.grasp_arrays(scene, margin=MARGIN)
        ho, _ = D.scene_contacts(scene, Q1_MARGIN)
        tips = [c for c in ho if scene.model.body(c[0]).name.endswith("distal")
                and abs(c[1]) <= Q1_MARGIN]
        tip = D.merge_per_body(tips)[:2] if tips else None
        if name == "dexgraspbench":
            rep = D.bench_replay(scene, {s: gs.wrist_pose[s][i] for s in gs.stages},
                                 {s: gs.postures[s][i] for s in gs.stages}, gs.object_pose[i])
        else:
            from jaxgrasp.mujoco import _dexgraspnet as N

            rep = N.dexgraspnet_replay(scene, gs.wrist_pose[stage][i], gs.postures[stage][i],
                                       gs.object_pose[i])
        out.append(dict(i=i, arrays=arrays, bodies=bodies, n_raw=n_raw, pen=pen, tip=tip,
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


def score_all(grasps, fmax, weight, progress):
    """{measure: (values, statuses or None)} over ``grasps`` (NumPy dicts), each measure in
    batched calls: PCR and PGR H2 one padded call each, PGR exact one padded call over the
    grasps with at most EXACT_MAX_NC contacts (H2 above)."""
    import jax.numpy as jnp

    import jaxgrasp as jg
    from jaxgrasp import measures
    n = len(grasps)
    gs = [jg.make_grasp(**a) for a in grasps]
    nc = np.array([g.nc for g in gs])
    out = {m: (np.full(n, np.nan), np.full(n, "", dtype=object)) for m in WITH_STATUS}
    method = np.where(nc <= EXACT_MAX_NC, "exact", "h2").astype(object)
    params = lambda idx: jg.QualityParams(mu=MU, fmin=0.01 * weight[idx][:, None],  # noqa: E731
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
        # one padded call (padded contacts are detached in every configuration and cost
        # the search almost nothing), so one compiled program whatever the counts
        sel = np.flatnonzero(method == "exact")
        if sel.size:
            b, m = jg.stack([gs[i] for i in sel])
            r = jg.pgr(b, params(sel), method="exact", contact_mask=m)
            out["pgr"][0][sel], out["pgr"][1][sel] = np.asarray(r.value), _status_names(r)
        rest = np.flatnonzero(method != "exact")
        out["pgr"][0][rest], out["pgr"][1][rest] = out["pgr_h2"][0][rest], out["pgr_h2"][1][rest]
        bar.update(n)
        timings["pgr_exact"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out["fc_l1"] = (np.array([float(measures.ferrari_canny(g, MU, norm="L1")) for g in gs]),
                        None)
        timings["fc_l1"] = time.perf_counter() - t0
        out["sigma_min_G"] = (np.asarray(measures.sigma_min_G(batch, contact_mask=mask)), None)
        out["isotropy"] = (np.asarray(measures.isotropy_index(batch, contact_mask=mask)), None)
        out["nc"] = (nc.astype(float), None)
    out["pgr_method"] = (method, None)
    return out, timings


def q1_dgb(tip) -> float:
    """DexGraspBench's q1 (``src/task/eval_func/fc_metric/q1.py``) restated, as an epsilon
    (their file reports 2 - epsilon): the Ferrari-Canny L1 epsilon of the fingertip contacts
    with half the friction and 8 cone edges, moments about the contacts' centroid scaled by
    the inverse of the contacts' mean distance to it; 0 without force closure."""
    import jaxgrasp as jg
    from jaxgrasp import measures

    if tip is None:
        return 0.0
    p, nrm = tip
    c = p.mean(axis=0)
    scale = 1.0 / (np.linalg.norm(p - c, axis=1).mean() + 1e-6)
    g = jg.make_grasp(p, nrm, np.zeros((3 * len(p), 1)), np.ones((1, 1)), center=c)
    return float(measures.ferrari_canny(g, Q1_FRICTION_FACTOR * MU, norm="L1", n_edges=8,
                                        torque_scale=scale))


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dexgraspbench", type=pathlib.Path, help="DexGraspBench checkout")
    ap.add_argument("--dexgraspnet", type=pathlib.Path, help="DexGraspNet checkout")
    ap.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    ap.add_argument("--limit", type=int, default=None,
                    help="the first N grasps of each dataset (by object, then file)")
    ap.add_argument("--workers", type=int, default=2, help="replay processes (default 2)")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples (default 2000)")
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
    replays = replay_all(sets, specs, args.workers, _bar)
    t_replay = time.perf_counter() - t0
    rows, grasps, fmax, weight, where = [], [], [], [], []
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
                           bodies=" ".join(r["bodies"]), q1_dgb=q1_dgb(r["tip"]),
                           nc=0 if r["arrays"] is None else len(r["arrays"]["points"]))
                if r["arrays"] is not None and len(r["arrays"]["points"]) >= 2:
                    where.append(len(rows))
                    grasps.append(r["arrays"])
                    fmax.append(fm)
                    weight.append(float(np.linalg.norm(r["arrays"]["w"][:3])))
            rows.append(row)
    t0 = time.perf_counter()
    scores, timings = score_all(grasps, np.array(fmax), np.array(weight), _bar)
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
    _prediction.write_rows(args.out / "datasets.csv", rows, COLUMNS)
    seconds = [r["seconds"] for per in replays.values() for r in per.values()]
    n_scored = len(grasps)
    lines = [
        "# The datasets as they are: replay and measures",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"`--workers {args.workers}`" + (f", `--limit {args.limit}`" if args.limit else "")
        + ".",
        "",
        f"Total {time.perf_counter() - t_start:.0f} s: reading {t_read:.1f} s, contacts and "
        f"replay {t_replay:.0f} s ({np.median(seconds):.2f} s per grasp, median in one "
        f"process), scoring {t_score:.1f} s for {n_scored} grasps (compilation included): "
        + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()) + ".",
        "",
        _prediction.report(rows, [m for m in MEASURES], n_boot=args.boot),
    ]
    text = "\n".join(lines) + "\n"
    tmp = args.out / ".datasets.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, args.out / "datasets.md")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
