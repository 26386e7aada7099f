"""Does a high PGR mean the hand holds the object? Grasp measures against physics labels.

Grasps of real hand models (``jaxgrasp.mujoco``: Shadow, Ability, Schunk SVH) on spheres,
boxes and cylinders of random size, mass and pose relative to the palm, closed with a random
effort; each closed grasp is stored as (hand, object, object pose, joint positions), read
back into a Grasp (``grasps_from_qpos``), scored (PCR, PGR, both also as the worst over the
label's six pushes, classical measures, the number of contacts; the solver status of every
PCR and PGR) and labelled by physics (``hold_levels``: the largest constant push the grasp
holds along and about the six axes, gravity off). The report gives, per hand and overall,
each measure's ROC AUC for the binary label (holds 1 weight in all six force directions;
and, the second label set, 1 weight x bounding radius about all six torque directions) and
its Spearman rho with the weakest level held, with bootstrap 95 % intervals, and a table of
the AUCs under each model choice.

    python benchmarks/sim_success.py [--n 3000] [--quick] [--out benchmarks/results]

Seeded and deterministic (one seed per grasp, whatever the number of worker processes).
Writes ``sim_success.{md,csv,png}`` and ``sim_success_grasps.json`` (the stored grasps and
their labels) to ``--out``; ``--stored FILE`` scores the stored grasps of such a file again
(``--relabel``: and simulates their labels again).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import functools
import json
import multiprocessing
import os
import pathlib
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent

# per hand, in the palm frame: the nominal object centre (m), and for hands whose palm faces
# +y (the fingers close towards +y) the palm face's y (m), so that an object starts just
# clear of the palm (its bounding radius + 3 mm further out) instead of inside it; gravity
# during closing (None: the world's -z) and its frame
HANDS = {
    "shadow": dict(pos=(0.005, -0.045, 0.09), face=None, gravity=None, gravity_frame="world",
                   weightless_closing=True),
    "ability": dict(pos=(-0.005, 0.0, 0.07), face=0.012, gravity=(0.0, -9.81, 0.0),
                    gravity_frame="palm", weightless_closing=False),
    "schunk_svh": dict(pos=(-0.01, 0.0, 0.125), face=0.023, gravity=(0.0, -9.81, 0.0),
                       gravity_frame="palm", weightless_closing=True),
}
CLEARANCE = 0.003  # m
LEVER = 0.05  # m: a fingertip force limit is the actuator's torque limit over 5 cm
MEASURES = ("pcr", "pgr_h2", "pcr_6push", "pgr_h2_6push", "pgr_exact", "fc_l1", "fc_linf",
            "sigma_min_G", "isotropy", "ellipsoid_volume", "nc")
WITH_STATUS = ("pcr", "pgr_h2", "pcr_6push", "pgr_h2_6push", "pgr_exact")
# the exact PGR where nc <= 10, in two programs: grasps padded to 6 contacts, and to 10
EXACT_NC = (6, 10)
# Ferrari-Canny L-infinity with 4-edge cones where nc <= 10 (as the exact PGR): ~3 s a grasp
# at nc = 10, 10-150 s at 11-16
LINF_EDGES, LINF_MAX_NC = 4, 10
LABELS = ("force", "torque", "success", "weakest", "unstable")
# a stored grasp: its specification and the closed state (hand joints, object pose)
STORED = ("i", "hand", "shape", "size", "mesh", "mass", "pos", "quat", "effort", "closed",
          "reason", "qpos", "object_pose")
# object meshes of the robosuite wheel (pip install --no-deps robosuite), each scaled to a
# random bounding radius
MESHES = ("bottle", "bread", "can", "cereal", "lemon", "milk")
MESH_RADIUS = (0.02, 0.045)  # m


def mesh_file(name: str) -> str:
    """The path of robosuite's object mesh ``name`` (an STL), without importing robosuite."""
    import importlib.metadata

    try:
        dist = importlib.metadata.distribution("robosuite")
    except importlib.metadata.PackageNotFoundError:
        raise SystemExit("mesh objects need robosuite's object meshes: pip install --no-deps "
                         "robosuite (or pass --no-meshes)") from None
    path = pathlib.Path(dist.locate_file(f"robosuite/models/assets/objects/meshes/{name}.stl"))
    if not path.is_file():
        raise SystemExit(f"mesh objects: {path} is missing from the robosuite install")
    return str(path)


