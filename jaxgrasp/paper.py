"""Section IV of Pozzi, Malvezzi, Prattichizzo (RA-L 2017) on the paradigmatic hand.

The sweeps behind ``notebooks/paper_reproduction.ipynb`` and ``docs/paper.md``: PCR and PGR
(exact, H1, H2 with h = 3 or 4) of the reference grasps against the number of activated
Santello synergies and against mu, the numbers of Sec. IV-B, sigma_min(G), and a check of the
paper's qualitative claims.

A grasp with ``n`` synergies is scored with the hand's first ``n`` synergy columns and the
others set to zero, so every synergy count of a contact count shares one compiled program
and one batched call (zero columns add nothing to range(P), the controllable internal
forces: the values equal those of ``hand.grasp(contacts, synergies=n)``, tested).

A compiled program of a contact count is used by no later contact count, so :func:`sweep`
releases the programs (:func:`release_programs`) after each one: a process that runs every
sweep of the paper holds one contact count's programs at a time (docs/paper.md, "Memory").

Example:
  >>> from jaxgrasp import paper
  >>> rows = paper.sweep([3], synergies=[1, 3], methods=["pcr"])
  >>> [round(r["value"], 4) for r in rows]
  [19.9252, 24.7509]
"""

from __future__ import annotations

import ctypes
import gc
import time
from collections.abc import Sequence

import jax
import numpy as np

import jaxgrasp
from jaxgrasp import hands, measures
from jaxgrasp.quality import METHODS as PGR_METHODS
from jaxgrasp._result import Status

__all__ = ["PAPER_IV_B", "claims", "grasp_batch", "release_programs", "section_iv_b",
           "sigma_min_table", "sweep"]

#: Sec. IV-B of the paper, 3 synergies: nc -> (PGR_H2 with h = 3, PGR without heuristics)
PAPER_IV_B = {9: (32.50, 49.65), 10: (32.78, 56.72), 12: (32.80, 64.64)}

METHODS = ("pcr",) + PGR_METHODS + ("h2-4",)


def _method(m):
    if m not in METHODS:
        raise ValueError(f"methods: expected names from {METHODS}, got {m!r}")
    if m == "pcr":
        return None, {}
    if m.startswith("h2"):
        return "h2", {"h": int(m.split("-")[1]) if "-" in m else 3}
    return m, {}


def release_programs() -> None:
    """Drop every compiled JAX program of the process and return the freed heap to the system.

    ``jax.clear_caches()`` (all of the process's programs, not only those of jaxgrasp: the next
    call of any of them compiles again), a garbage collection that frees the executables, and,
    where the C library has it (glibc), ``malloc_trim(0)``: without it the pages that the
    compilations freed stay in the allocator's arenas and the resident size keeps the sum of
    every program compiled so far. The stored programs this process loaded
    (:func:`jaxgrasp.enable_compilation_cache`) are dropped too.
    """
    from jaxgrasp._cache import release_stored_programs

    jax.clear_caches()
    release_stored_programs()
    gc.collect()
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (AttributeError, OSError, TypeError):
        return
    trim(0)


def grasp_batch(nc: int, synergies: Sequence[int], hand=None):
    """The reference grasp with ``nc`` contacts, once per synergy count: a batched Grasp
    whose S has ``max(synergies)`` columns, the ones beyond each count set to zero."""
    hand = hands.paradigmatic() if hand is None else hand
    synergies = [int(n) for n in synergies]
    g = hand.grasp(hands.reference_contacts(nc), synergies=max(synergies))
    cols = np.arange(g.nz)
    S = np.stack([np.where(cols < n, np.asarray(g.S), 0.0) for n in synergies])
    batch = g.broadcast(len(synergies))
    return batch.replace(S=S)


def _score(batch, method, kw, params, convention, devices=None):
    if method is None:
        return jaxgrasp.pcr(batch, params, convention=convention, devices=devices)
    return jaxgrasp.pgr(batch, params, method=method, convention=convention,
                        allow_large=True, devices=devices, **kw)


