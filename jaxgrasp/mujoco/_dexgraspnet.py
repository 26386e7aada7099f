"""DexGraspNet's simulation test of a grasp (Wang et al., ICRA 2023), replayed in MuJoCo.

Their test (``grasp_generation/scripts/validate_grasps.py`` and
``grasp_generation/utils/isaac_validator.py``), restated from its description:

1. Press the fingers into the object. For every hand link, take its surface point deepest
   in (or nearest to) the object; if it is within ``contact_threshold`` of the surface it
   is a contact, with the object's outward normal ``n`` there. Each contact's target is its
   point moved ``dis_move`` along ``n``, and the joint angles take one gradient *ascent*
   step of size ``grad_move`` on ``sum |target - p(q)|^2`` (targets held fixed). The gradient
   is ``-2 dis_move sum_i J_i^T n_i``, so the step is

       q_target = q - 2 grad_move dis_move sum_i J_i(q)^T n_i,

   which moves every contact point into the object (``J_i`` the world-frame Jacobian of
   contact ``i``'s point over the finger joints). Here the contacts are MuJoCo's hand-object
   contacts within ``contact_threshold``, the deepest one of each hand body, its point on the
   hand's surface, and ``J_i`` from ``mj_jac``.
2. Six trials: the hand (base fixed, no gravity on it) and the object start at rest, the
   joints *at* the pressed angles ``q_target`` and position-driven towards them (stiffness
   1000, damping 0), and gravity 9.8 m/s^2 pulls the object along one of six directions of
   the hand-object frame (their world's -y seen through six test rotations: -y, +y, -x,
   +x, +z, -z). After 100 frames of 1/60 s the trial succeeds when the hand and the object
   are still in contact; the grasp succeeds when all six do.

Where this replay differs from theirs:

* Simulator: MuJoCo (soft contacts, ``solref``/``solimp`` below, elliptic cones, impratio
  10, 2 no-slip iterations, the implicit-fast integrator at ``timestep``) instead of Isaac
  Gym's PhysX (rigid contacts, TGS solver with 8 position and 0 velocity iterations, 1/60 s
  frames of 2 substeps, contact offset 0.01 m, rest offset 0).
* Hand model: their Isaac run loads ``open_ai_assets/hand/shadow_hand.xml``; this replay
  uses the hand file of the grasp set (``shadow_hand_wrist_free.xml``, the file their
  kinematics and the press step use) and its primitive collision geoms. Its explicit
  hand-hand contact pairs stay, where their actor's collision filter (-1) turns the hand's
  self-collisions off. Its fixed tendons (coupling each finger's two distal joints) are switched
  off, since the stored postures do not obey them and DexGraspNet's kinematics ignores them.
* Contacts of the press step: MuJoCo's contacts between the hand's geoms and the object's
  convex pieces, instead of the signed distance of 2000 sampled hand-surface points to the
  object's mesh; one per hand body either way.
* Gravity: MuJoCo's gravity stays off (the scenes of :func:`build_scene`); each direction
  is a constant force ``mass * gravity * direction`` on the object (``xfrc_applied``),
  the same load as their gravity, and the hand is fixed in the world instead of hand and
  object being turned together.
* Friction: 3.0 (their hand and object friction, combined by PhysX as 3.0) as MuJoCo's
  sliding friction on every geom, condim 3 (no torsional or rolling friction; PhysX's
  patch friction resists some twist).
* Object mass: their density 500 kg/m^3 over the convex hulls of the pieces at the grasp's
  scale (their Isaac asset overrides the centre of mass and inertia from the shapes; any
  mass in their ``coacd.urdf`` is not seen here).
* Controller: MuJoCo position servos with ``kp = stiffness`` (1000, theirs) and a damping
  ``kv`` that theirs does not have (0): at a 4 ms step an undamped servo this stiff on the
  Shadow hand's light links is unstable in MuJoCo (the implicit-fast integrator treats the
  damping implicitly, not the stiffness), while PhysX's drives are implicit. Each finger
  joint gets their Isaac hand file's armature (0.001 kg m^2), which the wrist-free file
  lacks. The hand file's force limits (0.7 to 2.4 N m) are kept; whether their Isaac
  import applies them is not known here.
* Duration: the same 100/60 s of simulated time, in 4 ms steps.
* Success: a hand-object contact within ``success_distance`` (their pair contact distance,
  twice the shapes' 0.01 m contact offset) at the end of each trial. Their validator also
  requires the optimiser's penetration energy ``E_pen`` below 1 mm, which the released
  dataset does not store (its grasps passed it).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from jaxgrasp.mujoco._datasets import (
    BenchSettings, DatasetScene, Replay, build_scene, piece_volume, scene_contacts, set_state,
)

#: the object's gravity direction in the hand-object frame in each of their six trials:
#: their world gravity (0, -9.8, 0) seen from the frame turned by each test rotation
#: (identity; pi about z; pi/2 and -pi/2 about z; pi/2 and -pi/2 about x), R^T (0, -1, 0)
DGN_DIRECTIONS = np.array([[0, -1, 0], [0, 1, 0], [-1, 0, 0], [1, 0, 0], [0, 0, 1],
                           [0, 0, -1]], float)


@dataclasses.dataclass(frozen=True)
class DexGraspNetSettings:
    """The numbers of DexGraspNet's simulation test, each a named default.

    Attributes:
      contact_threshold: m, a hand link is a contact when its nearest point is within this
        of the object (``--thres_cont 0.001`` of ``validate_grasps.py``).
      dis_move: m, how far along the normal each contact's target lies (``--dis_move
        0.001``).
      grad_move: the gradient step on the joint angles (``--grad_move 500``).
      gravity: m/s^2 (``sim_params.gravity`` 9.8 in ``isaac_validator.py``).
      duration: s, the length of each trial (``sim_step`` 100 frames of ``dt`` 1/60 s).
      stiffness: N m/rad, the joints' position gain (``stiffness`` 1000 in ``add_env``).
      damping: N m s/rad, MuJoCo's servo damping; theirs is 0 (see the module notes).
      armature: kg m^2, the least rotor inertia of each finger joint (``armature`` 0.001 of
        the ``robot0:asset_class`` joints of their Isaac hand file,
        ``open_ai_assets/hand/shared.xml``; ``shadow_hand_wrist_free.xml``'s joints have
        none).
      friction: every geom's sliding friction (``hand_friction`` and ``obj_friction`` 3.0).
      density: kg/m^3, the object's (``obj_asset_options.density`` 500).
      success_distance: m, a trial succeeds when the hand and the object are this close at
        its end (twice ``physx.contact_offset`` 0.01: PhysX reports a pair's contacts within
        the sum of its shapes' offsets).
      timestep: s, MuJoCo's step (theirs 1/120: 1/60 s frames of 2 substeps).
      condim, solref, solimp, impratio, noslip_iterations: MuJoCo's contact model (no
        counterpart in PhysX; the softness of the DexGraspBench replay).
    """

    contact_threshold: float = 0.001
    dis_move: float = 0.001
    grad_move: float = 500.0
    gravity: float = 9.8
    duration: float = 100 / 60
    stiffness: float = 1000.0
    damping: float = 5.0
    armature: float = 0.001
    friction: float = 3.0
    density: float = 500.0
    success_distance: float = 0.02
    timestep: float = 0.004
    condim: int = 3
    solref: tuple[float, float] = (0.005, 1.0)
    solimp: tuple[float, float, float] = (0.5, 0.99, 0.0001)
    impratio: float = 10.0
    noslip_iterations: int = 2

    def scene_settings(self, obj, scale: float) -> BenchSettings:
        """The :class:`BenchSettings` that :func:`build_scene` reads, with the object's mass
        from ``density`` at ``scale`` (the hulls of its pieces)."""
        volume = sum(piece_volume(p) for p in obj.pieces) * scale ** 3
        return BenchSettings(timestep=self.timestep, impratio=self.impratio,
                             noslip_iterations=self.noslip_iterations, condim=self.condim,
                             friction=(self.friction, 0.0), solref=self.solref,
                             solimp=self.solimp, object_mass=self.density * volume)


def dexgraspnet_scene(hand_xml, joint_names, obj, scale: float,
                      settings: DexGraspNetSettings = DexGraspNetSettings()) -> DatasetScene:
    """:func:`build_scene` under ``settings``, then DexGraspNet's controller: every position
    servo of ``joint_names`` gets ``kp = stiffness``, ``kv = damping``, each of their joints
    at least ``armature``; tendon limits off."""
    scene = build_scene(hand_xml, joint_names, obj, scale, settings.scene_settings(obj, scale))
    m = scene.model
    for name in scene.hand.actuator_names:
        a = m.actuator(name).id
        m.actuator_gainprm[a, 0] = settings.stiffness
        m.actuator_biasprm[a, 1] = -settings.stiffness
        m.actuator_biasprm[a, 2] = -settings.damping
    dofs = _dofs(scene)
    m.dof_armature[dofs] = np.maximum(m.dof_armature[dofs], settings.armature)
    m.tendon_limited[:] = 0
    mujoco.mj_forward(m, scene.data)
    return scene


@functools.lru_cache(maxsize=8)
def _cached_scene(hand_xml: str, joint_names: tuple, obj_key, scale: float, settings):
    return dexgraspnet_scene(hand_xml, joint_names, _OBJECTS[obj_key], scale, settings)


_OBJECTS: dict = {}


def dexgraspnet_scene_for(grasps, i: int,
                          settings: DexGraspNetSettings = DexGraspNetSettings()) -> DatasetScene:
    """The scene of row ``i`` of a :class:`jaxgrasp.datasets.GraspSet`, built once per hand,
    object, scale and settings (a replay starts by resetting it)."""
    obj = grasps.objects[grasps.object_id[i]]
    key = (obj.source, obj.name)
    _OBJECTS[key] = obj
    return _cached_scene(str(grasps.hand_xml), tuple(grasps.joint_names), key,
                         float(grasps.scale[i]), settings)


def _dofs(scene: DatasetScene) -> np.ndarray:
    m = scene.model
    joints = [int(np.flatnonzero(m.jnt_qposadr == a)[0]) for a in scene.qpos_adr]
    return m.jnt_dofadr[joints]


def pressed_posture(scene: DatasetScene, wrist_pose, posture, object_pose,
                    settings: DexGraspNetSettings = DexGraspNetSettings()) -> np.ndarray:
    """(nj,) DexGraspNet's joint targets: ``posture`` moved by one gradient step that presses
    each hand body's deepest contact ``dis_move`` along its normal (the module doc, step 1).

    Args:
      wrist_pose: (7,) the hand file's world frame. posture: (nj,) the scene's joints.
      object_pose: (7,).

    Returns:
      ``q - 2 grad_move dis_move sum_i J_i^T n_i``, ``n_i`` the object's outward normal.
    """
    set_state(scene, wrist_pose, posture, object_pose)
    contacts, _ = scene_contacts(scene, settings.contact_threshold)
    deepest: dict[int, tuple] = {}
    for body, dist, point, normal in contacts:
        if body not in deepest or dist < deepest[body][0]:
            deepest[body] = (dist, point, normal)
    m, d = scene.model, scene.data
    dofs = _dofs(scene)
    push = np.zeros(len(dofs))
    jacp = np.zeros((3, m.nv))
    for body, (dist, point, into) in deepest.items():
        # MuJoCo's point is midway between the surfaces; the hand's is half the distance back
        on_hand = point - 0.5 * dist * into
        mujoco.mj_jac(m, d, jacp, None, on_hand, body)
        push += jacp[:, dofs].T @ (-into)
    return np.asarray(posture, float) - 2 * settings.grad_move * settings.dis_move * push


def _min_distance(scene: DatasetScene, reach: float) -> float:
    """m, the smallest hand-object distance, inf beyond ``reach``."""
    contacts, _ = scene_contacts(scene, reach)
    return min([np.inf] + [dist for _, dist, _, _ in contacts])


#: s, how long a trial under ``squeeze_ctrl`` settles before its load (the pressed
#: posture's trials start at rest at their targets)
SQUEEZE_SETTLE = 0.4


def dexgraspnet_replay(scene: DatasetScene, wrist_pose, posture, object_pose,
                       settings: DexGraspNetSettings = DexGraspNetSettings(),
                       squeeze_ctrl=None, on_settled=None) -> Replay:
    """DexGraspNet's simulation test of one grasp (the module doc).

    Args:
      scene: from :func:`dexgraspnet_scene` (its controller and contact model).
      wrist_pose: (7,) the hand file's world frame in the world (x, y, z, qw, qx, qy, qz).
      posture: (nj,) the stored joint angles, the scene's joint order.
      object_pose: (7,) the object's pose.
      squeeze_ctrl: (nu,) controls to hold in every trial instead of the pressed
        posture's (a :func:`squeeze_controls` command); each trial then starts at the
        stored posture and settles under them for ``settle`` seconds before the load.
      on_settled: called with the scene once, after the first trial's settling (only with
        ``squeeze_ctrl``).

    Returns:
      The :class:`Replay`: success when the hand still touches the object (within
      ``success_distance``) at the end of every one of the six trials; ``displacement`` and
      ``rotation`` the largest of the object's final moves; the first failing trial ends it.
    """
    from jaxgrasp.mujoco._datasets import turn_deg

    m, d = scene.model, scene.data
    target = (pressed_posture(scene, wrist_pose, posture, object_pose, settings)
              if squeeze_ctrl is None else np.asarray(posture, float))
    adr = m.jnt_qposadr[m.body_jntadr[scene.oid]]
    start = np.asarray(object_pose, float)
    mass = float(m.body_subtreemass[scene.oid])
    steps = int(round(settings.duration / m.opt.timestep))
    most_move = most_turn = 0.0
    for k, direction in enumerate(DGN_DIRECTIONS):
        # their trials start at the pressed angles, driven towards them
        set_state(scene, wrist_pose, target, object_pose)
        if squeeze_ctrl is not None:
            d.ctrl[:] = squeeze_ctrl
            mujoco.mj_step(m, d, int(round(SQUEEZE_SETTLE / m.opt.timestep)))
            if on_settled is not None and k == 0:
                on_settled(scene)
        d.xfrc_applied[scene.oid, :3] = mass * settings.gravity * direction
        mujoco.mj_step(m, d, steps)
        d.xfrc_applied[scene.oid] = 0.0
        pose = d.qpos[adr: adr + 7].copy()
        # MuJoCo resets the state when the accelerations blow up, and counts it
        if (d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
                or not np.all(np.isfinite(d.qpos))):
            return Replay(False, "the simulation diverged", most_move, most_turn, k + 1)
        move = float(np.linalg.norm(pose[:3] - start[:3]))
        turn = turn_deg(start[3:] / np.linalg.norm(start[3:]), pose[3:] / np.linalg.norm(pose[3:]))
        most_move, most_turn = max(most_move, move), max(most_turn, turn)
        gap = _min_distance(scene, settings.success_distance)
        if not gap <= settings.success_distance:
            name = "-+"[int(direction.sum() > 0)] + "xyz"[int(np.argmax(np.abs(direction)))]
            return Replay(False, f"lost contact under gravity along {name} (moved {move:.3g} m)",
                          most_move, most_turn, k + 1)
    return Replay(True, "", most_move, most_turn, len(DGN_DIRECTIONS))