def sample(i: int, seed: int, hands, meshes: bool = True) -> dict:
    """The i-th grasp's specification, from its own seed; ``meshes``: a quarter of the objects
    are robosuite meshes (:data:`MESHES`)."""
    from jaxgrasp import mujoco as jgm

    rng = np.random.default_rng([seed, i])
    hand = hands[i % len(hands)]
    shape = ("sphere", "box", "cylinder", "mesh")[rng.integers(4 if meshes else 3)]
    mesh = path = None
    if shape == "mesh":
        mesh = MESHES[rng.integers(len(MESHES))]
        path = mesh_file(mesh)
        unit = jgm.bounding_radius(jgm.GraspObject("mesh", (1.0,), mesh=path))
        size = [rng.uniform(*MESH_RADIUS) / unit]
    elif shape == "sphere":
        size = [rng.uniform(0.015, 0.035)]
    elif shape == "box":
        size = list(rng.uniform(0.012, 0.03, 3))
    else:
        size = [rng.uniform(0.012, 0.03), rng.uniform(0.02, 0.05)]
    q = rng.standard_normal(4)
    pos = np.asarray(HANDS[hand]["pos"]) + rng.uniform(-0.015, 0.015, 3)
    if HANDS[hand]["face"] is not None:  # the offset along the palm normal: away from it
        radius = jgm.bounding_radius(jgm.GraspObject(shape, tuple(size), mesh=path))
        pos[1] = HANDS[hand]["face"] + radius + CLEARANCE + rng.uniform(0.0, 0.015)
    return dict(i=i, hand=hand, shape=shape, size=[float(s) for s in size], mesh=mesh,
                mass=float(np.exp(rng.uniform(np.log(0.02), np.log(0.5)))),
                pos=[float(p) for p in pos],
                quat=[float(x) for x in q / np.linalg.norm(q)],
                effort=float(rng.uniform(0.3, 1.0)))


_HANDS: dict = {}


def _hand(name, effort):
    import dataclasses

    from jaxgrasp import mujoco as jgm

    if name not in _HANDS:
        _HANDS[name] = jgm.load_hand(name)
    h = _HANDS[name]
    # torque motors close all the way and squeeze with effort x their closing torque;
    # position servos drive effort of the way from rest to their closing targets
    return dataclasses.replace(h, close_effort=h.close_effort * effort,
                               close_target=np.where(h.position_servos, h.close_target * effort,
                                                     h.close_target))


def _obj(spec):
    from jaxgrasp import mujoco as jgm

    mesh = spec.get("mesh")
    return jgm.GraspObject(spec["shape"], tuple(spec["size"]), mass=spec["mass"],
                           mesh=None if mesh is None else mesh_file(mesh),
                           pos=tuple(spec["pos"]), quat=tuple(spec["quat"]))


def simulate(spec: dict) -> dict:
    """Close the hand (a worker process): the stored grasp and its physics labels."""
    from jaxgrasp import mujoco as jgm

    hand, obj = _hand(spec["hand"], spec["effort"]), _obj(spec)
    kw = HANDS[spec["hand"]]
    out = dict(spec)
    try:
        model, data, oid, info = jgm.simulate_grasp(
            hand, obj, gravity=kw["gravity"], gravity_frame=kw["gravity_frame"],
            weightless_closing=kw["weightless_closing"])
        out.update(closed=info.held, reason=info.reason, qpos=info.qpos.tolist(),
                   object_pose=info.object_pose.tolist())
        out.update(label(spec, out))
    except (ValueError, RuntimeError) as err:
        out.update(closed=False, reason=f"error: {err}")
    return out


def relabel(stored: dict) -> dict:
    """The physics labels of a stored grasp (a worker process)."""
    out = dict(stored)
    if "qpos" in stored:
        out.update(label(stored, stored))
    return out


def label(spec, stored):
    from jaxgrasp import mujoco as jgm

    hand, obj = _hand(spec["hand"], spec["effort"]), _obj(spec)
    levels = jgm.hold_levels(hand, obj, stored["object_pose"], stored["qpos"])
    return dict(force=levels.force.tolist(), torque=levels.torque.tolist(),
                success=levels.success, weakest=levels.weakest, unstable=levels.unstable)


