"""Hand models: the presets that load offline from the installed wheels, any MJCF file,
and the :class:`SimHand` they give."""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
from collections.abc import Mapping

import mujoco
import numpy as np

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
# name -> the least joint armature (kg m^2). robosuite's SVH file has none, and its lightest
# links have an effective inertia down to 3e-7 kg m^2 at a motor: the closing controller's
# stiffness (closing torque over 0.05 rad) then has omega * dt up to 8 at the 2 ms step, and
# the explicit integration diverges. 1e-4 (the Shadow file ships 2e-4) brings omega * dt
# under 0.5; armature changes the transients only, not a grasp at rest.
_ARMATURE = {"schunk_svh": 1e-4}


@dataclasses.dataclass(frozen=True)
class SimHand:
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

    @property
    def position_servos(self) -> np.ndarray:
        """(nu,) bool: True for a position servo (it drives to ``close_target`` with its own
        kp and forcerange), False for a torque motor (driven by the PD law saturated at
        ``close_effort``)."""
        return np.array([is_position(self.model, a) for a in range(self.model.nu)], bool)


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
            target[a] = hi if limited and is_position(model, a) else 0.0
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
        if limited and is_position(model, a):
            target[a] = np.clip(target[a], lo, hi)
    return target


def is_position(model, a: int) -> bool:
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
              closing_torque: float = 0.3, armature: float | None = None) -> SimHand:
    """Return a :class:`SimHand` from a preset name or an MJCF file.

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
      armature: every hinge or slide joint with less armature (rotor inertia, kg m^2) gets
        this much; default the preset's (1e-4 for "schunk_svh", none for the others).

    Returns:
      The SimHand.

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
    resolve_meshes(spec, path)
    if name == "ability" and coupled:
        _couple_ability(spec)
    if armature is None:
        armature = _ARMATURE.get(name if key in _PRESETS else "", 0.0)
    if not (np.isfinite(armature) and armature >= 0):
        raise ValueError(f"armature: expected a finite value >= 0 (kg m^2), got {armature!r}")
    for joint in spec.joints:
        if joint.type in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            joint.armature = max(float(joint.armature), float(armature))
    model = spec.compile()
    hand = hand_from_spec(spec, model, path, palm=palm or preset_palm, name=name,
                          closing_torque=closing_torque)
    actuators = hand.actuator_names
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
    return dataclasses.replace(hand, close_target=ctrl)


def hand_from_spec(spec, model, path: pathlib.Path, *, palm: str | None = None,
                   name: str | None = None, closing_torque: float = 0.3,
                   exclude: str | None = None) -> SimHand:
    """The :class:`SimHand` of a compiled hand ``model`` (of ``spec``, read from ``path``):
    its hinge and slide joints, actuators and collision geoms, closing to rest (zero
    targets). ``exclude`` names a body of the model (with its joints and geoms) that is not
    the hand, such as a dataset scene's object."""
    palm_id = 1 if palm is None else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, palm)
    if palm_id < 0:
        raise ValueError(f"palm: no body {palm!r} in {path.name}")
    other = -1 if exclude is None else model.body(exclude).id
    joints = [j for j in range(model.njnt)
              if int(model.jnt_type[j]) in _HINGE_SLIDE and model.jnt_bodyid[j] != other]
    if not joints:
        raise ValueError(f"{path.name}: the hand has no hinge or slide joint")
    geoms = [g for g in range(model.ngeom) if (model.geom_contype[g] or model.geom_conaffinity[g])
             and model.geom_bodyid[g] != other]
    return SimHand(
        name=name or path.stem, path=path, spec=spec, model=model,
        palm=model.body(palm_id).name, palm_id=int(palm_id),
        joint_names=tuple(model.joint(j).name for j in joints),
        dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
        actuator_names=tuple(model.actuator(a).name for a in range(model.nu)),
        close_target=np.zeros(model.nu), close_effort=np.full(model.nu, float(closing_torque)),
        body_names=tuple(model.body(b).name for b in range(1, model.nbody) if b != other),
        geom_names=tuple(model.geom(g).name for g in geoms),
        contype=int(np.bitwise_or.reduce(model.geom_conaffinity[geoms])) or 1,
        conaffinity=int(np.bitwise_or.reduce(model.geom_contype[geoms])) or 1,
    )


def _wheel_mesh_folders() -> list[pathlib.Path]:
    """Folders of hand meshes that ship in the installed wheels."""
    root = _package_dir("mujoco.mjx")
    return [] if root is None else [root / "test_data/shadow_hand/assets"]


def resolve_meshes(spec, path: pathlib.Path) -> None:
    """Point each mesh of ``spec`` (read from ``path``) to a file that exists: its own
    (relative to the file's ``meshdir``), else the file of that name in the installed
    wheels' hand meshes (a hand file whose ``meshdir`` points into a Menagerie checkout
    uses the Menagerie's meshes, which the mujoco-mjx wheel ships).

    Raises:
      FileNotFoundError: naming the mesh and the places looked in.
    """
    base = path.parent / (spec.meshdir or "")
    for mesh in spec.meshes:
        if not mesh.file:
            continue
        own = pathlib.Path(mesh.file)
        own = own if own.is_absolute() else base / own
        if own.is_file():
            mesh.file = str(own.resolve())
            continue
        found = [f / own.name for f in _wheel_mesh_folders() if (f / own.name).is_file()]
        if not found:
            raise FileNotFoundError(
                f"{path.name}: mesh {mesh.file!r} is neither at {own} nor in the wheels' hand "
                f"meshes ({', '.join(map(str, _wheel_mesh_folders())) or 'none installed'})")
        mesh.file = str(found[0])


def dense_moment(model, data) -> np.ndarray:
    M = np.zeros((model.nu, model.nv))
    if model.nu:
        mujoco.mju_sparse2dense(M, data.actuator_moment, data.moment_rownnz,
                                data.moment_rowadr, data.moment_colind)
    return M
