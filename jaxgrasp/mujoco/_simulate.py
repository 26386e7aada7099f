"""Objects, scenes and the closing simulation of a hand on an object."""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from jaxgrasp.mujoco._presets import SimHand, dense_moment, is_position

_SHAPES = {"sphere": (mujoco.mjtGeom.mjGEOM_SPHERE, 1), "box": (mujoco.mjtGeom.mjGEOM_BOX, 3),
           "cylinder": (mujoco.mjtGeom.mjGEOM_CYLINDER, 2),
           "mesh": (mujoco.mjtGeom.mjGEOM_MESH, 1)}
MESH_SUFFIXES = (".stl", ".obj", ".msh")


@dataclasses.dataclass(frozen=True)
class GraspObject:
    """An object to grasp, posed relative to the hand's palm body.

    Attributes:
      shape: "sphere", "box", "cylinder" or "mesh".
      size: MuJoCo geom size: sphere (radius,), box half-sizes (3,), cylinder (radius,
        half-length), metres; mesh (scale,): the factor from the file's coordinates to
        metres.
      mass: kg (MuJoCo spreads it over the shape's volume for the inertia).
      friction: sliding friction coefficient (MuJoCo combines it with the hand's by max).
      pos: (3,) centre in the palm frame, metres. quat: (4,) orientation in the palm frame
        (w, x, y, z).
    """

    shape: str
    size: tuple[float, ...]
    mass: float = 0.1
    friction: float = 1.0
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mesh: str | None = None

    def __post_init__(self):
        if self.shape not in _SHAPES:
            raise ValueError(f"shape: expected one of {tuple(_SHAPES)}, got {self.shape!r}")
        if (self.shape == "mesh") != (self.mesh is not None):
            raise ValueError("mesh: a file exactly when shape is 'mesh', got "
                             f"shape={self.shape!r}, mesh={self.mesh!r}")
        if self.mesh is not None:
            path = pathlib.Path(self.mesh)
            if path.suffix.lower() not in MESH_SUFFIXES or not path.is_file():
                raise ValueError(f"mesh: expected an existing {'/'.join(MESH_SUFFIXES)} file, "
                                 f"got {self.mesh!r}")
        n = _SHAPES[self.shape][1]
        if len(self.size) != n or min(self.size) <= 0:
            raise ValueError(f"size: a {self.shape} needs {n} positive sizes, got {self.size}")
        if not self.mass > 0:
            raise ValueError(f"mass: expected > 0, got {self.mass}")
        if np.shape(self.pos) != (3,) or np.shape(self.quat) != (4,):
            raise ValueError("pos: expected (3,), quat: expected (4,) (w, x, y, z)")

    def replace(self, **changes) -> "GraspObject":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


def build_scene(hand: SimHand, obj: GraspObject, gravity, gravity_frame: str,
                solver_iterations: int):
    """Compile hand + object (free body ``object``); return (model, data, object body id)."""
    d0 = mujoco.MjData(hand.model)
    mujoco.mj_kinematics(hand.model, d0)
    pid = hand.palm_id
    R, x = d0.xmat[pid].reshape(3, 3), d0.xpos[pid]
    pq = np.zeros(4)
    q = np.asarray(obj.quat, float)
    mujoco.mju_mulQuat(pq, d0.xquat[pid], q / np.linalg.norm(q))
    spec = hand.spec.copy()
    if solver_iterations:
        spec.option.iterations = max(spec.option.iterations, solver_iterations)
        spec.option.ls_iterations = max(spec.option.ls_iterations, solver_iterations // 2)
    body = spec.worldbody.add_body(name="object", pos=x + R @ np.asarray(obj.pos, float),
                                   quat=pq, gravcomp=1.0)
    body.add_freejoint(name="object_free")
    add_object_geom(spec, body, obj, contype=hand.contype, conaffinity=hand.conaffinity)
    model = spec.compile()
    if gravity is not None:
        g = np.asarray(gravity, float)
        if g.shape != (3,):
            raise ValueError(f"gravity: expected shape (3,), got {g.shape}")
        model.opt.gravity[:] = R @ g if gravity_frame == "palm" else g
    return model, mujoco.MjData(model), model.body("object").id


def add_object_geom(spec, body, obj: GraspObject, **geom) -> None:
    """The object's geom ``object_geom`` on ``body`` of ``spec`` (and its mesh asset
    ``object_mesh``, the file's coordinates scaled by ``size[0]``)."""
    gtype, n = _SHAPES[obj.shape]
    if obj.shape == "mesh":
        spec.add_mesh(name="object_mesh", file=str(pathlib.Path(obj.mesh).resolve()),
                      scale=[float(obj.size[0])] * 3)
        geom.update(meshname="object_mesh")
    else:
        geom.update(size=list(obj.size) + [0.0] * (3 - n))
    body.add_geom(name="object_geom", type=gtype, mass=obj.mass,
                  friction=[obj.friction, 0.005, 0.0001], **geom)


@functools.lru_cache(maxsize=64)
def _mesh_points(path: str, scale: float) -> np.ndarray:
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="object")
    add_object_geom(spec, body, GraspObject("mesh", (scale,), mesh=path))
    m = spec.compile()
    a, n = m.mesh_vertadr[0], m.mesh_vertnum[0]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[0])
    return m.geom_pos[0] + m.mesh_vert[a:a + n] @ R.reshape(3, 3).T


