"""From a score to a squeeze, in simulation: every grasp of the datasets replayed under five
squeezes, to see whether the forces PGR proposes hold more grasps than the dataset's own.

    python benchmarks/squeeze.py --dexgraspbench PATH [--dexgraspnet PATH] --out DIR \\
        [--limit N] [--workers K] [--quick]

The kinds (``squeeze`` column):

- ``dataset``: the dataset's own squeeze (DexGraspBench's ``squeeze_qpos``; DexGraspNet's
  pressed posture);
- ``none``: hold at the grasp posture;
- ``pgr``: :func:`jaxgrasp.mujoco.squeeze_controls` of :func:`jaxgrasp.squeeze` of PGR's
  optimum (exact up to ``EXACT_MAX_NC`` contacts, H2 above);
- ``pcr``: the same from PCR's optimum (every contact attached);
- ``uniform``: PGR's total normal force spread evenly over the contacts along their
  normals, commanded the same way (the least-squares command, all contacts attached): how
  much against how.

Every kind runs the dataset's protocol (DexGraspBench's: the pregrasp, the grasp, then the
squeeze stage interpolates to the kind's controls; DexGraspNet's six trials under the
kind's controls). Writes ``DIR/squeeze.csv`` (one row per grasp and kind), ``DIR/squeeze.md``
(success per kind and per object, the paired differences with 95 % bootstrap intervals, and
the model against the simulator: the settled contact forces beside the commanded lambda*)
and ``DIR/squeeze.png`` (success by kind; the distribution of PGR's force error). ``--quick``
runs 3 grasps of each dataset; ``--scales F,...`` adds PGR's command scaled by F (kinds
``pgr_xF``, a diagnostic); ``--replot`` writes the report and figure again from the table.
docs/squeeze.md.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import multiprocessing
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _prediction  # noqa: E402
import datasets as bd  # noqa: E402  (benchmarks/datasets.py: readers, scenes, margins)

KINDS = ("dataset", "none", "pgr", "pcr", "uniform")
#: exact PGR up to this many contacts (3^9 configurations a grasp), H2 above, as in the
#: committed run of benchmarks/datasets.py
EXACT_MAX_NC = 9
#: N, the least normal force a contact is planned with: a tenth of DexGraspBench's push
#: (10 x 0.1 kg), fixed before any result was seen
FMIN = 0.1
QUICK = 3
COLUMNS = ("dataset", "grasp", "object", "index", "squeeze", "success", "reason", "nc",
           "states", "quality", "status", "residual", "normal_force", "n_clipped",
           "n_force_limited", "force_error", "displacement", "rotation")


def _contacts(task):
    """Worker: per row, the grasp arrays at the grasp posture (w = 0: DexGraspBench runs
    without gravity and pushes in six directions) and each contact's force limit from the
    actuators (:func:`jaxgrasp.mujoco.contact_fmax`)."""
    from jaxgrasp.mujoco import _datasets as D
    from jaxgrasp.mujoco._squeeze import contact_fmax

    name, rows = task
    gs = bd._SETS[name]
    out = []
    for i in rows:
        scene = bd._scene(name, gs, i)
        D.set_state(scene, gs.wrist_pose["grasp"][i], gs.postures["grasp"][i],
                    gs.object_pose[i])
        arrays, bodies, _, _ = D.grasp_arrays(scene, margin=bd.MARGIN)
        if arrays is None or len(arrays["points"]) < 2:
            out.append(dict(i=i, arrays=None))
            continue
        arrays["w"] = np.zeros(6)
        fmax = contact_fmax(scene, gs.postures["grasp"][i], arrays)
        out.append(dict(i=i, arrays=arrays, bodies=bodies, fmax=np.minimum(fmax, 1e3)))
    return name, out


def _replays(task):
    """Worker: one row under every kind: success, clipping, and the settled forces."""
    from jaxgrasp.mujoco import _datasets as D
    from jaxgrasp.mujoco._squeeze import body_contact_forces, squeeze_controls

    name, items = task
    gs = bd._SETS[name]
    out = []
    for it in items:
        i = it["i"]
        scene = bd._scene(name, gs, i)
        res = {}
        for kind in it["kinds"]:
            sq = it["squeeze"].get(kind)
            if kind.startswith("pgr_x") and it["squeeze"].get("pgr") is not None:
                f, base = float(kind[5:]), it["squeeze"]["pgr"]
                sq = dataclasses.replace(base, dq=f * base.dq, tau=f * base.tau,
                                         dz=f * base.dz, lam=f * base.lam)
            ctrl, clipped, limited, settled = None, 0, 0, {}
            if kind == "none":
                ctrl = scene.ctrl_map @ np.asarray(gs.postures["grasp"][i], float)
            elif kind != "dataset":
                if sq is None:
                    res[kind] = None
                    continue
                c = squeeze_controls(scene, gs.postures["grasp"][i], sq)
                ctrl, clipped, limited = c.ctrl, c.n_clipped, c.n_force_limited

            def keep(s, settled=settled):
                settled.update(body_contact_forces(s))

            if name == "dexgraspbench":
                wrist = {s: gs.wrist_pose[s][i] for s in gs.stages}
                post = {s: gs.postures[s][i] for s in gs.stages}
                if kind != "dataset":  # the squeeze stage: the grasp's wrist, our controls
                    wrist["squeeze"], post["squeeze"] = wrist["grasp"], post["grasp"]
                rep = D.bench_replay(scene, wrist, post, gs.object_pose[i],
                                     squeeze_ctrl=ctrl, on_settled=keep)
            else:
                from jaxgrasp.mujoco import _dexgraspnet as N

                rep = N.dexgraspnet_replay(scene, gs.wrist_pose["grasp"][i],
                                           gs.postures["grasp"][i], gs.object_pose[i],
                                           squeeze_ctrl=ctrl, on_settled=keep)
            err = np.nan
            if sq is not None and (kind in ("pgr", "pcr") or kind.startswith("pgr_x")):
                err = _force_error(it["bodies"], np.asarray(sq.lam), settled)
            res[kind] = dict(success=int(rep.success), reason=rep.reason,
                             displacement=rep.displacement, rotation=rep.rotation,
                             n_clipped=clipped, n_force_limited=limited, force_error=err)
        out.append(dict(i=i, res=res))
    return name, out


def _force_error(bodies, lam, settled) -> float:
    """``|F_sim - lam*| / |lam*|`` over the grasp's contact bodies and any other body the
    simulator finds touching (lam* = 0 there)."""
    want = {b: lam[3 * k: 3 * k + 3] for k, b in enumerate(bodies)}
    names = sorted(set(want) | set(settled))
    a = np.concatenate([want.get(b, np.zeros(3)) for b in names])
    s = np.concatenate([settled.get(b, np.zeros(3)) for b in names])
    scale = np.linalg.norm(a)
    return float(np.linalg.norm(s - a) / scale) if scale > 0 else np.nan


def _tasks(sets, rows_of, size=10):
    tasks = []
    for name, gs in sets.items():
        rows = rows_of(name, gs)
        for c in range(0, len(rows), size):
            tasks.append((name, rows[c: c + size]))
    return tasks


def _pool(specs, workers):
    ctx = multiprocessing.get_context("spawn")
    return cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=bd._worker_init,
                                  initargs=(specs,))


def plan(found):
    """Score each dataset's grasps in batched calls and build every kind's Squeeze:
    ``{(dataset, row): {kind: Squeeze row}}`` plus the per-row PGR facts."""
    import jaxgrasp as jg

    out, facts = {}, {}
    for name, items in found.items():
        items = [it for it in items if it["arrays"] is not None]
        if not items:
            continue
        from jaxgrasp.mujoco import DEFAULT_CONTACT_STIFFNESS

        # the contact stiffness of every grasp taken from a scene (the squeeze's dz scales
        # with it; the measures' values barely depend on it)
        gs = [jg.make_grasp(**it["arrays"], contact_stiffness=DEFAULT_CONTACT_STIFFNESS)
              for it in items]
        nc = np.array([g.nc for g in gs])
        batch, mask = jg.stack(gs)
        n, width = len(gs), batch.nc
        fmax = np.full((n, width), 1e3)
        for k, it in enumerate(items):
            fmax[k, : nc[k]] = it["fmax"]
        params = jg.QualityParams(mu=bd.MU[name], fmin=FMIN, fmax=fmax)
        r_pcr = jg.pcr(batch, params, contact_mask=mask)
        r_h2 = jg.pgr(batch, params, method="h2", h=min(3, int(nc.min())), contact_mask=mask)
        exact = np.flatnonzero(nc <= EXACT_MAX_NC)
        r_pgr = jax_rows(r_h2)
        if exact.size:
            b, m = jg.stack([gs[k] for k in exact])
            sub = params.replace(fmax=fmax[exact][:, : b.nc])
            r_ex = jax_rows(jg.pgr(b, sub, method="exact", contact_mask=m, devices=1))
            for f in r_pgr:
                col = r_ex[f]
                if col.ndim == 2 and col.shape[1] != r_pgr[f].shape[1]:  # contacts padded
                    wide = np.zeros((exact.size, r_pgr[f].shape[1]), col.dtype)
                    if f == "states":
                        wide[:] = 3
                    wide[:, : col.shape[1]] = col
                    col = wide
                r_pgr[f][exact] = col
        r_pgr = jg.QualityResult(**{f: np.asarray(v) for f, v in r_pgr.items()})
        # uniform: PGR's total normal force, even along the normals, every contact attached
        normals = np.asarray(batch.normals)
        lam = np.asarray(r_pgr.lam).reshape(n, width, 3)
        total = np.einsum("nik,nik->n", lam, normals)
        real = np.asarray(mask)
        even = (total / nc)[:, None, None] * normals * real[..., None]
        r_uni = dataclasses.replace(r_pcr, lam=even.reshape(n, 3 * width))
        sqs = {kind: jg.squeeze(batch, r, params, contact_mask=mask)
               for kind, r in (("pgr", r_pgr), ("pcr", r_pcr), ("uniform", r_uni))}
        for k, it in enumerate(items):
            key = (name, it["i"])
            m_k = nc[k]
            out[key] = {}
            for kind, sq in sqs.items():
                row = _squeeze_row(sq, k, m_k)
                ok = int(row.status) in (jg.Status.CONVERGED, jg.Status.INEXACT)
                out[key][kind] = row if ok else None
            facts[key] = dict(nc=int(m_k),
                              pgr=(float(r_pgr.value[k]), jg.Status(int(r_pgr.status[k])).name,
                                   "".join(map(str, r_pgr.states[k][:m_k]))),
                              pcr=(float(np.asarray(r_pcr.value)[k]),
                                   jg.Status(int(np.asarray(r_pcr.status)[k])).name,
                                   "1" * int(m_k)),
                              squeeze={kind: (jg.Status(int(sq.status[k])).name,
                                              float(sq.residual[k]),
                                              float(np.einsum("ik,ik->", np.nan_to_num(
                                                  sq.lam[k].reshape(width, 3)), normals[k])))
                                       for kind, sq in sqs.items()})
    return out, facts


def jax_rows(r) -> dict:
    """A QualityResult's fields as writable NumPy arrays."""
    import dataclasses

    return {f.name: np.array(getattr(r, f.name)) for f in dataclasses.fields(r)}


