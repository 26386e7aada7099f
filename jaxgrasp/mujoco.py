"""Grasps of real robot hands simulated in MuJoCo, turned into jaxgrasp Grasps.

Load a hand model (MJCF: the Shadow Hand shipped in the ``mujoco-mjx`` wheel, the PSYONIC
Ability and Schunk SVH hands shipped in ``robosuite-models``, or any MJCF path), place a box,
cylinder or sphere relative to the palm, close the hand in simulation until it holds the
object under gravity, and read MuJoCo's hand-object contacts into a :class:`jaxgrasp.Grasp`:
contact points and inward normals, the hand Jacobian of the contact points restricted to the
hand's joints, the actuation matrix S from the actuator transmissions and the joint equality
couplings, the joint stiffness, and the object's weight as the external wrench.

Everything here runs once per grasp on the host (NumPy and MuJoCo's C library); the measures
(:func:`jaxgrasp.pcr`, :func:`jaxgrasp.pgr`) then run in JAX. Units are MuJoCo's: metres,
kilograms, newtons (so ``QualityParams`` forces are in N). See ``docs/mujoco.md``.

Example:
  >>> import jaxgrasp as jg
  >>> from jaxgrasp import mujoco as jgm
  >>> hand = jgm.load_hand("shadow")
  >>> ball = jgm.GraspObject("sphere", (0.03,), mass=0.1, pos=(0.005, -0.045, 0.09))
  >>> grasp, info = jgm.grasp_from_sim(hand, ball)
  >>> info.held, grasp.nc, grasp.nq, grasp.nz                       # doctest: +SKIP
  (True, 7, 24, 24)
  >>> jg.pcr(grasp, jg.QualityParams(mu=1.0, fmin=0.05, fmax=5.0)).value  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._grasp import Grasp, make_grasp

try:
    import mujoco
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "jaxgrasp.mujoco needs MuJoCo and the hand-model wheels: in a checkout of jaxgrasp, "
        "pip install \".[mujoco]\""
    ) from err

__all__ = [
    "DEFAULT_CONTACT_STIFFNESS",
    "DEFAULT_JOINT_STIFFNESS",
    "HAND_NAMES",
    "GraspObject",
    "Hand",
    "PoseInfo",
    "SimGrasps",
    "actuation_matrix",
    "contact_jacobian",
    "equality_rows",
    "grasp_from_sim",
    "grasps_from_sim",
    "hand_contacts",
    "joint_stiffness",
    "load_hand",
    "simulate_grasp",
]

# N/m, (tangential, tangential, normal): 1 N/mm, a rubber-padded fingertip
DEFAULT_CONTACT_STIFFNESS = 1000.0
# N m / rad, for joint directions that the model gives no stiffness (torque-driven joints)
DEFAULT_JOINT_STIFFNESS = 1.0

_HINGE_SLIDE = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))

# PSYONIC's linear approximation of the Ability hand's four-bar finger linkage
# (pip = 0.72349796 + 1.05851325 mcp, the official PSYONIC MuJoCo simulator's mimic rule)
_ABILITY_COUPLING = (0.72349796, 1.05851325)

_SHADOW_CLOSE = {
    "rh_A_THJ5": 0.9, "rh_A_THJ4": 1.2, "rh_A_THJ2": 0.3, "rh_A_THJ1": 0.8,
    **{f"rh_A_{f}J{j}": 1.57 for f in ("FF", "MF", "RF", "LF") for j in (1, 2, 3)},
}


def _package_dir(name: str) -> pathlib.Path | None:
    """The folder of an installed package, without importing it (robosuite_models' own
    ``__init__`` imports robosuite, which the extra does not install)."""
    try:
        spec = importlib.util.find_spec(name)
    except ModuleNotFoundError:
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    return pathlib.Path(list(spec.submodule_search_locations)[0])


_ROBOSUITE_FILES = {"ability": "ability_right_hand.xml",
                    "schunk_svh": "schunk_svh_right_hand.xml"}


def _builtin_path(name: str) -> pathlib.Path:
    if name == "shadow":
        pkg, root = "mujoco-mjx", _package_dir("mujoco.mjx")
        rel = "test_data/shadow_hand/right_hand.xml"
    else:
        pkg, root = "robosuite-models", _package_dir("robosuite_models")
        rel = f"assets/grippers/{_ROBOSUITE_FILES[name]}"
    if root is None or not (root / rel).exists():
        raise FileNotFoundError(
            f"hand {name!r}: {rel} not found; it ships in the {pkg} wheel: in a checkout of "
            "jaxgrasp, pip install \".[mujoco]\""
        )
    return root / rel


# name -> (palm body, closing controls or None for the generic rule, coupled by default)
_PRESETS = {
    "shadow": ("rh_palm", _SHADOW_CLOSE),
    # thumb: rotate part-way into opposition and flex a little; fingers flex fully
    "ability": ("base", {"thumb_q1": -1.0, "thumb_q2": 0.5, "index_q1": 2.0943951,
                         "middle_q1": 2.0943951, "ring_q1": 2.0943951,
                         "pinky_q1": 2.0943951, **{f"{f}_q2": 2.6586 for f in
                                                   ("index", "middle", "ring", "pinky")}}),
    "schunk_svh": ("right_hand_e1", None),
}
HAND_NAMES = tuple(_PRESETS)


@dataclasses.dataclass(frozen=True)
class Hand:
    """A hand model: its MjSpec, compiled model and what belongs to the hand.

    Attributes:
      name: the preset name or the MJCF file's stem.
      path: the MJCF file.
      spec: the hand's ``mujoco.MjSpec`` (never modified here; simulations use copies).
      model: the compiled hand alone, ``mujoco.MjModel``.
      palm: name of the palm body (may be "" for an unnamed body); object poses are given
        in its frame. palm_id: its body id.
      joint_names: (nq,) the hand's hinge and slide joints, in dof order; the Grasp's
        columns of J and rows of S follow this order.
      dof_adr: (nq,) their dof addresses in ``model`` (also in the model with the object:
        the object is added after the hand).
      actuator_names: (nu,) the hand's actuators; the columns of the default S follow them.
      close_target: (nu,) actuator lengths (joint angle times gear for a joint actuator)
        that the closing drives towards; a position servo's control.
      close_effort: (nu,) the largest force or torque a torque motor applies while closing
        (N m for joint motors; unused for position servos, which have their own kp and
        forcerange).
      body_names: the hand's bodies. geom_names: its collision geoms (contype or conaffinity
        nonzero).
      contype, conaffinity: the object's collision bits, chosen to collide with every hand
        geom (the OR of the hand geoms' conaffinity and contype).
    """

    name: str
    path: pathlib.Path
    spec: "mujoco.MjSpec"
    model: "mujoco.MjModel"
    palm: str
    palm_id: int
    joint_names: tuple[str, ...]
    dof_adr: tuple[int, ...]
    actuator_names: tuple[str, ...]
    close_target: np.ndarray
    close_effort: np.ndarray
    body_names: tuple[str, ...]
    geom_names: tuple[str, ...]
    contype: int
    conaffinity: int

    @property
    def nq(self) -> int:
        """Number of hand joints (columns of J)."""
        return len(self.joint_names)

    @property
    def nu(self) -> int:
        """Number of hand actuators (default columns of S)."""
        return len(self.actuator_names)


def _generic_close(model) -> np.ndarray:
    """Closing targets (actuator length) by joint range: a joint whose range starts at 0
    flexes to its upper limit, one whose range ends at 0 to its lower limit, any other
    (abduction, wrist) stays at 0; position actuators are clipped to their ctrlrange.
    Tendon and other actuators get the upper end of their ctrlrange (or 0)."""
    target = np.zeros(model.nu)
    for a in range(model.nu):
        lo, hi = model.actuator_ctrlrange[a]
        limited = bool(model.actuator_ctrllimited[a])
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            target[a] = hi if limited and _is_position(model, a) else 0.0
            continue
        j = model.actuator_trnid[a, 0]
        jlo, jhi = model.jnt_range[j]
        span = max(abs(jlo), abs(jhi), 1e-12)
        q = 0.0
        if model.jnt_limited[j] and abs(jlo) <= 1e-6 * span:
            q = jhi
        elif model.jnt_limited[j] and abs(jhi) <= 1e-6 * span:
            q = jlo
        target[a] = q * model.actuator_gear[a, 0]
        if limited and _is_position(model, a):
            target[a] = np.clip(target[a], lo, hi)
    return target


def _is_position(model, a: int) -> bool:
    """A position servo: fixed gain kp, affine bias ``-kp * length``."""
    return (int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
            and int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_AFFINE)
            and model.actuator_gainprm[a, 0] > 0
            and np.isclose(model.actuator_biasprm[a, 1], -model.actuator_gainprm[a, 0]))


def _couple_ability(spec) -> None:
    """Add PSYONIC's pip-mcp couplings as joint equalities and drop the pip motors."""
    c0, c1 = _ABILITY_COUPLING
    for finger in ("index", "middle", "ring", "pinky"):
        eq = spec.add_equality()
        eq.name = f"{finger}_coupling"
        eq.type = mujoco.mjtEq.mjEQ_JOINT
        eq.objtype = mujoco.mjtObj.mjOBJ_JOINT
        eq.name1, eq.name2 = f"{finger}_q2", f"{finger}_q1"
        data = np.zeros(len(eq.data))
        data[:2] = c0, c1
        eq.data = data
        eq.solref = [0.005, 1.0]
        spec.delete(spec.actuator(f"{finger}_q2"))


def load_hand(name_or_path: str | pathlib.Path, *, palm: str | None = None,
              coupled: bool = True, close: Mapping[str, float] | None = None,
              closing_torque: float = 0.3) -> Hand:
    """Return a :class:`Hand` from a preset name or an MJCF file.

    Args:
      name_or_path: "shadow" (Menagerie Shadow Hand E, right, 24 position servos, from the
        mujoco-mjx wheel), "ability" (PSYONIC Ability hand, right, robosuite-models),
        "schunk_svh" (Schunk SVH, right, robosuite-models, 20 joint motors as shipped), or a
        path to any MJCF file whose world body holds the hand.
      palm: the palm body (object poses are relative to it); default the preset's, else
        the first body below the world.
      coupled: for "ability", add the real hand's finger coupling (pip = 0.7235 + 1.0585
        mcp, a joint equality per finger) and drop the four pip motors, leaving the 6 real
        actuators; False keeps robosuite's 10 independent motors.
      close: actuator name -> closing target (actuator length: the joint angle for a
        joint actuator with gear 1), overriding the preset and the generic rule (a joint
        whose range starts at 0 flexes to its upper limit, one whose range ends at 0 to its
        lower limit, others stay at 0).
      closing_torque: the most torque a motor applies while closing, N m.

    Returns:
      The Hand.

    Example:
      >>> from jaxgrasp import mujoco as jgm
      >>> h = jgm.load_hand("ability")
      >>> h.nq, h.nu                                   # 10 joints, 6 actuators
      (10, 6)
    """
    key = str(name_or_path)
    if key in _PRESETS:
        path = _builtin_path(key)
        preset_palm, preset_close = _PRESETS[key]
        name = key
    else:
        path = pathlib.Path(name_or_path)
        if not path.exists():
            raise FileNotFoundError(
                f"name_or_path: {key!r} is neither a hand name {HAND_NAMES} nor an MJCF file")
        preset_palm, preset_close, name = None, None, path.stem
    spec = mujoco.MjSpec.from_file(str(path))
    if name == "ability" and coupled:
        _couple_ability(spec)
    model = spec.compile()
    palm = palm or preset_palm
    palm_id = 1 if palm is None else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, palm)
    if palm_id < 0:
        raise ValueError(f"palm: no body {palm!r} in {path.name}")
    palm = model.body(palm_id).name
    joints = [j for j in range(model.njnt)
              if int(model.jnt_type[j]) in _HINGE_SLIDE]
    if not joints:
        raise ValueError(f"{path.name}: the hand has no hinge or slide joint")
    actuators = tuple(model.actuator(a).name for a in range(model.nu))
    ctrl = _generic_close(model)
    for table, user in ((preset_close or {}), False), ((close or {}), True):
        for act, value in table.items():
            a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, act)
            if a < 0 and user:
                raise ValueError(f"close: no actuator {act!r} in {path.name}")
            if a >= 0:  # a preset may name actuators that coupling removed
                ctrl[a] = value
    if preset_close is not None:  # the preset lists what moves; every other actuator rests
        named = set(preset_close) | set(close or {})
        ctrl = np.where([a in named for a in actuators], ctrl, 0.0)
    geoms = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    return Hand(
        name=name, path=path, spec=spec, model=model, palm=palm, palm_id=int(palm_id),
        joint_names=tuple(model.joint(j).name for j in joints),
        dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
        actuator_names=actuators, close_target=ctrl,
        close_effort=np.full(model.nu, float(closing_torque)),
        body_names=tuple(model.body(b).name for b in range(1, model.nbody)),
        geom_names=tuple(model.geom(g).name for g in geoms),
        contype=int(np.bitwise_or.reduce(model.geom_conaffinity[geoms])) or 1,
        conaffinity=int(np.bitwise_or.reduce(model.geom_contype[geoms])) or 1,
    )