def grasps_of(rows, only=None, pool=None, **replay):
    """The stored grasps read back: [(row index, Grasp)] for those with >= 2 contacts, of
    the row indices ``only`` (default all), in ``pool`` (an executor; default this process);
    ``replay``: options of ``grasps_from_qpos``, e.g. ``default_joint_stiffness``, a callable
    standing for its value for the SimHand."""
    todo = [k for k, r in enumerate(rows) if "qpos" in r and (only is None or k in only)]
    mapper = functools.partial(pool.map, chunksize=8) if pool is not None else map
    out = []
    for k, g in zip(todo, mapper(replay_row, [rows[k] for k in todo],
                                 [replay] * len(todo))):
        rows[k]["nc"] = 0 if g is None else int(g.nc)
        if g is not None and g.nc >= 2:
            out.append((k, g))
    return out


def replay_row(r, replay):
    """One stored grasp read back (a worker process): a Grasp of NumPy arrays, or None."""
    import jax

    from jaxgrasp import mujoco as jgm

    kw = HANDS[r["hand"]]
    hand = _hand(r["hand"], r["effort"])
    opts = {o: v(hand) if callable(v) else v for o, v in replay.items()}
    g, _ = jgm.grasps_from_qpos(hand, _obj(r), r["object_pose"], r["qpos"],
                                gravity=kw["gravity"], gravity_frame=kw["gravity_frame"], **opts)
    return None if g is None else jax.tree_util.tree_map(np.asarray, g)


def fmax_of(name, effort) -> float:
    """A fingertip force limit (N) from the hand's actuator limits over ``LEVER``."""
    h = _hand(name, effort)
    m = h.model
    limited = m.actuator_forcelimited.astype(bool)
    servo = np.abs(m.actuator_forcerange[:, 1])[limited]
    torque = np.median(servo) if servo.size else float(np.median(h.close_effort))
    return float(torque) / LEVER


# a status that is a true result: the optimum, or quality 0 by definition (rank G < 6)
SOUND = ("CONVERGED", "INFEASIBLE")


def hand_problem(rows, sel, *, nc=None, fmax_scale=1.0, fmin_scale=1.0,
                 contact_stiffness=None, **params):
    """One hand's grasps ``sel`` ([(row index, Grasp)]) as one batch: (Grasp, contact mask,
    QualityParams), the baseline's parameters changed by the arguments (mu 1 as in the
    simulation, fmin 0.01 weight, fmax from the actuators, ``params``: k); ``nc``: pad to
    this many contacts (``jaxgrasp.stack``)."""
    import jax.numpy as jnp

    import jaxgrasp as jg

    batch, mask = jg.stack([g for _, g in sel], nc=nc)
    if contact_stiffness is not None:
        batch = batch.replace(contact_stiffness=jnp.full_like(batch.contact_stiffness,
                                                              contact_stiffness))
    hand = rows[sel[0][0]]["hand"]
    fmax = np.array([fmax_of(hand, rows[k]["effort"]) for k, _ in sel]) * fmax_scale
    weight = np.array([rows[k]["mass"] * 9.81 for k, _ in sel])
    return batch, mask, jg.QualityParams(mu=1.0, fmin=0.01 * fmin_scale * weight[:, None],
                                         fmax=fmax[:, None], **params)


def robustness(batch, mask, params, convention="paper", pushes=False):
    """{measure: (values, status names)} of PCR and PGR (H2, h = 3) with the object's
    weight as the external wrench; with ``pushes`` also ``pcr_6push`` and ``pgr_h2_6push``,
    the worst value over the label's six pushes (w = the weight's magnitude along each of
    ``jaxgrasp.mujoco.DIRECTIONS``, zero moment), with the status of that worst, or the first
    unsound one in that order."""
    import jax.numpy as jnp

    import jaxgrasp as jg
    from jaxgrasp import mujoco as jgm

    def both(b):
        kw = dict(convention=convention, contact_mask=mask)
        return {"pcr": jg.pcr(b, params, **kw),
                "pgr_h2": jg.pgr(b, params, method="h2", h=3, **kw)}

    def unpack(r):
        return (np.asarray(r.value, float),
                np.array([jg.Status(int(x)).name for x in np.asarray(r.status)]))

    out = {m: unpack(r) for m, r in both(batch).items()}
    if pushes:
        w = np.asarray(batch.w, float)
        weight = np.linalg.norm(w[:, :3], axis=1)
        each = {"pcr": [], "pgr_h2": []}
        for direction in jgm.DIRECTIONS:
            wd = np.zeros_like(w)
            wd[:, :3] = weight[:, None] * direction
            for m, r in both(batch.replace(w=jnp.asarray(wd))).items():
                each[m].append(unpack(r))
        for m, per in each.items():
            v = np.stack([x for x, _ in per])
            st = np.stack([x for _, x in per])
            cols = np.arange(v.shape[1])
            unsound = ~np.isin(st, SOUND)
            status = np.where(unsound.any(axis=0), st[unsound.argmax(axis=0), cols],
                              st[v.argmin(axis=0), cols])
            out[f"{m}_6push"] = (v.min(axis=0), status)
    return out


