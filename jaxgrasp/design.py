"""Gradient-based hand design: synergy matrices, contact placement and contact stiffness.

The objective of every design is an aggregate (mean, mean of the logarithm, or minimum) of a
quality over a set of grasps, evaluated in one batched call per step and per contact count;
its gradient comes from the implicit derivatives of PCR / PGR (see ``jaxgrasp._newton``).

Synergies: PCR and PGR depend on S only through its column space (the controllable internal
forces are range(P) with P linear in S, Pozzi et al. 2017 Eq. (6)), so S is optimised over
matrices with orthonormal columns: ``S = qf(A)``, the Q factor (positive diagonal of R) of an
unconstrained A, with the rows of joints that no synergy drives (the wrist) held at zero.
The retraction is smooth wherever A has full column rank.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgrasp._grasp import Grasp, group_by_nc
from jaxgrasp._linalg import thin_qr
from jaxgrasp.quality import pcr, pgr, pgr_smooth
from jaxgrasp._params import QualityParams

OBJECTIVES = ("pcr", "pgr_h2", "pgr_smooth")
AGGREGATES = ("mean", "log_mean", "min")


@dataclasses.dataclass(frozen=True)
class DesignResult:
    """Outcome of a design optimisation.

    Attributes:
      params: the optimised design, a dict (``{"S": ...}`` or ``{"t": ..., "stiffness": ...}``).
      best_params: the design of the best objective seen (the optimiser need not be monotone).
      history: (steps + 1,) objective before each step and after the last.
      initial: objective of the starting design (for synergies: of the given matrix itself).
      final: objective of ``params``. best: objective of ``best_params``.
      per_grasp_initial, per_grasp_final: (n_grasps,) quality of each grasp.
      seconds: wall time of the optimisation, compilation included.
    """

    params: dict
    best_params: dict
    history: np.ndarray
    initial: float
    final: float
    best: float
    per_grasp_initial: np.ndarray
    per_grasp_final: np.ndarray
    seconds: float


def orthonormal_columns(A, row_mask=None):
    """The Q factor of ``A`` (n, m) with a positive diagonal of R: orthonormal columns
    spanning range(A) (rows where ``row_mask`` is False are zeroed first)."""
    if row_mask is not None:
        A = jnp.where(jnp.asarray(row_mask)[:, None], A, 0.0)
    return thin_qr(A)[0]


def _quality_fn(objective: str, params: QualityParams, convention: str, temperature: float,
                h: int, smooth_method: str):
    if objective == "pcr":
        return lambda g: pcr(g, params, convention=convention).value
    if objective == "pgr_h2":
        return lambda g: pgr(g, params, method="h2", h=h, convention=convention).value
    if objective == "pgr_smooth":
        return lambda g: pgr_smooth(g, params, temperature=temperature, method=smooth_method,
                                    h=h, convention=convention).value
    raise ValueError(f"objective: expected one of {OBJECTIVES}, got {objective!r}")


def _aggregate(values, how):
    if callable(how):
        return how(values)
    ok = jnp.isfinite(values)  # a non-finite grasp (status NONFINITE) is left out
    n = jnp.maximum(jnp.sum(ok), 1)
    if how == "mean":
        return jnp.sum(jnp.where(ok, values, 0.0)) / n
    if how == "log_mean":  # balances grasps whose qualities differ by orders of magnitude
        pos = ok & (values > 0)
        return jnp.sum(jnp.where(pos, jnp.log(jnp.where(pos, values, 1.0)), -1e3)) / n
    if how == "min":
        return jnp.min(jnp.where(ok, values, jnp.inf))
    raise ValueError(f"aggregate: expected one of {AGGREGATES} or a callable, got {how!r}")


def _groups(grasps) -> list[Grasp]:
    """Grasps as batched Grasps of equal contact count (one batched call each)."""
    if isinstance(grasps, Grasp):
        return [grasps if grasps.batch_shape else
                jax.tree_util.tree_map(lambda x: x[None], grasps)]
    if not isinstance(grasps, Sequence) or len(grasps) == 0:
        raise ValueError("grasps: expected a Grasp or a non-empty sequence of Grasps")
    for i, g in enumerate(grasps):
        if not isinstance(g, Grasp) or g.batch_shape:
            raise ValueError(f"grasps[{i}]: expected an unbatched jaxgrasp.Grasp")
    return [batch for _, batch in group_by_nc(list(grasps)).values()]


def _optimise(design0: dict, objective_of: Callable, optimizer, steps: int,
              progress: bool = True, callback: Callable | None = None, desc: str = "design"):
    """Maximise ``objective_of(design) -> (objective, per_grasp)`` from ``design0``.

    ``progress``: a tqdm bar on stderr (objective and best so far); ``callback(step,
    value)`` after each evaluation (step 0 is the initial design)."""
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps: expected a non-negative integer, got {steps!r}")
    if callback is not None and not callable(callback):
        raise TypeError(f"callback: expected a callable (step, value), got {callback!r}")
    bar = None
    if progress:
        from tqdm import tqdm

        # counts the optimiser's steps (the first evaluation is of the initial design)
        bar = tqdm(total=int(steps), desc=desc, unit="step", dynamic_ncols=True)
    t0 = time.perf_counter()
    value_and_grad = jax.jit(jax.value_and_grad(lambda d: objective_of(d)[0]))
    per_grasp = jax.jit(lambda d: objective_of(d)[1])
    state = optimizer.init(design0)

    @jax.jit
    def update(design, state, grad):
        upd, state = optimizer.update(jax.tree_util.tree_map(jnp.negative, grad), state, design)
        return optax.apply_updates(design, upd), state

    design, history = design0, []
    best, best_design = -np.inf, design0
    try:
        for _ in range(int(steps) + 1):
            value, grad = value_and_grad(design)
            value = float(value)
            history.append(value)
            if value > best:
                best, best_design = value, design
            if bar is not None:
                bar.set_postfix(objective=f"{value:.6g}", best=f"{best:.6g}", refresh=False)
                bar.update(min(1, len(history) - 1))
            if callback is not None:
                callback(len(history) - 1, value)
            if len(history) > steps:
                break
            if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grad)):
                raise FloatingPointError(
                    f"design: non-finite gradient at step {len(history) - 1}")
            design, state = update(design, state, grad)
    finally:
        if bar is not None:
            bar.close()
    return dict(design=design, best_design=best_design, history=np.array(history), best=best,
                per_grasp=per_grasp, seconds=time.perf_counter() - t0)


def optimize_synergies(
    hand,
    grasps,
    n_synergies: int,
    objective: str = "pcr",
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 100,
    seed: int = 0,
    *,
    init="santello",
    params: QualityParams | None = None,
    convention: str = "paper",
    aggregate="mean",
    temperature: float = 1.0,
    h: int = 3,
    smooth_method: str = "exact",
    progress: bool = True,
    callback: Callable | None = None,
) -> DesignResult:
    """Optimise the synergy matrix S of ``hand`` for a set of grasps by gradient ascent.

    Args:
      hand: the hand (``hands.Hand``); its joints the synergies drive (not the wrist)
        and its Santello synergies for ``init="santello"``.
      grasps: a batched Grasp, or a sequence of Grasps (grouped by contact count, one batched
        call per group and step); their own S is replaced by the design (and Kz by the
        identity: it does not enter the quality).
      n_synergies: columns of S.
      objective: "pcr", "pgr_h2" (H2 PGR with ``h`` attached contacts; its gradient is that of
        the best configuration) or "pgr_smooth" (:func:`jaxgrasp.pgr_smooth` at
        ``temperature`` over ``smooth_method`` configurations).
      optimizer: an optax transformation (default ``optax.adam(1e-2)``); it maximises.
      steps: optimiser steps.
      seed: for ``init="random"``.
      init: "santello" (the hand's first n synergies), "random" or an (nq, n) matrix.
      params, convention: as for :func:`jaxgrasp.pcr`.
      aggregate: "mean", "log_mean" (mean of log quality: grasps whose qualities differ by
        orders of magnitude weigh alike), "min", or a callable on the (n_grasps,) values.
      progress: a progress bar on stderr (steps, objective, best so far); False: none.
      callback: called as ``callback(step, value)`` after each evaluation of the objective
        (step 0: the initial design), e.g. to log or plot the run.

    Returns:
      A :class:`DesignResult` with ``params["S"]`` (nq, n_synergies), orthonormal columns.

    Example:
      >>> from jaxgrasp import hands, design
      >>> hand = hands.paradigmatic()
      >>> g = hand.grasp(hands.reference_contacts(3))
      >>> r = design.optimize_synergies(hand, [g], 2, steps=3, progress=False)
      >>> r.params["S"].shape, len(r.history)
      ((21, 2), 4)
    """
    params = QualityParams() if params is None else params
    if int(n_synergies) != n_synergies or n_synergies < 1:
        raise ValueError(f"n_synergies: expected a positive integer, got {n_synergies!r}")
    groups = _groups(grasps)
    nq = hand.nq
    for g in groups:
        if g.nq != nq:
            raise ValueError(f"grasps: expected Jacobians with {nq} joints (the hand's), got {g.nq}")
    row_mask = np.asarray(hand.driven).copy()  # joints the hand's synergies may move
    if isinstance(init, str) and init == "santello":
        S0 = jnp.asarray(hand.synergy_matrix(int(n_synergies)))
    elif isinstance(init, str) and init == "random":
        S0 = jax.random.normal(jax.random.PRNGKey(seed), (nq, int(n_synergies)))
    elif isinstance(init, str):
        raise ValueError(f"init: expected 'santello', 'random' or an array, got {init!r}")
    else:
        S0 = jnp.asarray(init, jnp.float64)
        if S0.shape != (nq, n_synergies):
            raise ValueError(f"init: expected shape ({nq}, {n_synergies}), got {S0.shape}")
    quality = _quality_fn(objective, params, convention, temperature, h, smooth_method)

    def evaluate(S):
        vals = jnp.concatenate([quality(g.replace(
            S=jnp.broadcast_to(S, g.batch_shape + S.shape),
            Kz=jnp.broadcast_to(jnp.eye(S.shape[1]), g.batch_shape + (S.shape[1],) * 2)))
            for g in groups])
        return _aggregate(vals, aggregate), vals

    out = _optimise({"A": S0}, lambda d: evaluate(orthonormal_columns(d["A"], row_mask)),
                    optimizer or optax.adam(1e-2), steps, progress, callback,
                    desc=f"synergies ({objective})")
    S_final = orthonormal_columns(out["design"]["A"], row_mask)
    S_best = orthonormal_columns(out["best_design"]["A"], row_mask)
    initial, per0 = evaluate(jnp.where(jnp.asarray(row_mask)[:, None], S0, 0.0))
    final, per1 = evaluate(S_final)
    return DesignResult(
        params={"S": S_final}, best_params={"S": S_best}, history=out["history"],
        initial=float(initial), final=float(final), best=max(out["best"], float(initial)),
        per_grasp_initial=np.asarray(per0), per_grasp_final=np.asarray(per1),
        seconds=out["seconds"])


def optimize_contacts(
    hand,
    contacts,
    *,
    q=None,
    synergies: int = 3,
    vary: Sequence[str] = ("t", "stiffness"),
    objective: str = "pcr",
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 100,
    params: QualityParams | None = None,
    convention: str = "paper",
    stiffness=1.0,
    stiffness_range=(0.1, 10.0),
    t_range=(0.05, 0.95),
    temperature: float = 1.0,
    h: int = 3,
    smooth_method: str = "exact",
    grasp_kwargs: dict | None = None,
    progress: bool = True,
    callback: Callable | None = None,
) -> DesignResult:
    """Optimise where the contacts sit on their links (t) and their stiffness, hand fixed.

    Each contact ``(finger, link, t)`` keeps its link; t moves in ``t_range`` (a sigmoid
    parametrisation) and each of its three stiffness components (tangential, tangential,
    normal) in ``stiffness_range`` times the initial ``stiffness`` (log-sigmoid). The grasp is
    rebuilt from the hand at every step (points, normals, Jacobian), so the gradient runs
    through the kinematics.

    Args:
      hand: a ``hands.Hand``. contacts: ``[(finger, link, t), ...]``.
      q: posture (default ``hand.q0``). synergies: columns of the hand's synergy matrix.
      vary: what moves, a subset of ("t", "stiffness").
      objective, optimizer, steps, params, convention, temperature, h, smooth_method,
        progress, callback: as for :func:`optimize_synergies`.
      stiffness: initial contact stiffness, a scalar or (nc, 3).
      grasp_kwargs: more arguments of ``hand.grasp`` (``w``, ``Kq``, ...).

    Returns:
      A :class:`DesignResult` with ``params["t"]`` (nc,) and ``params["stiffness"]`` (nc, 3).
    """
    params = QualityParams() if params is None else params
    vary = tuple(vary)
    if not vary or any(v not in ("t", "stiffness") for v in vary):
        raise ValueError(f"vary: expected a non-empty subset of ('t', 'stiffness'), got {vary!r}")
    links = [hand.parse_contact(c)[:2] for c in contacts]
    t0 = np.array([float(c[2]) for c in contacts])
    lo_t, hi_t = t_range
    if not 0.0 <= lo_t < hi_t <= 1.0 or not np.all((t0 > lo_t) & (t0 < hi_t)):
        raise ValueError(f"t_range: expected 0 <= lo < every contact's t < hi <= 1, got "
                         f"{t_range} for t = {t0.tolist()}")
    nc = len(contacts)
    k0 = jnp.broadcast_to(jnp.asarray(stiffness, jnp.float64), (nc, 3))
    lo_k, hi_k = (float(x) for x in stiffness_range)
    if not 0 < lo_k < 1.0 < hi_k:
        raise ValueError(f"stiffness_range: expected lo < 1 < hi, both > 0, got {stiffness_range}")
    quality = _quality_fn(objective, params, convention, temperature, h, smooth_method)
    kwargs = dict(grasp_kwargs or {})

    def logit(x):
        return jnp.log(x) - jnp.log1p(-x)

    def decode(d):
        t = lo_t + (hi_t - lo_t) * jax.nn.sigmoid(d["u"]) if "u" in d else jnp.asarray(t0)
        k = (k0 * jnp.exp(np.log(lo_k) + (np.log(hi_k) - np.log(lo_k)) * jax.nn.sigmoid(d["s"]))
             if "s" in d else k0)
        return t, k

    def evaluate_tk(t, k):
        g = hand.grasp([(f, l, t[i]) for i, (f, l) in enumerate(links)], q=q,
                       synergies=synergies, contact_stiffness=k, **kwargs)
        v = quality(g)[None]
        return v[0], v

    design0 = {}
    if "t" in vary:
        design0["u"] = logit((jnp.asarray(t0) - lo_t) / (hi_t - lo_t))
    if "stiffness" in vary:  # start at the initial stiffness: sigmoid(s) = log(1/lo)/log(hi/lo)
        frac = np.log(1.0 / lo_k) / (np.log(hi_k) - np.log(lo_k))
        design0["s"] = jnp.full((nc, 3), float(logit(jnp.asarray(frac))))
    out = _optimise(design0, lambda d: evaluate_tk(*decode(d)), optimizer or optax.adam(5e-2),
                    steps, progress, callback, desc=f"contacts ({objective})")
    t1, k1 = decode(out["design"])
    tb, kb = decode(out["best_design"])
    initial, per0 = evaluate_tk(jnp.asarray(t0), k0)
    final, per1 = evaluate_tk(t1, k1)
    return DesignResult(
        params={"t": t1, "stiffness": k1}, best_params={"t": tb, "stiffness": kb},
        history=out["history"], initial=float(initial), final=float(final),
        best=max(out["best"], float(initial)), per_grasp_initial=np.asarray(per0),
        per_grasp_final=np.asarray(per1), seconds=out["seconds"])
