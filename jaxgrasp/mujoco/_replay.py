"""Stored grasps (hand, object, object pose, joint positions) replayed in MuJoCo: the Grasp
of a stored posture, and the physics labels of a grasp (the largest push it holds)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from jaxgrasp.mujoco._presets import SimHand
from jaxgrasp.mujoco._simulate import Drive, GraspObject, build_scene, mesh_points

#: the push directions of :func:`hold_levels`, in the world frame: +x, -x, +y, -y, +z, -z
DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                      float)
DIRECTION_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z")


def _pose(object_pose) -> np.ndarray:
    """(7,) position and unit quaternion from a (7,) array or a (pos (3,), quat (4,)) pair."""
    if isinstance(object_pose, (tuple, list)) and len(object_pose) == 2:
        pose = np.r_[np.asarray(object_pose[0], float), np.asarray(object_pose[1], float)]
    else:
        pose = np.asarray(object_pose, float)
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError("object_pose: expected a finite (7,) array (x, y, z, qw, qx, qy, qz) "
                         f"or a (pos, quat) pair, got shape {pose.shape}")
    q = np.linalg.norm(pose[3:])
    if not q > 0:
        raise ValueError("object_pose: the quaternion is zero")
    return np.r_[pose[:3], pose[3:] / q]


def stored_scene(hand: SimHand, obj: GraspObject, object_pose, qpos, *, gravity=None,
                 gravity_frame: str = "world", solver_iterations: int = 50):
    """The scene of a stored grasp at rest: (model, data, object body id).

    The hand's joints are at ``qpos`` (``hand.joint_names`` order), the object's free joint
    at ``object_pose`` (world frame, as :class:`PoseInfo` stores it), every velocity zero;
    ``data`` holds the forward quantities (``mj_forward``), with the controls of the
    closed hand (:class:`Drive` at its target) applied."""
    qpos = np.asarray(qpos, float)
    if qpos.shape != (hand.nq,) or not np.all(np.isfinite(qpos)):
        raise ValueError(f"qpos: expected a finite ({hand.nq},) array of joint positions in "
                         f"hand.joint_names order, got shape {qpos.shape}")
    pose = _pose(object_pose)
    model, data, oid = build_scene(hand, obj, gravity, gravity_frame, solver_iterations)
    for name, value in zip(hand.joint_names, qpos):
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = value
    adr = model.jnt_qposadr[model.body_jntadr[oid]]
    data.qpos[adr: adr + 7] = pose
    mujoco.mj_forward(model, data)
    Drive(hand, model, data)(0)
    mujoco.mj_forward(model, data)
    return model, data, oid


def grasps_from_qpos(hand: SimHand, obj: GraspObject, object_pose, qpos, **kwargs):
    """Turn a stored grasp into a :class:`jaxgrasp.Grasp` without simulating the closing.

    A stored grasp is what grasp datasets keep: the hand, the object, the object's pose and
    the hand's joint positions. The scene is set up at that state at rest
    (:func:`stored_scene`) and read as :func:`grasp_from_sim` reads its final state: the
    contacts that carry force, J, S, Kq, the object's weight as ``w``. Replaying the
    ``(info.object_pose, info.qpos)`` of a simulated grasp gives that grasp back (the same
    contacts; the normal forces, which only weight the merging of near-duplicate contacts,
    are those of the state at rest).

    Args:
      hand: a SimHand. obj: a GraspObject (its ``pos`` / ``quat`` are not used).
      object_pose: (7,) (x, y, z, qw, qx, qy, qz) in the world frame, or a (pos, quat)
        pair; for several grasps an (n, 7) array.
      qpos: (nq,) joint positions in ``hand.joint_names`` order; (n, nq) for several.
      **kwargs: gravity, gravity_frame, solver_iterations (:func:`stored_scene`), and S,
        synergies, Kq, contact_stiffness, default_joint_stiffness, merge_radius,
        merge_angle_deg (:func:`grasp_from_sim`).

    Returns:
      For one grasp (``qpos`` of shape (nq,)): (Grasp or None, PoseInfo), None when no
      contact carries force. For several: a :class:`SimGrasps`, where a grasp that fails
      is flagged in its PoseInfo and never stops the others.
    """
    from jaxgrasp.mujoco._extract import PoseInfo, each_flagged, grasp_at

    q = np.asarray(qpos, float)
    if q.ndim == 2:
        poses = np.asarray(object_pose, float)
        if poses.shape != (len(q), 7):
            raise ValueError(f"object_pose: expected shape ({len(q)}, 7) for {len(q)} "
                             f"postures, got {poses.shape}")
        return each_flagged(lambda pq: grasps_from_qpos(hand, obj, *pq, **kwargs),
                            [((p, qq), dict(qpos=qq, object_pose=p)) for p, qq in zip(poses, q)])
    scene = {k: kwargs.pop(k) for k in ("gravity", "gravity_frame", "solver_iterations")
             if k in kwargs}
    model, data, oid = stored_scene(hand, obj, object_pose, q, **scene)
    info = PoseInfo(held=True, reason="", displacement=0.0, n_raw_contacts=0, n_contacts=0,
                    n_steps=0, qpos=q.copy(), object_pose=_pose(object_pose))
    return grasp_at(model, data, oid, hand, info, **kwargs)


@dataclasses.dataclass(frozen=True)
class HoldLevels:
    """The physics labels of one grasp: the largest push it holds in each direction.

    Attributes:
      force: (6,) the largest force held along +x, -x, +y, -y, +z, -z (world frame), in
        multiples of the object's weight: 0 or in [min_level, max_level].
      torque: (6,) the largest torque held about the same axes, in multiples of the weight
        times ``torque_arm``; all zero when torques were not tested.
      success: holds 1 weight in all six force directions.
      unstable: push tests whose simulation became unstable (counted as not held).
      torque_arm: metres.
    """

    force: np.ndarray
    torque: np.ndarray
    success: bool
    unstable: int
    torque_arm: float

    @property
    def weakest(self) -> float:
        """The smallest force level over the six directions."""
        return float(np.min(self.force))


def bounding_radius(obj: GraspObject) -> float:
    """The radius of the object's bounding sphere about its centre, metres."""
    s = np.asarray(obj.size, float)
    if obj.shape == "mesh":
        return float(np.linalg.norm(mesh_points(obj), axis=1).max())
    if obj.shape == "sphere":
        return float(s[0])
    if obj.shape == "box":
        return float(np.linalg.norm(s))
    return float(np.hypot(s[0], s[1]))