def score(rows, exact_nc=EXACT_NC, pool=None, progress=print):
    """Every measure of every stored grasp with >= 2 contacts (in place): the values, and
    ``status[measure]`` for the robustness measures; the exact PGR where nc <=
    ``exact_nc[-1]``, one program per entry of ``exact_nc``. Ferrari-Canny L-infinity runs in
    ``pool`` (an executor; default this process) while this process scores the rest."""
    import jaxgrasp as jg
    from jaxgrasp import measures

    pairs = grasps_of(rows, pool=pool)
    _REPLAYED["baseline"] = pairs
    # the largest first: the longest jobs start while the others fill in
    linf_todo = [(k, g) for k, g in sorted(pairs, key=lambda p: -p[1].nc)
                 if g.nc <= LINF_MAX_NC]
    linf = {k: pool.submit(fc_linf, g) for k, g in linf_todo} if pool is not None else {}

    def one_hand(name):
        t0 = time.perf_counter()
        sel = [(k, g) for k, g in pairs if rows[k]["hand"] == name]
        batch, mask, params = hand_problem(rows, sel)
        res = robustness(batch, mask, params, pushes=True)
        exact = (np.full(len(sel), np.nan), np.full(len(sel), "", dtype=object))
        for lo, hi in zip((0, *exact_nc), exact_nc):
            group = [j for j, (k, g) in enumerate(sel) if lo < g.nc <= hi]
            if group:
                b, m, p = hand_problem(rows, [sel[j] for j in group], nc=hi)
                r = jg.pgr(b, p, method="exact", contact_mask=m)
                exact[0][group] = np.asarray(r.value, float)
                exact[1][group] = [jg.Status(int(x)).name for x in np.asarray(r.status)]
        res["pgr_exact"] = exact
        vals = {m: v for m, (v, _) in res.items()}
        vals["fc_l1"] = np.asarray(measures.ferrari_canny(batch, 1.0, norm="L1",
                                                          contact_mask=mask), float)
        vals["sigma_min_G"] = np.asarray(measures.sigma_min_G(batch, contact_mask=mask))
        vals["isotropy"] = np.asarray(measures.isotropy_index(batch, contact_mask=mask))
        vals["ellipsoid_volume"] = np.asarray(measures.wrench_ellipsoid_volume(
            batch, contact_mask=mask))
        for j, (k, g) in enumerate(sel):
            rows[k].update({m: float(v[j]) for m, v in vals.items()})
            rows[k]["status"] = {m: str(st[j]) for m, (_, st) in res.items() if st[j]}
        return f"scored {len(sel)} {name} grasps in {time.perf_counter() - t0:.1f} s"

    for line in by_hand(one_hand, sorted({rows[k]["hand"] for k, _ in pairs})):
        progress(line)
    t0 = time.perf_counter()
    linf = ({k: job.result() for k, job in linf.items()} if pool is not None else
            {k: fc_linf(g) for k, g in linf_todo})
    for k, _ in pairs:
        rows[k]["fc_linf"] = linf.get(k, float("nan"))
    progress(f"Ferrari-Canny L-infinity: waited {time.perf_counter() - t0:.1f} s for it")


# hands scored at once, each in a thread of this process: JAX compiles and runs without the
# GIL, and one hand's programs keep about one core busy
HAND_THREADS = 2