def _squeeze_row(sq, k: int, nc: int):
    """Row k of a batched Squeeze, its contacts cut to the grasp's nc."""
    import jaxgrasp as jg

    return jg.Squeeze(dz=sq.dz[k], dq=sq.dq[k], tau=sq.tau[k], lam=sq.lam[k, : 3 * nc],
                      lam0=sq.lam0[k, : 3 * nc], residual=sq.residual[k], rank=sq.rank[k],
                      status=sq.status[k])


def _bar(total, what):
    from tqdm import tqdm

    return tqdm(total=total, desc=what, unit="grasp", file=sys.stderr, smoothing=0.1)


def paired(rows, kind, base="dataset", n_boot=2000, seed=0):
    """(mean of success[kind] - success[base] over the grasps both have, 95 % percentile
    bootstrap interval, grasps)."""
    by = {}
    for r in rows:
        if r.get("success") in (0, 1):
            by.setdefault(r["grasp"], {})[r["squeeze"]] = r["success"]
    d = np.array([v[kind] - v[base] for v in by.values() if kind in v and base in v], float)
    if d.size == 0:
        return np.nan, (np.nan, np.nan), 0
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(n_boot, d.size))].mean(1)
    return float(d.mean()), (float(np.quantile(means, 0.025)),
                             float(np.quantile(means, 0.975))), int(d.size)