def mesh_points(obj: GraspObject) -> np.ndarray:
    """(n, 3) the vertices of a mesh object in its body frame, metres (MuJoCo places the
    mesh so that its centroid and principal axes are the geom's frame)."""
    return _mesh_points(str(pathlib.Path(obj.mesh).resolve()), float(obj.size[0])).copy()


@dataclasses.dataclass(frozen=True)
class PoseInfo:
    """What happened to one object pose in simulation.

    Attributes:
      held: the object stayed within ``tol`` of its position over the hold phase and
        touches the hand.
      reason: "" when held, else why not ("dropped", "no contact", "unstable", an error).
      displacement: object displacement over the hold phase, metres.
      n_raw_contacts: MuJoCo's hand-object contacts with positive normal force.
      n_contacts: contacts of the Grasp after merging near-duplicates.
      n_steps: simulation steps run.
      bodies: the hand bodies of the Grasp's contacts, in contact order.
      qpos: (nq,) the hand's joint positions at the end.
      normal_forces: (n_contacts,) MuJoCo's normal force per merged contact, N.
      object_pose: (7,) the object's final position and orientation quaternion (w, x, y, z)
        in the world frame; with ``qpos`` it is the grasp's stored form
        (:func:`grasps_from_qpos`).
    """

    held: bool
    reason: str
    displacement: float
    n_raw_contacts: int
    n_contacts: int
    n_steps: int
    bodies: tuple[str, ...] = ()
    qpos: np.ndarray | None = None
    normal_forces: np.ndarray | None = None
    object_pose: np.ndarray | None = None


def simulate_grasp(hand: SimHand, obj: GraspObject, *, gravity=None,
                   gravity_frame: str = "world", close_time: float = 1.0,
                   settle_time: float = 0.3, hold_time: float = 0.5, tol: float = 0.005,
                   solver_iterations: int = 50, weightless_closing: bool = True):
    """Close the hand on the object and check that it holds the object under gravity.

    Phases: (1) ``close_time`` s with the object's weight compensated (``gravcomp``; with
    ``weightless_closing=False`` gravity acts from the start, as on an object resting in a
    palm-up hand, which friction on the palm keeps from being swept away) while
    the actuator references ramp linearly from the initial posture to
    ``hand.close_target`` over the first 60 % (position servos get the reference as their
    control; torque motors a PD law saturated at ``hand.close_effort``, so that they
    squeeze with that torque once the object stops them; the control goes on in every phase);
    (2) gravity on,
    ``settle_time`` s; (3) ``hold_time`` s more: the object is held if it moves less than
    ``tol`` metres in (3) and still touches the hand, and the simulation stayed finite.

    Args:
      hand: a SimHand. obj: a GraspObject (pose relative to the palm).
      gravity: (3,) gravity, m/s^2; default the model's (0, 0, -9.81) in the world.
      gravity_frame: "world" or "palm" (``gravity`` in the palm frame at the initial
        posture: orients the hand relative to gravity without moving it).
      close_time, settle_time, hold_time: seconds. tol: metres.
      solver_iterations: raise the model's constraint-solver iterations to at least this
        (the Menagerie Shadow hand ships MJX's 1 iteration); 0 keeps the model's.
      weightless_closing: compensate the object's weight in phase (1).

    Returns:
      (model, data, object body id, PoseInfo without contact details): the final state.
    """
    if gravity_frame not in ("world", "palm"):
        raise ValueError(f"gravity_frame: expected 'world' or 'palm', got {gravity_frame!r}")
    model, data, oid = build_scene(hand, obj, gravity, gravity_frame, solver_iterations)
    if not weightless_closing:
        model.body_gravcomp[oid] = 0.0
    dt = model.opt.timestep
    n_close, n_settle, n_hold = (max(1, int(round(t / dt))) for t in
                                 (close_time, settle_time, hold_time))
    mujoco.mj_forward(model, data)
    control = Drive(hand, model, data, ramp=max(1, int(0.6 * n_close)))
    for k in range(n_close):
        control(k)
        mujoco.mj_step(model, data)
    model.body_gravcomp[oid] = 0.0
    for k in range(n_close, n_close + n_settle):
        control(k)
        mujoco.mj_step(model, data)
    start = data.xpos[oid].copy()
    for k in range(n_close + n_settle, n_close + n_settle + n_hold):
        control(k)
        mujoco.mj_step(model, data)
    steps = n_close + n_settle + n_hold
    disp = float(np.linalg.norm(data.xpos[oid] - start))
    touching = any(object_pair(model, c, oid) is not None for c in data.contact[: data.ncon])
    bad = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) > 0
    finite = bool(np.all(np.isfinite(data.qpos)))
    if bad or not finite:
        reason = "unstable"
    elif not disp < tol:
        reason = "dropped"
    elif not touching:
        reason = "no contact"
    else:
        reason = ""
    info = PoseInfo(held=not reason, reason=reason, displacement=disp, n_raw_contacts=0,
                    n_contacts=0, n_steps=steps, qpos=hand_qpos(model, data, hand),
                    object_pose=object_pose(model, data, oid))
    return model, data, oid, info


