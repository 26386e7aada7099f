"""From a simulated grasp to a :class:`jaxgrasp.Grasp`: contacts, Jacobians, actuation,
stiffness."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from jaxgrasp._grasp import Grasp, group_by_nc, make_grasp
from jaxgrasp.mujoco._presets import (
    DEFAULT_CONTACT_STIFFNESS, DEFAULT_JOINT_STIFFNESS, SimHand, dense_moment, is_position,
)
from jaxgrasp.mujoco._simulate import GraspObject, PoseInfo, object_pair, simulate_grasp

def hand_contacts(model, data, oid: int, *, merge_radius: float = 0.005,
                  merge_angle_deg: float = 20.0, force_tol: float = 1e-6):
    """Return the hand-object contacts: points, inward normals, hand bodies, normal forces.

    MuJoCo contact i has ``pos`` (midway between the two surfaces) and ``frame[:3]``, the
    normal from geom1 to geom2; it is flipped where the object is geom1 so that every normal
    points from the hand into the object. Contacts with normal force <= ``force_tol`` N
    (inactive constraints) are dropped. Contacts on the same hand body closer than
    ``merge_radius`` with normals within ``merge_angle_deg`` (the several points MuJoCo
    gives a mesh or box pair on one patch) are merged into one: the normal-force-weighted
    mean position and the normalised weighted mean normal, with the summed force. Distinct
    points of one patch farther apart (a box face on the palm) stay separate contacts.

    Returns:
      points (nc, 3), normals (nc, 3) unit inward, bodies (nc,) hand body ids,
      forces (nc,) normal forces in N, n_raw (int, active contacts before merging).
    """
    raw = []
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        pair = object_pair(model, c, oid)
        if pair is None:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        if not f6[0] > force_tol:
            continue
        geom, sign = pair
        raw.append((int(model.geom_bodyid[geom]), c.pos.copy(), sign * c.frame[:3].copy(), f6[0]))
    cos_max = np.cos(np.deg2rad(merge_angle_deg))
    clusters: list[list] = []  # [body, sum f p, sum f n, sum f, anchor p, anchor n]
    for body, p, n, f in raw:
        for cl in clusters:
            if (cl[0] == body and np.linalg.norm(p - cl[4]) < merge_radius
                    and n @ cl[5] > cos_max):
                cl[1] += f * p
                cl[2] += f * n
                cl[3] += f
                break
        else:
            clusters.append([body, f * p, f * n, f, p, n])
    points = np.array([cl[1] / cl[3] for cl in clusters]).reshape(-1, 3)
    normals = np.array([cl[2] / np.linalg.norm(cl[2]) for cl in clusters]).reshape(-1, 3)
    bodies = np.array([cl[0] for cl in clusters], int)
    forces = np.array([cl[3] for cl in clusters])
    return points, normals, bodies, forces, len(raw)


def contact_jacobian(model, data, points, bodies, dof_adr) -> np.ndarray:
    """Return J (3 nc, nq): world translational Jacobian of each contact point as a point
    of its hand body (``mj_jac``), columns = the hand's dofs ``dof_adr`` only (the object's
    free joint is not a hand joint). Needs ``data``'s kinematics (``mj_kinematics``)."""
    dof_adr = np.asarray(dof_adr, int)
    J = np.zeros((3 * len(points), len(dof_adr)))
    jacp = np.zeros((3, model.nv))
    for i, (p, b) in enumerate(zip(points, bodies)):
        mujoco.mj_jac(model, data, jacp, None, np.asarray(p, float), int(b))
        J[3 * i: 3 * i + 3] = jacp[:, dof_adr]
    return J


def _tendon_jacobian(model, data) -> np.ndarray:
    if model.ntendon == 0:
        return np.zeros((0, model.nv))
    if hasattr(data, "ten_J_rownnz"):  # sparse layout of some MuJoCo versions
        T = np.zeros((model.ntendon, model.nv))
        mujoco.mju_sparse2dense(T, data.ten_J, data.ten_J_rownnz, data.ten_J_rowadr,
                                data.ten_J_colind)
        return T
    return np.asarray(data.ten_J).reshape(model.ntendon, model.nv)


def _poly_slope(coef, x) -> float:
    """d/dx of c0 + c1 x + c2 x^2 + c3 x^3 + c4 x^4."""
    return coef[1] + 2 * coef[2] * x + 3 * coef[3] * x ** 2 + 4 * coef[4] * x ** 3