def wilson(k, n):
    """The 95 % Wilson interval of k successes in n."""
    if n == 0:
        return np.nan, np.nan
    z, p = 1.96, k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, c - h), min(1.0, c + h)


def report(rows, datasets, n_boot, header, kinds=KINDS) -> str:
    lines = ["# From a score to a squeeze: replay success by squeeze", "", *header, ""]
    for name in datasets:
        rs = [r for r in rows if r["dataset"] == name]
        if not rs:
            continue
        lines += [f"## {name}", "", "| squeeze | grasps | held | rate (%) | 95 % interval |"
                  " clipped controls (mean) | force-limited actuators (mean) |",
                  "|---|---:|---:|---:|---|---:|---:|"]
        for kind in kinds:
            k = [r for r in rs if r["squeeze"] == kind and r.get("success") in (0, 1)]
            held = sum(r["success"] for r in k)
            lo, hi = wilson(held, len(k))
            clip = np.mean([r["n_clipped"] for r in k]) if k else np.nan
            lim = np.mean([r["n_force_limited"] for r in k]) if k else np.nan
            lines.append(f"| {kind} | {len(k)} | {held} | {100 * held / max(len(k), 1):.1f} | "
                         f"[{100 * lo:.1f}, {100 * hi:.1f}] | {clip:.2f} | {lim:.2f} |")
        lines += ["", "Paired differences in success (percentage points, the same grasps, "
                  f"95 % percentile bootstrap over grasps, {n_boot} resamples):", "",
                  "| kind - dataset | grasps | difference | 95 % interval |", "|---|---:|---:|---|"]
        for kind in kinds[1:]:
            m, (lo, hi), n = paired(rs, kind, n_boot=n_boot)
            lines.append(f"| {kind} - dataset | {n} | {100 * m:+.1f} | "
                         f"[{100 * lo:+.1f}, {100 * hi:+.1f}] |")
        m, (lo, hi), n = paired(rs, "pgr", base="uniform", n_boot=n_boot)
        lines.append(f"| pgr - uniform | {n} | {100 * m:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] |")
        lines += ["", "Success per object:", "", "| object | " + " | ".join(kinds) + " |",
                  "|---|" + "---:|" * len(kinds)]
        for obj in dict.fromkeys(r["object"] for r in rs):
            cells = []
            for kind in kinds:
                k = [r for r in rs if r["object"] == obj and r["squeeze"] == kind
                     and r.get("success") in (0, 1)]
                cells.append(f"{sum(r['success'] for r in k)}/{len(k)}")
            lines.append(f"| {obj} | " + " | ".join(cells) + " |")
        lines += ["", "Model against the simulator: after the squeeze settles (before the "
                  "push), `|F_sim - lambda*| / |lambda*|` over the contact bodies:", "",
                  "| squeeze | grasps | median | quartiles | below 0.5 |", "|---|---:|---:|---|---:|"]
        for kind in [k for k in kinds if k in ("pgr", "pcr") or k.startswith("pgr_x")]:
            e = np.array([r["force_error"] for r in rs if r["squeeze"] == kind
                          and np.isfinite(r.get("force_error", np.nan))])
            if e.size:
                q1, q2, q3 = np.quantile(e, [0.25, 0.5, 0.75])
                lines.append(f"| {kind} | {e.size} | {q2:.2f} | [{q1:.2f}, {q3:.2f}] | "
                             f"{100 * np.mean(e < 0.5):.0f} % |")
        lines.append("")
    return "\n".join(lines) + "\n"