def by_hand(fn, names):
    """``fn(name)`` for each hand, ``HAND_THREADS`` at a time; the results in ``names``'
    order (each hand's results depend on its own grasps only)."""
    with concurrent.futures.ThreadPoolExecutor(HAND_THREADS) as threads:
        return list(threads.map(fn, names))


def fc_linf(grasp) -> float:
    """Ferrari-Canny L-infinity, mu 1 and ``LINF_EDGES``-edge cones (a worker process)."""
    from jaxgrasp import measures

    return float(measures.ferrari_canny(grasp, 1.0, norm="Linf", n_edges=LINF_EDGES))


def _identity(hand):
    return np.eye(hand.nq)


# model choices, each changing one thing of the baseline (k = 1e-3 N, fmax = actuator limit
# over LEVER, fmin 0.01 weight, contact stiffness 1000 N/m, the model's servo gains as Kq
# and 1 N m/rad for joints the model leaves without stiffness, S from the actuation, the
# paper's convention, the weight as the external wrench): (name, QualityParams changes,
# replay options of grasps_from_qpos (a callable: of the SimHand), convention)
VARIANTS = (
    ("k = 1e-1 N", {"k": 1e-1}, {}, "paper"),
    ("fmax / 5", {"fmax_scale": 0.2}, {}, "paper"),
    ("fmax x 5", {"fmax_scale": 5.0}, {}, "paper"),
    ("fmin = 0.1 weight", {"fmin_scale": 10.0}, {}, "paper"),
    ("contact stiffness 100 N/m", {"contact_stiffness": 100.0}, {}, "paper"),
    ("contact stiffness 10^4 N/m", {"contact_stiffness": 1e4}, {}, "paper"),
    ("unservoed joints 0.1 N m/rad", {}, {"default_joint_stiffness": 0.1}, "paper"),
    ("Kq = identity (no servo gains)", {}, {"Kq": _identity}, "paper"),
    ("S = identity (every joint actuated)", {}, {"S": _identity}, "paper"),
    ("SynGrasp's convention", {}, {}, "syngrasp"),
)


_REPLAYED: dict = {}  # variant name -> the scored grasps read back with its replay options


def subsample(rows, per_hand, seed):
    """Up to ``per_hand`` scored grasps of each hand (seeded): the model-choice table's set."""
    rng = np.random.default_rng(seed + 2)
    keep = []
    for name in HANDS:
        idx = [k for k, r in enumerate(rows) if r["hand"] == name and "pcr" in r]
        if len(idx) > per_hand:
            idx = sorted(rng.choice(idx, per_hand, replace=False).tolist())
        keep += idx
    return set(keep)


def variant_values(rows, variant, keep, pool=None):
    """PCR and PGR (H2, h = 3) of the grasps ``keep`` (row indices) under one model choice:
    {measure: (row indices, values)}. Each hand's batch is the baseline's (every scored
    grasp, the same padding) with the grasps outside ``keep`` masked off, so that a choice
    that keeps the shapes (all but S; the convention is data of the programs) reuses the
    baseline's programs; a replay that changes nz (S) gets a batch of ``keep`` alone."""
    name, pchange, replay, convention = variant
    if name not in _REPLAYED:
        _REPLAYED[name] = dict(grasps_of(rows, keep, pool, **replay)) if replay else {}
    changed = _REPLAYED[name]

    def one_hand(hand):
        base = [(k, g) for k, g in _REPLAYED["baseline"] if rows[k]["hand"] == hand]
        sel = [(k, changed.get(k, g)) for k, g in base if not replay or k not in keep
               or k in changed]
        if {g.nz for _, g in sel} != {base[0][1].nz}:
            sel = [(k, g) for k, g in sel if k in keep]
        batch, mask, params = hand_problem(rows, sel, nc=max(g.nc for _, g in base),
                                           **pchange)
        on = np.array([k in keep for k, _ in sel])
        return [k for k, _ in sel if k in keep], {
            m: v[on] for m, (v, _) in robustness(batch, mask & on[:, None], params,
                                                 convention).items()}

    out = {"pcr": ([], []), "pgr_h2": ([], [])}
    for ks, vals in by_hand(one_hand, sorted({rows[k]["hand"] for k in keep})):
        for m, v in vals.items():
            out[m][0].extend(ks)
            out[m][1].extend(v.tolist())
    return out


