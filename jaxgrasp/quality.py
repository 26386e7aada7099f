"""The robustness measures: PCR, PGR, the smooth PGR and one configuration's quality.

Each function runs the same stages in order, each once: it checks its arguments, the contact
mask included (``_checks``), flattens the batch and fills the padding (``_prepare.flatten``),
for the PGR chooses the method's configurations (``_pgr.configuration_set``), runs the
compiled programs (``_configuration``, ``_pgr.best_configuration``, ``_smooth``) and restores
the batch shape (``_result.unflatten``). docs/architecture.md follows a call through them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._checks import (
    EXACT_NC_LIMIT, METHODS, check_chunk, check_eta, check_h, check_mask, check_method,
    check_states, checked_params, n_devices,
)
from jaxgrasp._configuration import basis_one, run_batched
from jaxgrasp._grasp import Grasp
from jaxgrasp._params import QualityParams
from jaxgrasp._pgr import best_configuration, configuration_set
from jaxgrasp._prepare import flatten
from jaxgrasp._result import QualityResult, SmoothResult, unflatten
from jaxgrasp._smooth import SMOOTH_NC_LIMIT, all_configurations, smooth_batch
from jaxgrasp._states import DETACHED, convention_code, h2_configurations

__all__ = ["EXACT_NC_LIMIT", "METHODS", "SMOOTH_NC_LIMIT", "configuration_quality",
           "internal_force_basis", "pcr", "pgr", "pgr_smooth"]


def pcr(grasp: Grasp, params: QualityParams | None = None, *, convention: str = "paper",
        chunk: int = 1024, devices: int | None = None, contact_mask=None):
    """Return the Potential Contact Robustness: every contact attached (Eq. (12)).

    ``PCR = 1 / min_y V(-G_K^R w + E y)``, 0 when ``K^(1/2) G^T`` has rank < 6.
    Differentiable (``jax.grad``, ``jit``, ``vmap``) in every float field of the grasp and
    the params, by implicit differentiation at the optimum (docs/gradients.md).

    Args:
      grasp: a Grasp, optionally with leading batch axes.
      params: QualityParams (default mu 0.8, fmin 1, fmax 30, k 1e-3).
      convention: "paper" or "syngrasp" (only matters for stiffness that is not isotropic).
      chunk: grasps per compacted Newton batch when the grasp is batched.
      devices: how many local devices share a batch of grasps (default: all of them).
      contact_mask: optional (..., nc) bools, False for padding: a grasp stored with fewer
        real contacts than nc (a database padded to a common nc). Padded contacts are
        detached in every configuration and counted nowhere, whatever data they hold, so
        the result equals that of the unpadded grasp and mixed batches share one program.

    Returns:
      A :class:`QualityResult` (batched like the grasp).

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(3))
      >>> r = jaxgrasp.pcr(g)
      >>> round(float(r.value), 4), int(r.status)
      (24.7509, 0)
    """
    params = checked_params(grasp, _given(params), convention)
    chunk = check_chunk(chunk)
    n_dev = n_devices(devices)
    contact_mask = check_mask(contact_mask, grasp.batch_shape, grasp.nc)
    flat = flatten(grasp, params, contact_mask)
    return unflatten(run_batched(flat.grasp, flat.params, flat.attached,
                                 convention_code(convention), chunk, n_dev), flat.batch)


def pgr(
    grasp: Grasp,
    params: QualityParams | None = None,
    *,
    method: str = "exact",
    h: int = 3,
    eta_deg: float = 1.0,
    convention: str = "paper",
    chunk: int = 1024,
    allow_large: bool = False,
    prune: bool = True,
    devices: int | None = None,
    contact_mask=None,
):
    """Return the Potential Grasp Robustness: the best PCR over contact-state configurations.

    Each contact is attached (1), sliding with normal force only (2) or detached (3)
    (Pozzi et al. 2017, Sec. III-B, Eq. (13)). Configurations are searched on the device in
    rounds with a running best per grasp (ties: the first in MATLAB ``permn`` / ``nchoosek``
    order); a batch of grasps shares one work queue.
    Under ``jax.grad`` the search is not differentiated: the gradient is that of the best
    configuration's quality, its states held fixed (see also :func:`pgr_smooth`).

    Args:
      grasp: a Grasp, optionally batched.
      params: QualityParams.
      method: "exact" (all 3^nc), "h1" (contacts whose PCR force is within ``eta_deg`` of the
        friction-cone boundary are fixed sliding, the others run over all 3 states) or "h2"
        (h attached contacts, the others detached: C(nc, h) configurations).
      h: attached contacts of H2.
      eta_deg: angular margin of H1, degrees.
      convention: "paper" (sliding force along the true normal, H1 rule of the paper) or
        "syngrasp" (SynGrasp 2.2: world-z sliding force; H1 also fixes forces within
        ``eta_deg`` of the normal).
      chunk: the most candidates a grasp adds to one round of its search (its first round
        takes ``FIRST_ROUND``, each next one twice as many). The candidates of all the
        grasps of a batch form one queue, solved together in Newton batches of
        ``SOLVE_CHUNK``; a grasp's result does not depend on the other grasps of its batch.
      allow_large: permit exact enumeration above ``EXACT_NC_LIMIT`` contacts.
      prune: skip the configurations whose lower bound on V shows they cannot beat the best
        found so far (H2 also uses a dual bound from the best so far, docs/model.md; exact:
        the result is the same; ``n_solved`` counts what was solved).
      devices: how many local devices share the candidates (default: all of them).
      contact_mask: optional (..., nc) bools, False for padding: a grasp stored with fewer
        real contacts than nc (a database padded to a common nc). Padded contacts are
        detached in every configuration and counted nowhere, whatever data they hold, so
        the result (``n_configurations`` included) equals that of the unpadded grasp and
        mixed batches share one program.

    Returns:
      A :class:`QualityResult` of the best configuration.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(4))
      >>> r = jaxgrasp.pgr(g, convention="syngrasp")
      >>> round(float(r.value), 4), r.states.tolist()
      (31.1311, [1, 1, 3, 1])
    """
    params = checked_params(grasp, _given(params), convention)
    nc = grasp.nc
    check_method(method, nc, allow_large=allow_large)  # METHODS, EXACT_NC_LIMIT: _checks
    if method == "h2":
        h = check_h(h, nc)
    check_eta(eta_deg)
    chunk = check_chunk(chunk)
    n_dev = n_devices(devices)
    contact_mask = check_mask(contact_mask, grasp.batch_shape, nc)
    flat = flatten(grasp, params, contact_mask)
    configs = configuration_set(flat, method, h, eta_deg, convention, n_dev)
    return unflatten(best_configuration(flat, configs, convention, chunk, bool(prune), n_dev),
                     flat.batch)


@functools.lru_cache(maxsize=1)
def _default_params() -> QualityParams:
    return QualityParams()


def _given(params):
    """``params``, or for None the default QualityParams, built once (once float64 is on;
    before that ``checked_params`` says how to turn it on)."""
    if params is None and jax.config.jax_enable_x64:
        return _default_params()
    return params


def pgr_smooth(grasp: Grasp, params: QualityParams | None = None, *, temperature,
               method: str = "exact", h: int = 3, convention: str = "paper",
               chunk: int = 1024, allow_large: bool = False,
               contact_mask=None) -> SmoothResult:
    """Return a smooth PGR: a log-sum-exp over the configurations at ``temperature``.

    ``T log sum_c exp(Q_c / T)`` with Q_c the quality of configuration c (every one of the
    3^nc for ``method="exact"``, the C(nc, h) of H2 for ``"h2"``), over the feasible ones.
    It lies between the PGR and the PGR + ``T log n``, tends to the PGR as T -> 0, and its
    gradient is defined everywhere (a softmax-weighted mean of the configurations'
    gradients; the exact PGR's gradient jumps when its best configuration changes). Every
    configuration is solved (no pruning), so this is for nc up to about 10.

    Args:
      grasp: a Grasp, optionally batched. params: QualityParams.
      temperature: T > 0, in units of the quality (a scalar or one per grasp).
      method: "exact" or "h2". h: attached contacts of H2.
      convention: "paper" or "syngrasp". chunk: configurations per vmapped solve.
      allow_large: permit ``method="exact"`` above ``SMOOTH_NC_LIMIT`` contacts.
      contact_mask: optional (..., nc) bools, False for padded contacts: the configurations
        that attach or slide one are left out, so the result equals that of the unpadded
        grasp (see :func:`pcr`).

    Returns:
      A :class:`SmoothResult`.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(4))
      >>> r = jaxgrasp.pgr_smooth(g, temperature=0.1, convention="syngrasp")
      >>> round(float(r.max_value), 4), bool(r.max_value <= r.value)
      (31.1311, True)
    """
    params = checked_params(grasp, _given(params), convention)
    nc = grasp.nc
    if method == "exact":
        if nc > SMOOTH_NC_LIMIT and not allow_large:
            raise ValueError(
                f"method='exact' with nc={nc}: the smooth PGR solves all 3^{nc} = {3**nc:.3g} "
                f"configurations; above nc={SMOOTH_NC_LIMIT} pass allow_large=True, or use "
                "method='h2'")
    elif method == "h2":
        h = check_h(h, nc)
    else:
        raise ValueError(f"method: expected 'exact' or 'h2', got {method!r}")
    chunk = check_chunk(chunk)
    if not isinstance(temperature, jax.core.Tracer) and not np.all(np.asarray(temperature) > 0):
        raise ValueError(f"temperature: expected a positive value, got {temperature!r}")
    contact_mask = check_mask(contact_mask, grasp.batch_shape, nc)
    flat = flatten(grasp, params, contact_mask)
    table = all_configurations(nc) if method == "exact" else h2_configurations(nc, h)
    n = flat.mask.shape[0]
    T = jnp.broadcast_to(jnp.asarray(temperature, jnp.float64), flat.batch).reshape(n)
    res = smooth_batch(flat.grasp, flat.params, jnp.asarray(table), T,
                       convention_code(convention), min(chunk, table.shape[0]), flat.mask)
    return unflatten(res, flat.batch)


def configuration_quality(grasp: Grasp, states, params: QualityParams | None = None, *,
                          convention: str = "paper", chunk: int = 1024,
                          devices: int | None = None, contact_mask=None) -> QualityResult:
    """Return the quality ``1 / min_y V`` of one contact-state configuration.

    Args:
      grasp: a Grasp, optionally batched.
      states: (nc,) or (..., nc) ints, 1 attached, 2 sliding, 3 detached.
      params: QualityParams.
      convention: "paper" or "syngrasp".
      chunk: grasps per compacted Newton batch when the grasp is batched.
      devices: how many local devices share a batch of grasps (default: all of them).
      contact_mask: optional (..., nc) bools, False for padded contacts: they are detached
        whatever ``states`` says (see :func:`pcr`).

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(4))
      >>> r = jaxgrasp.configuration_quality(g, [1, 1, 3, 1], convention="syngrasp")
      >>> round(float(r.value), 4)
      31.1311
    """
    params = checked_params(grasp, _given(params), convention)
    states = check_states(states, grasp)
    chunk = check_chunk(chunk)
    n_dev = n_devices(devices)
    contact_mask = check_mask(contact_mask, grasp.batch_shape, grasp.nc)
    flat = flatten(grasp, params, contact_mask)
    n = flat.mask.shape[0]
    states = jnp.where(flat.mask, states.reshape(n, grasp.nc), DETACHED).astype(jnp.int32)
    res = run_batched(flat.grasp, flat.params, states, convention_code(convention), chunk,
                      n_dev)
    return unflatten(res, flat.batch)


def internal_force_basis(grasp: Grasp, states, *, convention: str = "paper",
                         rank_rtol: float = QualityParams.rank_rtol):
    """Return the controllable internal forces of one configuration of one grasp.

    Args:
      grasp: an unbatched Grasp. states: (nc,) contact states.
      convention: "paper" or "syngrasp". rank_rtol: relative rank tolerance.

    Returns:
      ``(f0, E, rank, feasible)``: the particular reduced force (3 nc,) ``-G_K^R w``, the
      orthonormal basis E (3 nc, rank) in reduced coordinates (per contact the components
      of its selection basis), its rank, and whether ``K^(1/2) G^T`` has rank 6.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(5))
      >>> f0, E, rank, feasible = jaxgrasp.internal_force_basis(
      ...     g, [3, 3, 1, 1, 2], convention="syngrasp")
      >>> rank, feasible
      (1, True)
    """
    checked_params(grasp, _given(None), convention)
    if grasp.batch_shape:
        raise ValueError(f"grasp: expected an unbatched grasp, got batch shape {grasp.batch_shape}")
    states = check_states(states, grasp)
    f0, E, ycols, feasible = basis_one(grasp, states, convention_code(convention),
                                       float(rank_rtol))
    cols = np.asarray(ycols)
    return f0, E[:, cols], int(cols.sum()), bool(feasible)