def equality_rows(model, data, dof_adr) -> np.ndarray:
    """Return C (ne, nq): the linearised active joint and tendon equalities on the hand's
    dofs, ``C dq = 0`` (``dq_1 - p'(q_2 - q_2^0) dq_2 = 0`` for ``q_1 - q_1^0 =
    p(q_2 - q_2^0)``, MuJoCo's mjEQ_JOINT / mjEQ_TENDON polycoef rule, evaluated at the
    current posture). Other equality types (weld, connect) are not couplings of the hand's
    joints and are ignored."""
    dof_adr = np.asarray(dof_adr, int)
    col = {int(a): i for i, a in enumerate(dof_adr)}
    rows = []
    T = None
    for e in range(model.neq):
        if not data.eq_active[e]:
            continue
        kind = int(model.eq_type[e])
        coef = model.eq_data[e, :5]
        row = np.zeros(model.nv)
        if kind == int(mujoco.mjtEq.mjEQ_JOINT):
            j1, j2 = model.eq_obj1id[e], model.eq_obj2id[e]
            row[model.jnt_dofadr[j1]] = 1.0
            if j2 >= 0:
                x = data.qpos[model.jnt_qposadr[j2]] - model.qpos0[model.jnt_qposadr[j2]]
                row[model.jnt_dofadr[j2]] -= _poly_slope(coef, x)
        elif kind == int(mujoco.mjtEq.mjEQ_TENDON):
            if T is None:
                T = _tendon_jacobian(model, data)
            t1, t2 = model.eq_obj1id[e], model.eq_obj2id[e]
            row += T[t1]
            if t2 >= 0:
                x = data.ten_length[t2] - model.tendon_length0[t2]
                row -= _poly_slope(coef, x) * T[t2]
        else:
            continue
        if np.any(row[[d for d in range(model.nv) if d not in col]]):
            continue  # couples a hand joint to something outside the hand
        rows.append(row[dof_adr])
    return np.array(rows).reshape(-1, len(dof_adr))


def actuation_matrix(model, data, hand: SimHand, Kq: np.ndarray) -> np.ndarray:
    """Return S (nq, nu): the joint displacement per unit actuator length, one column per
    hand actuator, respecting the equality couplings.

    Actuator a's length is ``l_a = m_a^T q`` with ``m_a`` its moment arms (row a of
    MuJoCo's ``actuator_moment``: ``gear e_j`` for a joint actuator, the tendon's joint
    coefficients times gear for a tendon actuator). Its column of S is the smallest-energy
    joint motion that changes ``l_a`` by 1 while keeping the couplings ``C dq = 0``
    (:func:`equality_rows`): ``min 1/2 dq^T Kq dq`` s.t. ``m_a^T dq = 1, C dq = 0``,
    i.e. ``dq = Kq^-1 A^T (A Kq^-1 A^T)^+ e_1`` with ``A = [m_a^T; C]``. So a position
    servo on an uncoupled joint gives ``e_j / gear``, one on a coupled leader gives the
    leader's and its followers' slopes ``(1, p')``, and a tendon gives ``Kq^-1 m_a``
    normalised to unit tendon length. An actuator that cannot move within the couplings
    gets a zero column.
    """
    dof = np.asarray(hand.dof_adr, int)
    M = dense_moment(model, data)[:, dof]
    C = equality_rows(model, data, dof)
    acts = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in hand.actuator_names]
    S = np.zeros((len(dof), len(acts)))
    L = np.linalg.cholesky(Kq)
    for k, a in enumerate(acts):
        A = np.vstack([M[a][None, :], C])
        # Kq^-1 A^T via Cholesky solves
        KA = np.linalg.solve(L.T, np.linalg.solve(L, A.T))
        rhs = np.zeros(len(A))
        rhs[0] = 1.0
        lam, *_ = np.linalg.lstsq(A @ KA, rhs, rcond=1e-10)
        s = KA @ lam
        ok = abs(M[a] @ s - 1.0) < 1e-6 and (C.size == 0 or np.max(np.abs(C @ s)) < 1e-6)
        S[:, k] = s if ok else 0.0
    return S


