"""From a score to a squeeze: the synergy reference change that produces a result's forces.

The quasistatic model of the measures (docs/model.md) maps a change dz of the synergy
references to a change of the contact forces, ``delta lam = P_m dz`` with
``P_m = (I - G_K^R G) K J X S`` for the configuration's contacts (Prattichizzo, Malvezzi,
Bicchi, RSS 2010; Prattichizzo et al., IEEE T-RO 2013; Pozzi et al., RA-L 2017, Eq. (5)-(6)).
The optimum of PCR or PGR is ``lam* = lam0 + E y*`` with ``lam0 = -G_K^R w`` the particular
force of the external wrench and E a basis of range(P_m); so ``P_m dz = lam* - lam0`` has a
solution, and its least-norm one is the command that realises the optimum. docs/squeeze.md
gives the equations, their sources and the units.

P_m is built by the engine's own functions (``_configuration.configuration_system`` and
``_forces.internal_force_map``, which ``internal_force_maps`` builds E from) for the result's states and convention, in JAX and
without LAPACK; the least-norm solve is a batched NumPy SVD on the host.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._checks import check_mask, checked_params
from jaxgrasp._configuration import configuration_system
from jaxgrasp._forces import internal_force_map
from jaxgrasp._grasp import Grasp
from jaxgrasp._linalg import spd_solve_many
from jaxgrasp._params import QualityParams
from jaxgrasp._prepare import fill_padding, prepare
from jaxgrasp._result import QualityResult, Status
from jaxgrasp._states import DETACHED, convention_code

#: a squeeze is CONVERGED when P_m dz reproduces lam* - lam0 to this relative residual
RESIDUAL_TOL = 1e-9


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Squeeze:
    """The command that realises a result's optimal contact forces (batched like the result).

    Attributes:
      dz: (..., nz) the least-norm synergy reference change with ``P_m dz = lam* - lam0`` on
        the contacts the result's states keep (the grasp's synergy units: a MuJoCo hand's
        actuator lengths, m or rad).
      dq: (..., nq) ``S dz``, the joint reference change (rad or m).
      tau: (..., nq) ``J^T lam*``, the joint torques that balance the optimum at equilibrium
        (N m or N: the command of a torque-driven hand).
      lam: (..., 3 nc) the result's world-frame forces lam* (N), zero on detached contacts.
      lam0: (..., 3 nc) the particular force ``-G_K^R w`` of the result's configuration.
      residual: ``|P_m dz - (lam* - lam0)| / |lam*|``.
      rank: the rank of P_m counted in the least-norm solve.
      status: int, a :class:`jaxgrasp.Status` of the command: CONVERGED when the residual
        is at most ``RESIDUAL_TOL``, INEXACT when it is larger; a result that is INFEASIBLE,
        NONFINITE or INVALID gives NaN fields and its status. Whether ``lam*`` is the
        optimum is the result's own status (a MAX_STEPS result's forces are reproduced
        all the same).
    """

    dz: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    lam: np.ndarray
    lam0: np.ndarray
    residual: np.ndarray
    rank: np.ndarray
    status: np.ndarray

    @property
    def converged(self) -> np.ndarray:
        """Whether the command reproduces a certified optimum (status CONVERGED)."""
        return self.status == Status.CONVERGED


def _force_map_one(grasp: Grasp, states, convention, rank_rtol: float):
    """``(P_m, lam0)`` of one grasp's configuration ``states`` in world coordinates:
    (3 nc, nz) and (3 nc,)."""
    pre = prepare(grasp, QualityParams(), convention, tables=False)
    system = configuration_system(pre, states, rank_rtol)
    XS = spd_solve_many(system.A, system.rhs)  # (Kq + W^T W)^-1 Kq S
    maps = system.maps
    nc, nz = states.shape[0], XS.shape[1]
    # P_m in the configuration's components, the map whose range the engine's E spans
    M, _ = internal_force_map(maps, XS, pre.J_blocks, system.B)
    Pm = jnp.einsum("ikl,ilz->ikz", system.B, M.reshape(nc, 3, nz)).reshape(3 * nc, nz)
    lam0 = jnp.einsum("ikl,il->ik", system.B, maps.f0.reshape(nc, 3)).reshape(3 * nc)
    ok = maps.feasible & ~pre.standin
    return jnp.where(ok, Pm, 0.0), jnp.where(ok, lam0, 0.0)


@functools.partial(jax.jit, static_argnames=("rank_rtol",))
def _force_maps(grasp, states, convention, rank_rtol):
    return jax.vmap(lambda g, s: _force_map_one(g, s, convention, rank_rtol))(grasp, states)


def _least_norm(Pm, rhs, rtol: float):
    """Per row, the least-norm ``dz`` with ``Pm dz = rhs`` (singular values below ``rtol``
    times the largest count as zero) and the rank used: (n, nz), (n,)."""
    U, s, Vt = np.linalg.svd(Pm, full_matrices=False)
    keep = s > rtol * s[:, :1]
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    coef = np.einsum("nkr,nk->nr", U, rhs) * inv
    return np.einsum("nrz,nr->nz", Vt, coef), keep.sum(1)


def squeeze(grasp: Grasp, result: QualityResult, params: QualityParams | None = None, *,
            convention: str = "paper", contact_mask=None) -> Squeeze:
    """Return the synergy reference change that produces ``result``'s contact forces.

    ``result`` is :func:`jaxgrasp.pcr`'s or :func:`jaxgrasp.pgr`'s result of ``grasp``
    (computed with the same ``convention`` and ``contact_mask``). For its configuration
    (``result.states``) the forces are ``lam = lam0 + P_m dz``; the returned ``dz`` is the
    least-norm solution of ``P_m dz = result.lam - lam0``, ``dq = S dz`` and
    ``tau = J^T result.lam`` (docs/squeeze.md).

    Args:
      grasp: the Grasp the result was computed for (batched like it).
      result: a :class:`jaxgrasp.QualityResult` of ``grasp``.
      params: the QualityParams of the result; only ``rank_rtol`` is used (the relative
        singular-value cut of the least-norm solve).
      convention: "paper" or "syngrasp", as the result was computed.
      contact_mask: the result's ``contact_mask`` (padded contacts are detached).

    Returns:
      A :class:`Squeeze` of NumPy arrays, batched like the grasp.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(3))
      >>> sq = jaxgrasp.squeeze(g, jaxgrasp.pcr(g))
      >>> sq.dz.shape, bool(sq.residual < 1e-9), jaxgrasp.Status(int(sq.status)).name
      ((6,), True, 'CONVERGED')
    """
    params = checked_params(grasp, params, convention)
    if not isinstance(result, QualityResult):
        raise TypeError(f"result: expected a jaxgrasp.QualityResult (of pcr or pgr), got "
                        f"{type(result).__name__}")
    batch, nc, nq, nz = grasp.batch_shape, grasp.nc, grasp.nq, grasp.nz
    states = np.asarray(result.states)
    lam = np.asarray(result.lam, np.float64)
    if states.shape != batch + (nc,) or lam.shape != batch + (3 * nc,):
        raise ValueError(f"result: expected the result of this grasp, states {batch + (nc,)} "
                         f"and lam {batch + (3 * nc,)}, got {states.shape} and {lam.shape}")
    if not np.isin(states, (1, 2, 3)).all():
        raise ValueError("result: states must be 1 (attached), 2 (sliding) or 3 (detached)")
    contact_mask = check_mask(contact_mask, batch, nc)
    n = int(np.prod(batch)) if batch else 1
    flat = jax.tree_util.tree_map(lambda x: jnp.reshape(x, (n,) + x.shape[len(batch):]), grasp)
    states = states.reshape(n, nc)
    lam = lam.reshape(n, 3 * nc)
    if contact_mask is not None:
        mask = np.asarray(contact_mask).reshape(n, nc)
        points, normals, J, stiff = fill_padding(mask, flat.points, flat.normals, flat.J,
                                                 flat.center, flat.contact_stiffness)
        flat = flat.replace(points=points, normals=normals, J=J, contact_stiffness=stiff)
        states = np.where(mask, states, DETACHED)
    Pm, lam0 = _force_maps(flat, jnp.asarray(states, jnp.int32), convention_code(convention),
                           float(params.rank_rtol))
    Pm, lam0 = np.asarray(Pm), np.asarray(lam0)
    status_in = np.asarray(result.status).reshape(n).astype(np.int32)
    usable = np.isin(status_in, (Status.CONVERGED, Status.MAX_STEPS, Status.STALLED,
                                 Status.UNCONVERGED_CANDIDATES))
    usable &= np.isfinite(Pm).all((1, 2)) & np.isfinite(lam).all(1)
    target = np.where(usable[:, None], lam - lam0, 0.0)
    dz, rank = _least_norm(np.where(usable[:, None, None], Pm, 0.0), target,
                           float(params.rank_rtol))
    err = np.linalg.norm(np.einsum("nkz,nz->nk", Pm, dz) - target, axis=1)
    scale = np.linalg.norm(lam, axis=1)
    residual = np.where(scale > 0, err / np.where(scale > 0, scale, 1.0), err)
    S = np.asarray(flat.S)
    Jm = np.asarray(flat.J)
    dq = np.einsum("nqz,nz->nq", S, dz)
    tau = np.einsum("nkq,nk->nq", Jm, lam)
    status = np.where(
        ~usable, np.where(status_in == Status.CONVERGED, Status.NONFINITE, status_in),
        np.where(residual <= RESIDUAL_TOL, Status.CONVERGED, Status.INEXACT))
    nan = lambda x: np.where(usable.reshape((n,) + (1,) * (x.ndim - 1)), x, np.nan)  # noqa: E731
    shape = lambda x: x.reshape(batch + x.shape[1:])  # noqa: E731
    return Squeeze(dz=shape(nan(dz)), dq=shape(nan(dq)), tau=shape(nan(tau)),
                   lam=shape(nan(lam)), lam0=shape(nan(lam0)),
                   residual=shape(nan(residual)), rank=shape(np.where(usable, rank, 0)),
                   status=shape(status.astype(np.int32)))