def figure(rows, datasets, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in datasets if any(r["dataset"] == n for r in rows)]
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(5.0 * (len(names) + 1), 3.4),
                             squeeze=False)
    # the model against the simulator: the distribution of PGR's force error per hand
    ax = axes[0, -1]
    for k, name in enumerate(names):
        for held, style in ((None, "-"), (1, "--")):
            e = np.sort([r["force_error"] for r in rows if r["dataset"] == name
                         and r["squeeze"] == "pgr" and np.isfinite(r.get("force_error", np.nan))
                         and (held is None or r.get("success") == held)])
            if e.size:
                ax.plot(e, np.arange(1, e.size + 1) / e.size, style, color=f"C{k}",
                        label=f"{name}" + (" (held)" if held else " (all)"))
    ax.set_xlim(0, 3)
    ax.set_xlabel("|F_sim - lambda*| / |lambda*| after the squeeze settles")
    ax.set_ylabel("fraction of grasps")
    ax.set_title("PGR's squeeze: model against MuJoCo")
    ax.legend(fontsize=7)
    for ax, name in zip(axes[0], names):
        rate, err = [], []
        for kind in KINDS:
            k = [r["success"] for r in rows if r["dataset"] == name and r["squeeze"] == kind
                 and r.get("success") in (0, 1)]
            p = np.mean(k) if k else np.nan
            lo, hi = wilson(sum(k), len(k))
            rate.append(100 * p)
            err.append((100 * (p - lo), 100 * (hi - p)))
        ax.bar(KINDS, rate, yerr=np.array(err).T, capsize=4,
               color=["0.6", "0.8", "C0", "C1", "C2"])
        ax.set_ylim(0, 100)
        ax.set_ylabel("replay success (%)")
        ax.set_title(f"{name} (95 % Wilson intervals)")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def replot(out: pathlib.Path, n_boot: int) -> int:
    """squeeze.md (its tables, without the run's header) and squeeze.png from squeeze.csv."""
    rows = _prediction.read_rows(out / "squeeze.csv")
    for r in rows:
        r["success"] = int(r["success"]) if r["success"] in ("0", "1") else None
        for k in ("n_clipped", "n_force_limited"):
            r[k] = int(r[k]) if r[k] else 0
        r["force_error"] = float(r["force_error"]) if r["force_error"] else np.nan
    names = list(dict.fromkeys(r["dataset"] for r in rows))
    kinds = tuple(dict.fromkeys(r["squeeze"] for r in rows))
    old = (out / "squeeze.md").read_text().split("\n## ")[0] if (out / "squeeze.md").exists() \
        else ""
    header = old.splitlines()[2:] if old else ["(replotted from squeeze.csv)"]
    while header and not header[-1].strip():
        header.pop()
    text = report(rows, names, n_boot, header, kinds)
    tmp = out / ".squeeze.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, out / "squeeze.md")
    figure(rows, names, out / "squeeze.png")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bd.add_dataset_arguments(ap)
    ap.add_argument("--quick", action="store_true", help=f"{QUICK} grasps of each dataset")
    ap.add_argument("--replot", action="store_true",
                    help="write DIR/squeeze.md and squeeze.png again from DIR/squeeze.csv")
    ap.add_argument("--scales", default="",
                    help="a diagnostic: also replay PGR's command scaled by these factors "
                         "(comma-separated; kinds pgr_xF)")
    args = ap.parse_args(argv)
    if args.replot:
        return replot(args.out, args.boot)
    if args.dexgraspbench is None:
        ap.error("--dexgraspbench PATH is required (the goal is measured on its grasps)")
    if not args.out.is_dir():
        ap.error(f"--out: no folder {args.out}")
    if args.limit is not None and args.limit < 1:
        ap.error(f"--limit: expected a positive count, got {args.limit}")
    if args.workers < 1:
        ap.error(f"--workers: expected at least 1, got {args.workers}")
    limit = QUICK if args.quick else args.limit
    try:
        scales = [float(x) for x in args.scales.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--scales: expected comma-separated factors, got {args.scales!r}")
    if any(not (f > 0) for f in scales):
        ap.error(f"--scales: expected positive factors, got {args.scales!r}")
    kinds = KINDS + tuple(f"pgr_x{f:g}" for f in scales)
    specs = [(n, str(p), limit) for n, p in
             (("dexgraspbench", args.dexgraspbench), ("dexgraspnet", args.dexgraspnet))
             if p is not None]

    import jaxgrasp as jg

    jg.setup()
    t_start = time.perf_counter()
    sets = {n: bd._read(n, p, lim) for n, p, lim in specs}
    ok_rows = lambda name, gs: [int(i) for i in np.flatnonzero(gs.ok)]  # noqa: E731
    found = {n: [] for n in sets}
    total = sum(len(ok_rows(n, g)) for n, g in sets.items())
    with _pool(specs, args.workers) as pool:
        t0 = time.perf_counter()
        with _bar(total, "contacts") as bar:
            for name, out in pool.map(_contacts, _tasks(sets, ok_rows)):
                found[name] += out
                bar.update(len(out))
        t_contacts = time.perf_counter() - t0
        t0 = time.perf_counter()
        sqs, facts = plan(found)
        t_plan = time.perf_counter() - t0
        items = {n: [dict(i=it["i"], bodies=it.get("bodies"), kinds=kinds,
                          squeeze=sqs.get((n, it["i"]), {})) for it in found[n]]
                 for n in found}
        t0 = time.perf_counter()
        results = {n: {} for n in sets}
        tasks = []
        for n, its in items.items():
            for c in range(0, len(its), 5):
                tasks.append((n, its[c: c + 5]))
        with _bar(total, "replays") as bar:
            for name, out in pool.map(_replays, tasks):
                for r in out:
                    results[name][r["i"]] = r["res"]
                bar.update(len(out))
        t_replay = time.perf_counter() - t0
    rows = []
    for name, gs in sets.items():
        for i in ok_rows(name, gs):
            f = facts.get((name, i))
            for kind in kinds:
                res = results[name].get(i, {}).get(kind)
                row = dict(dataset=name, grasp=f"{name}/{i}", object=gs.object_id[i], index=i,
                           squeeze=kind, nc=None if f is None else f["nc"])
                if f is not None and kind in ("pgr", "pcr"):
                    row.update(quality=f[kind][0], status=f[kind][1], states=f[kind][2])
                if f is not None and kind in f["squeeze"]:
                    st, resid, normal = f["squeeze"][kind]
                    row.update(residual=resid, normal_force=normal)
                    if kind == "uniform":
                        row["status"] = st
                if res is not None:
                    row.update(res)
                rows.append(row)
    _prediction.write_rows(args.out / "squeeze.csv", rows, COLUMNS)
    header = [f"Machine: {_prediction.cpu_name()}, {os.cpu_count()} cores; "
              f"`--workers {args.workers}`" + (f", `--limit {limit}`" if limit else "") + ".",
              "",
              f"Total {time.perf_counter() - t_start:.0f} s: contacts {t_contacts:.0f} s, "
              f"scoring and commands {t_plan:.0f} s, replays of {len(kinds)} kinds "
              f"{t_replay:.0f} s.",
              "",
              f"QualityParams: mu = the replay's friction ({', '.join(f'{n} {bd.MU[n]}' for n in sets)}), "
              f"fmin = {FMIN} N, fmax per contact from the servos' force ranges "
              "(`jaxgrasp.mujoco.contact_fmax`), w = 0; PGR exact up to "
              f"{EXACT_MAX_NC} contacts, H2 (h = 3) above."]
    text = report(rows, list(sets), args.boot, header, kinds)
    tmp = args.out / ".squeeze.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, args.out / "squeeze.md")
    figure(rows, list(sets), args.out / "squeeze.png")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