def joint_stiffness(model, hand: SimHand, default: float = DEFAULT_JOINT_STIFFNESS,
                    data=None) -> np.ndarray:
    """Return Kq (nq, nq): the model's joint stiffness plus its position servos' stiffness.

    ``Kq = diag(jnt_stiffness) + sum_a kp_a m_a m_a^T`` over the hand's position actuators
    (``kp (ctrl - l)`` is a spring of stiffness kp on the actuator length ``l = m^T q``).
    Eigen-directions with (almost) no stiffness, below 1e-9 of ``max(largest, default)``
    (torque motors, unservoed joints), get ``default`` N m/rad, so Kq is positive definite.
    """
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    dof = np.asarray(hand.dof_adr, int)
    K = np.zeros((len(dof), len(dof)))
    for i, name in enumerate(hand.joint_names):
        K[i, i] = model.jnt_stiffness[model.joint(name).id]
    M = dense_moment(model, data)[:, dof]
    for name in hand.actuator_names:
        a = model.actuator(name).id
        if is_position(model, a):
            K += model.actuator_gainprm[a, 0] * np.outer(M[a], M[a])
    lam, V = np.linalg.eigh(0.5 * (K + K.T))
    floor = 1e-9 * max(lam.max(initial=0.0), default)
    lam = np.where(lam > floor, lam, default)
    return (V * lam) @ V.T


def grasp_from_sim(hand: SimHand, obj: GraspObject, *, gravity=None, S=None, synergies=None,
                   Kq=None, contact_stiffness=DEFAULT_CONTACT_STIFFNESS,
                   default_joint_stiffness: float = DEFAULT_JOINT_STIFFNESS,
                   merge_radius: float = 0.005, merge_angle_deg: float = 20.0,
                   **sim_kwargs) -> tuple[Grasp | None, PoseInfo]:
    """Simulate one grasp and return its :class:`jaxgrasp.Grasp` and a :class:`PoseInfo`.

    The Grasp is built from the final simulated state (after the hold phase):
    points / normals from :func:`hand_contacts`, J from :func:`contact_jacobian`, Kq from
    :func:`joint_stiffness`, S from :func:`actuation_matrix`, ``center`` the object's
    centre of mass and ``w = (m g, 0)``, the object's weight (world frame, moment about the
    centre zero), so that ``G lam = -w`` balances gravity. Kz is the identity (it does not
    change PCR or PGR: the controllable internal forces span range(P), which Kz does not
    affect).

    Args:
      hand: a SimHand. obj: a GraspObject.
      gravity: (3,) gravity (m/s^2), default the model's; in the palm frame with
        ``gravity_frame="palm"`` (a ``sim_kwargs`` entry).
      S: (nq, nz) synergy matrix in joint space, replacing the actuation matrix.
      synergies: (nu, nz) synergies in actuator coordinates: ``S = S_act @ synergies``.
      Kq: (nq, nq) joint stiffness replacing the model's.
      contact_stiffness: scalar or (3,) (tangential, tangential, normal), N/m.
      default_joint_stiffness: N m/rad for joint directions the model leaves without
        stiffness.
      merge_radius, merge_angle_deg: contact merging, see :func:`hand_contacts`.
      **sim_kwargs: close_time, settle_time, hold_time, tol, solver_iterations,
        weightless_closing (:func:`simulate_grasp`).

    Returns:
      (Grasp or None, PoseInfo): None when no contact carries force. A grasp whose object was
      not held is still returned (``info.held`` False, ``info.reason`` says why).
    """
    if S is not None and synergies is not None:
        raise ValueError("S and synergies: give at most one")
    model, data, oid, info = simulate_grasp(hand, obj, gravity=gravity, **sim_kwargs)
    mujoco.mj_forward(model, data)
    return grasp_at(model, data, oid, hand, info, S=S, synergies=synergies, Kq=Kq,
                    contact_stiffness=contact_stiffness,
                    default_joint_stiffness=default_joint_stiffness,
                    merge_radius=merge_radius, merge_angle_deg=merge_angle_deg)