_SHAPES = {"sphere": (mujoco.mjtGeom.mjGEOM_SPHERE, 1), "box": (mujoco.mjtGeom.mjGEOM_BOX, 3),
           "cylinder": (mujoco.mjtGeom.mjGEOM_CYLINDER, 2)}


@dataclasses.dataclass(frozen=True)
class GraspObject:
    """A primitive object to grasp, posed relative to the hand's palm body.

    Attributes:
      shape: "sphere", "box" or "cylinder".
      size: MuJoCo geom size: sphere (radius,), box half-sizes (3,), cylinder (radius,
        half-length), metres.
      mass: kg.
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

    def __post_init__(self):
        if self.shape not in _SHAPES:
            raise ValueError(f"shape: expected one of {tuple(_SHAPES)}, got {self.shape!r}")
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


def _scene(hand: Hand, obj: GraspObject, gravity, gravity_frame: str,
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
    gtype, n = _SHAPES[obj.shape]
    body.add_geom(name="object_geom", type=gtype, size=list(obj.size) + [0.0] * (3 - n),
                  mass=obj.mass, friction=[obj.friction, 0.005, 0.0001],
                  contype=hand.contype, conaffinity=hand.conaffinity)
    model = spec.compile()
    if gravity is not None:
        g = np.asarray(gravity, float)
        if g.shape != (3,):
            raise ValueError(f"gravity: expected shape (3,), got {g.shape}")
        model.opt.gravity[:] = R @ g if gravity_frame == "palm" else g
    return model, mujoco.MjData(model), model.body("object").id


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


def simulate_grasp(hand: Hand, obj: GraspObject, *, gravity=None,
                   gravity_frame: str = "world", close_time: float = 1.0,
                   settle_time: float = 0.3, hold_time: float = 0.5, tol: float = 0.005,
                   solver_iterations: int = 50):
    """Close the hand on the object and check that it holds the object under gravity.

    Phases: (1) ``close_time`` s with the object's weight compensated (``gravcomp``) while
    the actuator references ramp linearly from the initial posture to
    ``hand.close_target`` over the first 60 % (position servos get the reference as their
    control; torque motors a PD law saturated at ``hand.close_effort``, so that they
    squeeze with that torque once the object stops them; the control goes on in every phase);
    (2) gravity on,
    ``settle_time`` s; (3) ``hold_time`` s more: the object is held if it moves less than
    ``tol`` metres in (3) and still touches the hand, and the simulation stayed finite.

    Args:
      hand: a Hand. obj: a GraspObject (pose relative to the palm).
      gravity: (3,) gravity, m/s^2; default the model's (0, 0, -9.81) in the world.
      gravity_frame: "world" or "palm" (``gravity`` in the palm frame at the initial
        posture: orients the hand relative to gravity without moving it).
      close_time, settle_time, hold_time: seconds. tol: metres.
      solver_iterations: raise the model's constraint-solver iterations to at least this
        (the Menagerie Shadow hand ships MJX's 1 iteration); 0 keeps the model's.

    Returns:
      (model, data, object body id, PoseInfo without contact details): the final state.
    """
    if gravity_frame not in ("world", "palm"):
        raise ValueError(f"gravity_frame: expected 'world' or 'palm', got {gravity_frame!r}")
    model, data, oid = _scene(hand, obj, gravity, gravity_frame, solver_iterations)
    dt = model.opt.timestep
    n_close, n_settle, n_hold = (max(1, int(round(t / dt))) for t in
                                 (close_time, settle_time, hold_time))
    ramp = max(1, int(0.6 * n_close))
    mujoco.mj_forward(model, data)
    acts = np.array([model.actuator(a).id for a in hand.actuator_names], int)
    servo = np.array([_is_position(model, a) for a in acts], bool)
    length0 = data.actuator_length[acts].copy()
    # torque motors track the same ramp with a saturated PD law: kp saturates at 0.05 of
    # error, kd critically damps the actuator's effective inertia 1 / (m^T M^-1 m), capped
    # for the explicit integration of the control (kd dt / m_eff <= 0.5)
    moment = _dense_moment(model, data)[acts]
    minv_m = np.zeros_like(moment)
    if len(acts):
        mujoco.mj_solveM(model, data, minv_m, moment)
    m_eff = 1.0 / np.maximum(np.sum(moment * minv_m, axis=1), 1e-300)
    effort = np.abs(hand.close_effort)
    kp = effort / 0.05
    kd = np.minimum(2.0 * np.sqrt(kp * m_eff), 0.5 * m_eff / dt)

    def control(k):
        ref = length0 + min(1.0, (k + 1) / ramp) * (hand.close_target - length0)
        err = ref - data.actuator_length[acts]
        torque = np.clip(kp * err - kd * data.actuator_velocity[acts], -effort, effort)
        data.ctrl[acts] = np.where(servo, ref, torque)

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
    touching = any(_object_pair(model, c, oid) is not None for c in data.contact[: data.ncon])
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
                    n_contacts=0, n_steps=steps,
                    qpos=np.array([data.qpos[model.jnt_qposadr[model.joint(j).id]]
                                   for j in hand.joint_names]))
    return model, data, oid, info


def _object_pair(model, contact, oid):
    """(hand geom, sign) for a hand-object contact (sign +1: frame normal points into the
    object, i.e. the object is geom2), or None."""
    b1, b2 = model.geom_bodyid[contact.geom1], model.geom_bodyid[contact.geom2]
    if b2 == oid and b1 != oid:
        return contact.geom1, 1.0
    if b1 == oid and b2 != oid:
        return contact.geom2, -1.0
    return None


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
        pair = _object_pair(model, c, oid)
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


def _dense_moment(model, data) -> np.ndarray:
    M = np.zeros((model.nu, model.nv))
    if model.nu:
        mujoco.mju_sparse2dense(M, data.actuator_moment, data.moment_rownnz,
                                data.moment_rowadr, data.moment_colind)
    return M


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


def actuation_matrix(model, data, hand: Hand, Kq: np.ndarray) -> np.ndarray:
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
    M = _dense_moment(model, data)[:, dof]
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


def joint_stiffness(model, hand: Hand, default: float = DEFAULT_JOINT_STIFFNESS,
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
    M = _dense_moment(model, data)[:, dof]
    for name in hand.actuator_names:
        a = model.actuator(name).id
        if _is_position(model, a):
            K += model.actuator_gainprm[a, 0] * np.outer(M[a], M[a])
    lam, V = np.linalg.eigh(0.5 * (K + K.T))
    floor = 1e-9 * max(lam.max(initial=0.0), default)
    lam = np.where(lam > floor, lam, default)
    return (V * lam) @ V.T


def grasp_from_sim(hand: Hand, obj: GraspObject, *, gravity=None, S=None, synergies=None,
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
      hand: a Hand. obj: a GraspObject.
      gravity: (3,) gravity (m/s^2), default the model's; in the palm frame with
        ``gravity_frame="palm"`` (a ``sim_kwargs`` entry).
      S: (nq, nz) synergy matrix in joint space, replacing the actuation matrix.
      synergies: (nu, nz) synergies in actuator coordinates: ``S = S_act @ synergies``.
      Kq: (nq, nq) joint stiffness replacing the model's.
      contact_stiffness: scalar or (3,) (tangential, tangential, normal), N/m.
      default_joint_stiffness: N m/rad for joint directions the model leaves without
        stiffness.
      merge_radius, merge_angle_deg: contact merging, see :func:`hand_contacts`.
      **sim_kwargs: close_time, settle_time, hold_time, tol, solver_iterations
        (:func:`simulate_grasp`).

    Returns:
      (Grasp or None, PoseInfo): None when no contact carries force. A grasp whose object was
      not held is still returned (``info.held`` False, ``info.reason`` says why).
    """
    if S is not None and synergies is not None:
        raise ValueError("S and synergies: give at most one")
    model, data, oid, info = simulate_grasp(hand, obj, gravity=gravity, **sim_kwargs)
    mujoco.mj_forward(model, data)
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
        one compiled program per nc. Grasps of different nc can also share one call: pad them
        to a common nc and pass ``contact_mask`` (the padded contacts then change nothing; see
        :func:`jaxgrasp.pgr`), which is one program for all of them.
        """
        groups: dict[int, list[int]] = {}
        for k, (g, i) in enumerate(zip(self.grasps, self.info)):
            if g is not None and (i.held or not held_only):
                groups.setdefault(g.nc, []).append(k)
        out = {}
        for nc, idx in sorted(groups.items()):
            batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[self.grasps[k] for k in idx])
            out[nc] = (np.array(idx), batch)
        return out


def grasps_from_sim(hand: Hand, obj: GraspObject, poses: Sequence, **kwargs) -> SimGrasps:
    """Simulate a grasp for each object pose; a failing pose is flagged, never dropped.

    Args:
      hand: a Hand. obj: a GraspObject (its own pose is ignored).
      poses: a sequence of ``pos`` (3,) or ``(pos (3,), quat (4,))`` in the palm frame.
      **kwargs: as for :func:`grasp_from_sim`.

    Returns:
      A :class:`SimGrasps` with one entry per pose; an exception inside one pose's
      simulation becomes ``info.reason`` (``held`` False) and the other poses go on.
    """
    grasps, infos = [], []
    for pose in poses:
        if len(pose) == 2 and np.shape(pose[0]) == (3,):
            pos, quat = pose
        else:
            pos, quat = pose, (1.0, 0.0, 0.0, 0.0)
        try:
            g, info = grasp_from_sim(hand, obj.replace(pos=tuple(np.asarray(pos, float)),
                                                       quat=tuple(np.asarray(quat, float))),
                                     **kwargs)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as err:
            g, info = None, PoseInfo(held=False, reason=f"error: {err}", displacement=np.nan,
                                     n_raw_contacts=0, n_contacts=0, n_steps=0)
        grasps.append(g)
        infos.append(info)
    return SimGrasps(tuple(grasps), tuple(infos))