def _angle(q0, q) -> float:
    return float(2.0 * np.arccos(min(1.0, abs(float(np.dot(q0, q))))))


def _holds(model, template, oid, hand, wrench, n_settle, n_dwell, move_tol, turn_tol):
    """From the stored state ``template``: settle ``n_settle`` steps, then push with the
    constant ``wrench`` (6,) for ``n_dwell`` steps; return (held, unstable)."""
    data = mujoco.MjData(model)
    mujoco.mj_copyData(data, model, template)
    drive = Drive(hand, model, data)
    for k in range(n_settle):
        drive(k)
        mujoco.mj_step(model, data)
    p0, q0 = data.xpos[oid].copy(), data.xquat[oid].copy()
    data.xfrc_applied[oid] = wrench
    for k in range(n_dwell):
        drive(n_settle + k)
        mujoco.mj_step(model, data)
        if not np.all(np.isfinite(data.qpos)) or data.warning[
                mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            return False, True
        if (np.linalg.norm(data.xpos[oid] - p0) >= move_tol
                or _angle(q0, data.xquat[oid]) >= turn_tol):
            return False, False
    return True, False


def _largest(holds, min_level, max_level, bisections):
    """The largest level in {0} U [min_level, max_level] that ``holds(level) -> (held,
    unstable)`` holds, by bisection in log scale after testing level 1; (level, unstable)."""
    bad = 0

    def test(level):
        nonlocal bad
        held, unstable = holds(level)
        bad += unstable
        return held

    if test(1.0):
        lo, hi = 1.0, max_level
        if test(max_level):
            return max_level, bad
    else:
        lo, hi = min_level, 1.0
        if not test(min_level):
            return 0.0, bad
    for _ in range(bisections):
        mid = float(np.sqrt(lo * hi))
        lo, hi = (mid, hi) if test(mid) else (lo, mid)
    return lo, bad


def hold_levels(hand: SimHand, obj: GraspObject, object_pose, qpos, *, torques: bool = True,
                max_level: float = 10.0, min_level: float = 0.25, dwell_time: float = 0.15,
                settle_time: float = 0.05, bisections: int = 3, move_tol: float = 0.02,
                turn_tol_deg: float = 15.0, torque_arm=None,
                solver_iterations: int = 50) -> HoldLevels:
    """Label a stored grasp by physics: the largest push it holds in each direction.

    From the grasp at rest (:func:`stored_scene`) with gravity off and the hand's closing
    controls on, the object is pushed by a constant external force along +x, -x, +y, -y,
    +z, -z (world frame) of ``level`` times its weight; after ``settle_time`` seconds
    without push, the grasp holds the level if over ``dwell_time`` seconds of push the
    object moves less than ``move_tol`` metres and turns less than ``turn_tol_deg``
    degrees. Every test starts again from the stored state. The label of a direction is the
    largest level held in [``min_level``, ``max_level``] (0 if it does not hold
    ``min_level``): level 1 is tested first, then the bounds, then ``bisections`` halvings
    in log scale (the level is a lower bound within a factor ``(max_level)^(2^-bisections)``).
    A constant push, not a ramp in time: under a ramp an unresisted object reaches 2 cm only
    once the push has grown to ~1.7 weights (0.5 s ramp to 10), so it would "hold" 1 weight;
    a constant push of 0.25 weights moves a free object 2.8 cm in 0.15 s. With
    ``torques``, the same for torques about the three axes, in units of the weight times
    ``torque_arm`` (default the object's bounding radius). A test whose simulation becomes
    unstable counts as not held.

    Returns:
      A :class:`HoldLevels`; ``success`` is holding 1 weight in all six force directions.
    """
    if not max_level >= 1.0 or not 0 < min_level <= 1.0:
        raise ValueError(f"max_level: expected >= 1, min_level: expected in (0, 1], got "
                         f"{max_level}, {min_level}")
    if not dwell_time > 0 or not settle_time >= 0 or int(bisections) < 0:
        raise ValueError("dwell_time: expected > 0, settle_time >= 0, bisections >= 0")
    arm = bounding_radius(obj) if torque_arm is None else float(torque_arm)
    model, template, oid = stored_scene(hand, obj, object_pose, qpos,
                                        solver_iterations=solver_iterations)
    weight = float(model.body_subtreemass[oid]) * float(np.linalg.norm(model.opt.gravity))
    model.opt.gravity[:] = 0.0
    dt = model.opt.timestep
    n_settle, n_dwell = int(round(settle_time / dt)), max(1, int(round(dwell_time / dt)))
    levels = {"force": np.zeros(6), "torque": np.zeros(6)}
    unstable = 0
    for kind in ("force", "torque") if torques else ("force",):
        unit = weight * (1.0 if kind == "force" else arm)
        for i, d in enumerate(DIRECTIONS):
            axis = np.r_[d, np.zeros(3)] if kind == "force" else np.r_[np.zeros(3), d]
            levels[kind][i], bad = _largest(
                lambda level: _holds(model, template, oid, hand, unit * level * axis,
                                     n_settle, n_dwell, move_tol, np.deg2rad(turn_tol_deg)),
                min_level, max_level, int(bisections))
            unstable += bad
    return HoldLevels(force=levels["force"], torque=levels["torque"],
                      success=bool(np.all(levels["force"] >= 1.0)), unstable=unstable,
                      torque_arm=arm)