def grasp_at(model, data, oid: int, hand: SimHand, info: PoseInfo, *, S=None, synergies=None,
             Kq=None, contact_stiffness=DEFAULT_CONTACT_STIFFNESS,
             default_joint_stiffness: float = DEFAULT_JOINT_STIFFNESS,
             merge_radius: float = 0.005, merge_angle_deg: float = 20.0):
    """The Grasp of a scene's current state (forward quantities computed) and ``info`` with
    its contact details; see :func:`grasp_from_sim` for the arguments."""
    if S is not None and synergies is not None:
        raise ValueError("S and synergies: give at most one")
    points, normals, bodies, forces, n_raw = hand_contacts(
        model, data, oid, merge_radius=merge_radius, merge_angle_deg=merge_angle_deg)
    names = tuple(model.body(int(b)).name for b in bodies)
    info = dataclasses.replace(info, n_raw_contacts=n_raw, n_contacts=len(points),
                               bodies=names, normal_forces=forces)
    if len(points) == 0:
        if info.held:
            info = dataclasses.replace(info, held=False, reason="no contact")
        return None, info
    nq = hand.nq
    if Kq is None:
        Kq = joint_stiffness(model, hand, default_joint_stiffness, data)
    Kq = np.asarray(Kq, float)
    if Kq.shape != (nq, nq):
        raise ValueError(f"Kq: expected shape ({nq}, {nq}), got {Kq.shape}")
    if S is None:
        S = actuation_matrix(model, data, hand, Kq)
        if synergies is not None:
            synergies = np.asarray(synergies, float)
            if synergies.ndim != 2 or synergies.shape[0] != hand.nu:
                raise ValueError(
                    f"synergies: expected shape ({hand.nu}, nz), got {synergies.shape}")
            S = S @ synergies
    J = contact_jacobian(model, data, points, bodies, hand.dof_adr)
    mass = float(model.body_subtreemass[oid])
    w = np.r_[mass * np.asarray(model.opt.gravity, float), np.zeros(3)]
    grasp = make_grasp(points, normals, J, S, center=data.xipos[oid].copy(),
                       contact_stiffness=contact_stiffness, Kq=Kq, w=w)
    return grasp, info


@dataclasses.dataclass(frozen=True)
class SimGrasps:
    """The grasps of a set of object poses.

    Attributes:
      grasps: one Grasp (or None when no contact carried force) per pose, in pose order.
      info: one PoseInfo per pose.
    """

    grasps: tuple[Grasp | None, ...]
    info: tuple[PoseInfo, ...]

    @property
    def held(self) -> np.ndarray:
        """(n_poses,) bool: the hand held the object."""
        return np.array([i.held for i in self.info], bool)

    def by_nc(self, held_only: bool = True) -> dict[int, tuple[np.ndarray, Grasp]]:
        """Group the grasps by number of contacts: ``{nc: (pose indices, batched Grasp)}``.

        Each group is one batched call of :func:`jaxgrasp.pcr` / :func:`jaxgrasp.pgr` with
        one compiled program per nc. Grasps of different nc can also share one call:
        :func:`jaxgrasp.stack` pads them to a common nc and returns the ``contact_mask`` to
        pass (the padded contacts then change nothing), one program for all of them.
        """
        keep = [k for k, (g, i) in enumerate(zip(self.grasps, self.info))
                if g is not None and (i.held or not held_only)]
        groups = group_by_nc([self.grasps[k] for k in keep])
        return {nc: (np.array(keep)[idx], batch) for nc, (idx, batch) in sorted(groups.items())}


def grasps_from_sim(hand: SimHand, obj: GraspObject, poses: Sequence, **kwargs) -> SimGrasps:
    """Simulate a grasp for each object pose; a failing pose is flagged, never dropped.

    Args:
      hand: a SimHand. obj: a GraspObject (its own pose is ignored).
      poses: a sequence of ``pos`` (3,) or ``(pos (3,), quat (4,))`` in the palm frame.
      **kwargs: as for :func:`grasp_from_sim`.

    Returns:
      A :class:`SimGrasps` with one entry per pose; an exception inside one pose's
      simulation becomes ``info.reason`` (``held`` False) and the other poses go on.
    """
    def one(pose):
        if len(pose) == 2 and np.shape(pose[0]) == (3,):
            pos, quat = pose
        else:
            pos, quat = pose, (1.0, 0.0, 0.0, 0.0)
        return grasp_from_sim(hand, obj.replace(pos=tuple(np.asarray(pos, float)),
                                                quat=tuple(np.asarray(quat, float))), **kwargs)

    return each_flagged(one, [(pose, {}) for pose in poses])


def each_flagged(fn, items) -> SimGrasps:
    """``fn(item)`` -> (Grasp or None, PoseInfo) for each ``(item, failed)`` of ``items``;
    an item whose call raises ValueError, RuntimeError or LinAlgError gets None and a
    PoseInfo saying why (``held`` False, the ``failed`` fields, e.g. ``qpos``), and the
    others go on: one bad grasp never stops a batch."""
    grasps, infos = [], []
    for item, failed in items:
        try:
            g, info = fn(item)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as err:
            g, info = None, PoseInfo(held=False, reason=f"error: {err}", displacement=np.nan,
                                     n_raw_contacts=0, n_contacts=0, n_steps=0, **failed)
        grasps.append(g)
        infos.append(info)
    return SimGrasps(tuple(grasps), tuple(infos))
