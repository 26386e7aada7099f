"""A :class:`jaxgrasp.Squeeze` as the control vector of a simulated hand.

A position servo ``a`` pulls its actuator length ``l_a = m_a^T q`` towards its control with
stiffness kp, so a joint reference change ``dq`` is the control change ``m_a^T dq``; a
motor's control is its force. The grasp's Kq must be the servos' joint-space stiffness
(:func:`jaxgrasp.mujoco.joint_stiffness` builds it, as every grasp taken from a scene here
has): then ``ctrl = l(q) + M dq`` drives the hand to the squeeze's forces in the
quasistatic model. docs/squeeze.md.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from jaxgrasp._result import Status
from jaxgrasp.mujoco._datasets import DatasetScene
from jaxgrasp.mujoco._presets import SimHand, dense_moment, is_position


@dataclasses.dataclass(frozen=True)
class Controls:
    """The controls of a squeeze.

    Attributes:
      ctrl: (nu,) the hand actuators' controls (the hand's actuator order), clipped to their
        control ranges.
      force: (nu,) the actuator forces that balance the squeeze's joint torques
        (least squares of ``M^T f = tau``; N or N m).
      n_clipped: controls that were beyond their actuator's control range (clipped).
      n_force_limited: actuators whose balancing force is beyond their force range (MuJoCo
        clips the force itself).
      position: (nu,) bool, the position servos (the others are motors).
    """

    ctrl: np.ndarray
    force: np.ndarray
    n_clipped: int
    n_force_limited: int
    position: np.ndarray


def _hand_state(hand, qpos):
    """``(model, data, hand, actuator ids, M)`` of ``hand`` (a DatasetScene or a SimHand)
    at posture ``qpos``, on a scratch MjData (the scene's own data is left as it is); M
    (nu, nq): the hand actuators' moment arms on its dofs."""
    if isinstance(hand, SimHand):
        model, sim = hand.model, hand
        adr = np.array([model.jnt_qposadr[model.joint(n).id] for n in hand.joint_names], int)
        data = mujoco.MjData(model)
    elif isinstance(hand, DatasetScene):
        model, sim, adr = hand.model, hand.hand, np.asarray(hand.qpos_adr, int)
        data = mujoco.MjData(model)
        data.qpos[:] = hand.data.qpos
    else:
        raise TypeError(f"hand: expected a jaxgrasp.mujoco.SimHand or DatasetScene, got "
                        f"{type(hand).__name__}")
    q = np.asarray(qpos, float)
    if q.shape != adr.shape or not np.all(np.isfinite(q)):
        raise ValueError(f"qpos: expected {adr.size} finite joint positions (the grasp "
                         f"posture), got shape {q.shape}")
    data.qpos[adr] = q
    mujoco.mj_fwdPosition(model, data)
    acts = np.array([model.actuator(a).id for a in sim.actuator_names], int)
    M = dense_moment(model, data)[acts][:, np.asarray(sim.dof_adr, int)]
    return model, data, sim, acts, M


def squeeze_controls(hand, qpos, sq) -> Controls:
    """Return the controls that realise ``sq`` (one grasp's :class:`jaxgrasp.Squeeze`) on a
    simulated hand at its grasp posture ``qpos``.

    Position servos get ``ctrl = l(qpos) + M dq`` (the actuator lengths at the grasp
    posture plus the joint reference change through the transmission); motors get the
    forces ``f`` of ``M^T f = tau`` (least squares) over their gain. Controls beyond an
    actuator's control range are clipped and counted; balancing forces beyond its force
    range are counted.

    Args:
      hand: the :class:`DatasetScene` the grasp was taken from (``qpos``: the dataset's
        joints, in its order), or a :class:`SimHand` (``qpos``: its ``joint_names``).
      qpos: the grasp posture.
      sq: the :class:`jaxgrasp.Squeeze` of that grasp (unbatched; status CONVERGED or
        INEXACT), its joints in the hand's dof order (the grasp's J columns).
    """
    dq, tau = np.asarray(sq.dq, float), np.asarray(sq.tau, float)
    if dq.ndim != 1:
        raise ValueError(f"sq: expected one grasp's Squeeze, got dq of shape {dq.shape} "
                         "(index a batch first)")
    status = int(np.asarray(sq.status))
    if status not in (Status.CONVERGED, Status.INEXACT):
        raise ValueError(f"sq: its status is {Status(status).name}: no command to realise")
    model, data, sim, acts, M = _hand_state(hand, qpos)
    if dq.shape != (M.shape[1],):
        raise ValueError(f"sq: expected {M.shape[1]} joints (the hand's), got {dq.size}")
    position = np.array([is_position(model, int(a)) for a in acts], bool)
    force = np.linalg.lstsq(M.T, tau, rcond=1e-10)[0]
    gain = model.actuator_gainprm[acts, 0]
    ctrl = np.where(position, data.actuator_length[acts] + M @ dq,
                    force / np.where(gain != 0, gain, 1.0))
    limited = model.actuator_ctrllimited[acts].astype(bool)
    lo, hi = model.actuator_ctrlrange[acts, 0], model.actuator_ctrlrange[acts, 1]
    out = limited & ((ctrl < lo) | (ctrl > hi))
    ctrl = np.where(limited, np.clip(ctrl, lo, hi), ctrl)
    flim = model.actuator_forcelimited[acts].astype(bool)
    flo, fhi = model.actuator_forcerange[acts, 0], model.actuator_forcerange[acts, 1]
    over = flim & ((force < flo) | (force > fhi))
    return Controls(ctrl=ctrl, force=force, n_clipped=int(out.sum()),
                    n_force_limited=int(over.sum()), position=position)


def contact_fmax(hand, qpos, grasp) -> np.ndarray:
    """(nc,) per contact, the largest normal force it can carry alone within the actuators'
    force ranges: ``min_a |range_a| / |f_a|`` with ``f`` the actuator forces that balance a
    unit normal force there (``M^T f = J_i^T n_i``, least squares). ``grasp``: the Grasp
    taken from ``hand`` at ``qpos``, or its arrays (a dict with ``J`` and ``normals``,
    :func:`grasp_arrays`'s). Actuators without a
    force range do not limit; a contact no limited actuator holds gets ``inf``."""
    model, data, sim, acts, M = _hand_state(hand, qpos)
    get = grasp.get if isinstance(grasp, dict) else lambda k: getattr(grasp, k)
    n = np.asarray(get("normals"), float)
    J = np.asarray(get("J"), float).reshape(len(n), 3, -1)
    tau = np.einsum("ikq,ik->qi", J, n)  # (nq, nc) joint torques of unit normal forces
    f = np.linalg.lstsq(M.T, tau, rcond=1e-10)[0]  # (nu, nc)
    flim = model.actuator_forcelimited[acts].astype(bool)
    reach = np.minimum(np.abs(model.actuator_forcerange[acts, 0]),
                       np.abs(model.actuator_forcerange[acts, 1]))
    with np.errstate(divide="ignore"):
        ratio = np.where(flim[:, None] & (np.abs(f) > 1e-12),
                         reach[:, None] / np.abs(f), np.inf)
    return ratio.min(0)


def body_contact_forces(scene) -> dict:
    """{hand body name: (3,) world force it exerts on the object} summed over MuJoCo's
    active hand-object contacts of a :class:`DatasetScene`'s current state (the forces
    after the last step; ``mj_contactForce``, whose normal points from geom1 to geom2)."""
    m, d = scene.model, scene.data
    out: dict = {}
    f6 = np.zeros(6)
    for k in range(d.ncon):
        c = d.contact[k]
        if c.exclude or c.efc_address < 0:
            continue
        b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
        if scene.oid not in (b1, b2):
            continue
        hand_body = b1 if b2 == scene.oid else b2
        if not scene.hand_bodies[hand_body]:
            continue
        mujoco.mj_contactForce(m, d, k, f6)
        world = np.asarray(c.frame).reshape(3, 3).T @ f6[:3]  # on geom2, from geom1
        on_object = world if b2 == scene.oid else -world
        name = m.body(hand_body).name
        out[name] = out.get(name, np.zeros(3)) + on_object
    return out