def sweep(ncs: Sequence[int], synergies: Sequence[int] = range(1, 16),
          mus: Sequence[float] = (0.8,), methods: Sequence[str] = ("pcr", "exact"),
          convention: str = "paper", one_by_one_above: int = 10, hand=None,
          release: bool = True) -> list[dict]:
    """Score the reference grasps for every (nc, method, mu, synergy count).

    Args:
      ncs: contact counts of the reference grasps (3, 4, 5, 6, 8, 9, 10, 12, 15).
      synergies: synergy counts (1 ... 15 for the paradigmatic hand).
      mus: friction coefficients.
      methods: from "pcr", "exact", "h1", "h2" (h = 3), "h2-4" (h = 4).
      convention: "paper" or "syngrasp".
      one_by_one_above: exact searches of more contacts than this run one grasp at a time
        (a batched exact search at nc = 12, 15 would hold every grasp's buffers at once),
        each on one device: spread over two CPU devices, one grasp's search holds more
        memory the longer it runs, until the call returns (3 GB more at nc = 15), and on one
        device it does not, for up to 1.4x the time (docs/paper.md, "Memory").
      hand: the hand (default the paradigmatic one).
      release: call :func:`release_programs` after each contact count (which also drops the
        caller's compiled programs).

    Returns:
      One dict per result: nc, nz, mu, method, convention, value, status (name), states
      (string of 1/2/3), n_configurations, n_solved, seconds (wall time of the call that
      computed it divided by its batch size, compilation included).
    """
    rows = []
    synergies = [int(n) for n in synergies]
    for nc in ncs:
        base = grasp_batch(nc, synergies, hand)
        grid = [(mu, n) for mu in mus for n in synergies]
        batch = jax.tree_util.tree_map(
            lambda x: np.concatenate([x] * len(mus)), base)
        mu_arr = np.repeat(np.asarray(mus, float), len(synergies))[:, None]
        params = jaxgrasp.QualityParams(mu=mu_arr)
        for m in methods:
            method, kw = _method(m)
            one_by_one = method == "exact" and nc > one_by_one_above
            if one_by_one:
                parts = [(jax.tree_util.tree_map(lambda x: x[i:i + 1], batch),
                          params.replace(mu=mu_arr[i:i + 1])) for i in range(len(grid))]
            else:
                parts = [(batch, params)]
            out = []
            for b, p in parts:
                t0 = time.perf_counter()
                r = _score(b, method, kw, p, convention, 1 if one_by_one else None)
                r = jax.tree_util.tree_map(np.asarray, r)
                dt = (time.perf_counter() - t0) / len(r.value)
                out += [(r, i, dt) for i in range(len(r.value))]
            for (mu, n), (r, i, dt) in zip(grid, out):
                rows.append(dict(
                    nc=nc, nz=n, mu=mu, method=m, convention=convention,
                    value=float(r.value[i]), status=Status(int(r.status[i])).name,
                    states="".join(map(str, r.states[i].tolist())),
                    n_configurations=int(r.n_configurations[i]),
                    n_solved=int(r.n_solved[i]), seconds=dt))
        if release:
            release_programs()
    return rows


def sigma_min_table(ncs: Sequence[int], synergies: Sequence[int] = (1, 3, 15),
                    hand=None) -> list[dict]:
    """sigma_min(G) of the reference grasps for several synergy counts (Fig. 7)."""
    rows = []
    for nc in ncs:
        s = np.asarray(measures.sigma_min_G(grasp_batch(nc, synergies, hand)))
        rows += [dict(nc=nc, nz=int(n), sigma_min_G=float(v)) for n, v in zip(synergies, s)]
    return rows


def section_iv_b(ncs: Sequence[int] = (9, 10, 12), hand=None) -> list[dict]:
    """The paper's PGR_H2 and PGR_woH (3 synergies) beside ours in both conventions.

    Returns one dict per nc: ``published_h2``, ``published_exact`` (the paper's numbers),
    and ``{syngrasp,paper}_{h2,exact}`` with ``_states`` and ``_status`` (ours).
    """
    rows = []
    for conv in ("syngrasp", "paper"):
        rows += sweep(ncs, synergies=[3], methods=["h2", "exact"], convention=conv, hand=hand)
    out = []
    for nc in ncs:
        d = dict(nc=nc, published_h2=PAPER_IV_B.get(nc, (np.nan,) * 2)[0],
                 published_exact=PAPER_IV_B.get(nc, (np.nan,) * 2)[1])
        for r in rows:
            if r["nc"] == nc:
                key = f"{r['convention']}_{r['method']}"
                d[key], d[key + "_states"], d[key + "_status"] = (r["value"], r["states"],
                                                                   r["status"])
        out.append(d)
    return out


def _values(rows, **where):
    sel = [r for r in rows if all(r[k] == v for k, v in where.items())]
    return {(r["nc"], r["nz"], r["mu"]): r["value"] for r in sel}