def variants_table(rows, reps, seed, per_hand, pool=None, progress=print):
    """ROC AUC of PCR and PGR (H2) under each model choice, on :func:`subsample`'s grasps;
    the baseline and the six-push worst case are the scored values of the same grasps."""
    rng = np.random.default_rng(seed + 1)
    keep = subsample(rows, per_hand, seed)
    idx = sorted(keep)

    def scored(suffix):
        return lambda: {m: (idx, [rows[k][m + suffix] for k in idx]) for m in ("pcr", "pgr_h2")}

    runs = [("baseline", scored("")), ("task wrench: the six pushes, worst", scored("_6push")),
            *((v[0], functools.partial(variant_values, rows, v, keep, pool)) for v in VARIANTS)]
    table = []
    for name, values in runs:
        t0 = time.perf_counter()
        vals = values()
        for m, (ks, v) in vals.items():
            ok = np.array([rows[k]["success"] for k in ks], bool)
            hands = np.array([rows[k]["hand"] for k in ks])
            v = np.asarray(v)
            entry = dict(variant=name, measure=m, n=len(ks))
            for group in ("all", *HANDS):
                sel = np.ones(len(v), bool) if group == "all" else hands == group
                entry[group] = (with_interval(auc, v[sel], ok[sel], rng, reps) if sel.any()
                                else (np.nan, np.nan, np.nan))
            table.append(entry)
        progress(f"variant {name}: {time.perf_counter() - t0:.1f} s")
    return table