class Drive:
    """The closing controller of a hand in a scene: ``drive(k)`` sets the controls of step k.

    The actuator references ramp linearly from the actuator lengths at construction to
    ``hand.close_target`` over ``ramp`` steps and then stay there. Position servos get the
    reference as their control; torque motors track it with a PD law saturated at
    ``hand.close_effort`` (they squeeze with that torque once the object stops them): kp
    saturates at 0.05 of error, kd critically damps the actuator's effective inertia
    ``1 / (m^T M^-1 m)`` at construction, capped for the explicit integration of the
    control (``kd dt / m_eff <= 0.5``). Needs ``data``'s forward quantities."""

    def __init__(self, hand: SimHand, model, data, ramp: int = 1):
        self.data, self.ramp = data, max(1, int(ramp))
        self.acts = np.array([model.actuator(a).id for a in hand.actuator_names], int)
        self.servo = np.array([is_position(model, a) for a in self.acts], bool)
        self.length0 = data.actuator_length[self.acts].copy()
        self.target = np.asarray(hand.close_target, float)
        moment = dense_moment(model, data)[self.acts]
        minv_m = np.zeros_like(moment)
        if len(self.acts):
            mujoco.mj_solveM(model, data, minv_m, moment)
        m_eff = 1.0 / np.maximum(np.sum(moment * minv_m, axis=1), 1e-300)
        self.effort = np.abs(hand.close_effort)
        self.kp = self.effort / 0.05
        self.kd = np.minimum(2.0 * np.sqrt(self.kp * m_eff), 0.5 * m_eff / model.opt.timestep)

    def __call__(self, k: int) -> None:
        d, a = self.data, self.acts
        ref = self.length0 + min(1.0, (k + 1) / self.ramp) * (self.target - self.length0)
        err = ref - d.actuator_length[a]
        torque = np.clip(self.kp * err - self.kd * d.actuator_velocity[a], -self.effort,
                         self.effort)
        d.ctrl[a] = np.where(self.servo, ref, torque)


def hand_qpos(model, data, hand: SimHand) -> np.ndarray:
    """(nq,) the hand's joint positions in ``hand.joint_names`` order."""
    return np.array([data.qpos[model.jnt_qposadr[model.joint(j).id]] for j in hand.joint_names])


def object_pose(model, data, oid: int) -> np.ndarray:
    """(7,) the free object's position and quaternion (w, x, y, z) in the world frame."""
    return np.r_[data.xpos[oid], data.xquat[oid]].astype(float)


def object_pair(model, contact, oid):
    """(hand geom, sign) for a hand-object contact (sign +1: frame normal points into the
    object, i.e. the object is geom2), or None."""
    b1, b2 = model.geom_bodyid[contact.geom1], model.geom_bodyid[contact.geom2]
    if b2 == oid and b1 != oid:
        return contact.geom1, 1.0
    if b1 == oid and b2 != oid:
        return contact.geom2, -1.0
    return None