def claims(rows: list[dict], sigma_rows: list[dict] | None = None, rtol: float = 1e-9,
           h_rtol: float = 0.05) -> list[dict]:
    """Check the paper's qualitative claims on :func:`sweep` rows.

    Returns one dict per claim: claim, holds (True / False / None when the rows hold no
    evidence), evidence (a sentence with the numbers).
    """
    out = []

    def add(claim, holds, evidence):
        out.append(dict(claim=claim, holds=holds, evidence=evidence))

    pcr = _values(rows, method="pcr")
    pgr_methods = [m for m in METHODS if m != "pcr" and any(r["method"] == m for r in rows)]
    # PGR >= PCR (every PGR method that contains the all-attached configuration: exact)
    ex = _values(rows, method="exact")
    pairs = [(k, ex[k], pcr[k]) for k in ex if k in pcr]
    worst = min(pairs, key=lambda t: t[1] - t[2] * (1 - rtol), default=None)
    add("PGR >= PCR", None if worst is None else all(e >= p * (1 - rtol) for _, e, p in pairs),
        "no exact/PCR pairs" if worst is None else
        f"{len(pairs)} (nc, nz, mu) pairs; smallest margin PGR - PCR = "
        f"{worst[1] - worst[2]:.3g} at nc={worst[0][0]}, nz={worst[0][1]}, mu={worst[0][2]}")
    strict = [(k, e, p) for k, e, p in pairs if k[0] >= 4]
    if strict:
        n_gt = sum(e > p * (1 + 1e-6) for _, e, p in strict)
        add("PGR > PCR for the grasps with nc >= 4", n_gt == len(strict),
            f"PGR > PCR in {n_gt} of {len(strict)} pairs with nc >= 4")
    power = {k: v for k, v in pcr.items() if k[0] >= 8}
    if power:
        add("PCR ~ 1e-12 for the power grasps (nc >= 8)", max(power.values()) < 1e-9,
            f"largest PCR over {len(power)} power-grasp results: {max(power.values()):.3g}")
    for m in ["pcr"] + pgr_methods:
        v = _values(rows, method=m)
        for axis, name in ((1, "synergies"), (2, "mu")):
            groups = {}
            for k, val in v.items():
                groups.setdefault(tuple(x for j, x in enumerate(k) if j != axis), []).append(
                    (k[axis], val))
            drops = []
            for key, seq in groups.items():
                seq.sort()
                drops += [(key, a, b) for a, b in zip(seq, seq[1:])
                          if b[1] < a[1] * (1 - rtol) - 1e-12]
            n_steps = sum(len(s) - 1 for s in groups.values())
            if n_steps == 0:
                continue
            label = "PCR" if m == "pcr" else f"PGR {m}"
            ev = f"{n_steps} consecutive steps in {name}, {len(drops)} decreases"
            if drops:
                key, a, b = max(drops, key=lambda d: d[1][1] - d[2][1])
                ev += f"; largest: {a[1]:.4g} -> {b[1]:.4g} ({name} {a[0]} -> {b[0]}, {key})"
            add(f"{label} non-decreasing in {name}", not drops, ev)
    h3, h4 = _values(rows, method="h2"), _values(rows, method="h2-4")
    both = [(k, h3[k], h4[k]) for k in h3 if k in h4]
    if both:
        rel = [abs(a - b) / max(a, b, 1e-300) for _, a, b in both]
        j = int(np.argmax(rel))
        add(f"H2 with h = 3 ~ h = 4 (within {h_rtol:.0%})", max(rel) <= h_rtol,
            f"{len(both)} results; median relative difference {np.median(rel):.3g}, largest "
            f"{rel[j]:.3g} (h=3: {both[j][1]:.4g}, h=4: {both[j][2]:.4g} at nc={both[j][0][0]},"
            f" nz={both[j][0][1]})")
    h1 = _values(rows, method="h1")
    if h1:
        zero = sum(v < 1e-9 for v in h1.values())
        add("H1 often ~ 0", zero >= len(h1) / 2, f"H1 < 1e-9 in {zero} of {len(h1)} results")
    if sigma_rows:
        by = {}
        for r in sigma_rows:
            by.setdefault(r["nc"], []).append(r["sigma_min_G"])
        spread = max(max(v) - min(v) for v in by.values())
        add("sigma_min(G) independent of the actuation", spread == 0.0,
            f"largest spread over synergy counts at fixed nc: {spread:.3g} "
            f"({len(sigma_rows)} values, nc = {sorted(by)})")
    return out