def auc(score_, label_):
    """ROC AUC, P(score of a success > score of a failure) with ties counted half, of each
    row of ``score_`` and ``label_`` (a float for 1-D inputs; NaN without both classes)."""
    from scipy.stats import rankdata

    s, pos = np.atleast_2d(score_), np.atleast_2d(np.asarray(label_, bool))
    n1 = pos.sum(axis=1)
    n0 = pos.shape[1] - n1
    r = rankdata(s, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where((n1 > 0) & (n0 > 0),
                       ((r * pos).sum(axis=1) - n1 * (n1 + 1) / 2) / (n1 * n0), np.nan)
    return float(out[0]) if np.ndim(score_) == 1 else out


def spearman(x, y):
    """Spearman rho of each row of ``x`` and ``y`` (a float for 1-D inputs; NaN for fewer
    than 3 grasps or a constant row)."""
    from scipy.stats import rankdata

    rx, ry = (rankdata(np.atleast_2d(v), axis=1) for v in (x, y))
    rx, ry = rx - rx.mean(axis=1, keepdims=True), ry - ry.mean(axis=1, keepdims=True)
    den = np.sqrt((rx * rx).sum(axis=1) * (ry * ry).sum(axis=1))
    ok = (rx.shape[1] >= 3) & (np.ptp(np.atleast_2d(x), axis=1) > 0) & (
        np.ptp(np.atleast_2d(y), axis=1) > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(ok, (rx * ry).sum(axis=1) / den, np.nan)
    return float(out[0]) if np.ndim(x) == 1 else out


def with_interval(fn, x, y, rng, reps=1000):
    """fn(x, y) and the bootstrap 95 % percentile interval over resampled grasps (``fn`` of
    row-stacked resamples, one row per resample)."""
    x, y = np.asarray(x), np.asarray(y)
    if len(x) < 2:
        return float("nan"), float("nan"), float("nan")
    value = fn(x, y)
    idx = rng.integers(len(x), size=(reps, len(x)))
    boot = fn(x[idx], y[idx])
    boot = boot[np.isfinite(boot)]
    lo, hi = (np.percentile(boot, [2.5, 97.5]) if boot.size else (np.nan, np.nan))
    return value, float(lo), float(hi)


def torque_labels(r):
    """The second label set: (holds 1 unit in all six torque directions, weakest level)."""
    return bool(min(r["torque"]) >= 1.0), float(min(r["torque"]))


def report(rows, out, reps, seed, elapsed, variants=()):
    """sim_success.{md,csv,png}; returns the summary table rows (label "force": the binary
    success and the weakest force level; "torque": the same for the torque pushes)."""
    scored = [r for r in rows if "pcr" in r]
    groups = {"all": scored}
    for name in HANDS:
        sel = [r for r in scored if r["hand"] == name]
        if sel:
            groups[name] = sel
    rng = np.random.default_rng(seed)
    table = []
    for label in ("force", "torque"):
        for gname, sel in groups.items():
            if label == "force":
                ok = np.array([r["success"] for r in sel], bool)
                weakest = np.array([r["weakest"] for r in sel])
            else:
                ok, weakest = (np.array(x) for x in zip(*map(torque_labels, sel)))
            for m in MEASURES:
                v = np.array([r.get(m, np.nan) for r in sel], float)
                keep = np.isfinite(v)
                a = with_interval(auc, v[keep], ok[keep], rng, reps)
                s = with_interval(spearman, v[keep], weakest[keep], rng, reps)
                table.append(dict(label=label, group=gname, measure=m, n=int(keep.sum()),
                                  success=float(ok[keep].mean()) if keep.any() else np.nan,
                                  auc=a, spearman=s))
    _write_csv(scored, out / "sim_success.csv")
    _write_md(rows, scored, table, variants, out / "sim_success.md", elapsed)
    _plot(scored, out / "sim_success.png")
    return table


def _write_csv(scored, path):
    from jaxgrasp import mujoco as jgm

    # nc is a measure too (MEASURES: its AUC), written once, after effort
    measures = [m for m in MEASURES if m != "nc"]
    fields = ["i", "hand", "shape", "size", "mass", "effort", "nc", *measures,
              *[f"{m}_status" for m in WITH_STATUS], "success", "weakest",
              *[f"force{d}" for d in jgm.DIRECTION_NAMES],
              *[f"torque{d}" for d in jgm.DIRECTION_NAMES], "unstable"]
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for r in scored:
            w.writerow([r["i"], r["hand"], r.get("mesh") or r["shape"],
                        " ".join(f"{s:.4f}" for s in r["size"]), f"{r['mass']:.4f}",
                        f"{r['effort']:.3f}", r["nc"],
                        *[f"{r[m]:.6g}" for m in measures],
                        *[r["status"].get(m, "") for m in WITH_STATUS], int(r["success"]),
                        f"{r['weakest']:.4g}", *[f"{x:.4g}" for x in r["force"]],
                        *[f"{x:.4g}" for x in r["torque"]], r["unstable"]])
    os.replace(tmp, path)


def _fmt(t):
    v, lo, hi = t
    return "—" if not np.isfinite(v) else f"{v:.3f} [{lo:.3f}, {hi:.3f}]"


def _write_md(rows, scored, table, variants, path, elapsed):
    from collections import Counter

    lines = ["# Grasp measures against physics labels", "",
             f"{len(rows)} sampled grasps, {len(scored)} closed with >= 2 contacts and "
             f"scored; success (holds 1 weight in all six force directions): "
             f"{np.mean([r['success'] for r in scored]):.1%}; holds 1 unit in all six torque "
             f"directions: {np.mean([torque_labels(r)[0] for r in scored]):.1%}. Run time "
             f"{elapsed:.0f} s.", ""]
    why = Counter(r.get("reason") or ("< 2 contacts" if "qpos" in r else "")
                  for r in rows if "pcr" not in r)
    lines += ["Not scored: " + ", ".join(f"{k or 'held, < 2 contacts'}: {v}"
                                           for k, v in why.most_common()), ""]
    lines += ["Statuses (" + ", ".join(SOUND) + " are true results): " + "; ".join(
        f"{m}: " + ", ".join(f"{k} {v}" for k, v in sorted(Counter(
            r["status"][m] for r in scored if m in r["status"]).items()))
        for m in WITH_STATUS), ""]
    for label, title in (("force", "holds 1 weight in all six force directions; rho with "
                          "the weakest force level"),
                         ("torque", "holds 1 weight x bounding radius about all six torque "
                          "directions; rho with the weakest torque level")):
        lines += [f"## Label: {title}", "",
                  "| group | measure | n | success | ROC AUC [95 % CI] | Spearman rho "
                  "[95 % CI] |", "|---|---|---|---|---|---|"]
        for t in table:
            if t["label"] == label:
                lines.append(f"| {t['group']} | {t['measure']} | {t['n']} | "
                             f"{t['success']:.2f} | {_fmt(t['auc'])} | {_fmt(t['spearman'])} |")
        lines.append("")
    if variants:
        lines += [f"## Model choices: ROC AUC of PCR and PGR (H2) for the force label, on "
                  f"{variants[0]['n']} of the scored grasps", "",
                  "| choice | measure | " + " | ".join(("all", *HANDS)) + " |",
                  "|---|---|" + "---|" * (1 + len(HANDS))]
        for t in variants:
            lines.append(f"| {t['variant']} | {t['measure']} | " + " | ".join(
                _fmt(t[g]) for g in ("all", *HANDS)) + " |")
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def _plot(scored, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 4, figsize=(14, 10))
    weakest = np.array([r["weakest"] for r in scored])
    hands = [r["hand"] for r in scored]
    for ax, m in zip(axes.flat, MEASURES):
        v = np.array([r[m] for r in scored], float)
        for name in HANDS:
            sel = np.array([h == name for h in hands]) & np.isfinite(v)
            if sel.any():
                ax.scatter(v[sel], weakest[sel], s=6, alpha=0.5, label=name)
        ax.set_xlabel(m)
        ax.set_ylabel("weakest level held (weights)")
        if m not in ("nc", "isotropy"):
            ax.set_xscale("symlog", linthresh=1e-3)
    axes.flat[0].legend(fontsize=8)
    for ax in axes.flat[len(MEASURES):]:
        ax.set_visible(False)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _init_worker():
    import jaxgrasp

    jaxgrasp.setup(cpu_devices=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000, help="grasps to sample")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 24 grasps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=max(1, len(os.sched_getaffinity(0))))
    ap.add_argument("--hands", nargs="+", default=list(HANDS), choices=list(HANDS))
    ap.add_argument("--no-meshes", action="store_true",
                    help="primitives only (no robosuite object meshes)")
    ap.add_argument("--bootstrap", type=int, default=1000)
    ap.add_argument("--variant-grasps", type=int, default=300,
                    help="scored grasps per hand (seeded) in the model-choice table")
    ap.add_argument("--out", type=pathlib.Path, default=HERE / "results")
    ap.add_argument("--stored", type=pathlib.Path, default=None,
                    help="score the stored grasps of this sim_success_grasps.json (with its "
                         "labels) instead of simulating new ones")
    ap.add_argument("--relabel", action="store_true",
                    help="with --stored: simulate the physics labels again")
    args = ap.parse_args(argv)
    if args.n < 1 or args.workers < 1 or args.variant_grasps < 1:
        ap.error("--n, --workers and --variant-grasps: expected positive integers")
    if args.relabel and not args.stored:
        ap.error("--relabel: only with --stored FILE")
    if args.stored and not args.stored.is_file():
        ap.error(f"--stored: no file {args.stored}")
    import jaxgrasp

    jaxgrasp.setup()
    if args.quick:
        jaxgrasp.enable_compilation_cache()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    # one BLAS thread per worker: the workers and this process share the cores
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=ctx,
                                                initializer=_init_worker) as pool:
        if args.stored:
            rows = json.loads(args.stored.read_text())
            if args.relabel:
                rows = list(pool.map(relabel, rows, chunksize=4))
        else:
            n = 24 if args.quick else args.n
            specs = [sample(i, args.seed, args.hands, not args.no_meshes) for i in range(n)]
            rows = list(pool.map(simulate, specs, chunksize=4))
        print(f"simulated and labelled {len(rows)} grasps in {time.perf_counter() - t0:.0f} s",
              flush=True)
        tmp = args.out / "sim_success_grasps.json.tmp"
        tmp.write_text(json.dumps([{k: r[k] for k in STORED + LABELS if k in r} for r in rows]))
        os.replace(tmp, args.out / "sim_success_grasps.json")
        score(rows, EXACT_NC[:1] if args.quick else EXACT_NC, pool)  # --quick: one exact
        variants = () if args.quick else variants_table(rows, args.bootstrap, args.seed,
                                                        args.variant_grasps, pool)
    table = report(rows, args.out, args.bootstrap, args.seed, time.perf_counter() - t0,
                   variants)
    for t in table:
        if t["group"] == "all" and t["label"] == "force":
            print(f"{t['measure']:18s} AUC {_fmt(t['auc'])}  rho {_fmt(t['spearman'])}")


if __name__ == "__main__":
    main()
