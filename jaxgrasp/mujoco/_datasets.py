"""Scenes of dataset grasps (a hand MJCF, an object of many convex pieces), the contacts of a
stored posture as a :class:`jaxgrasp.Grasp`, and DexGraspBench's evaluation protocol.

The protocol is that of DexGraspBench (Chen et al., BODex, ICRA 2025; its
``src/task/eval_func/fc_mocap.py``, ``base.py``, ``src/util/hand_util.py`` and
``config/task/eval.yaml``), restated here from its description: gravity off, 4 ms steps,
the implicit-fast integrator, elliptic friction cones with impratio 10 and 2 no-slip
iterations, condim 4 with friction (0.6, 0.02) on every geom, the Shadow hand's stiff
solref (0.005, 1) and solimp (0.5, 0.99, 1e-4) on the hand's geoms, and the object's mass
fixed at 0.1 kg through its density. For each of six directions (-x, +x, -y, +y, -z, +z):
reset at the pregrasp, move the wrist and the controls linearly to the grasp (10 x 10 steps),
then to the squeeze (10 x 10), push the object with 10 x its mass (N) and step 2 s (10 x 50
steps); the grasp fails as soon as the object has moved more than 5 cm or turned more than
15 degrees from its pose at the reset, or at the start when the pregrasp already penetrates
the object (or the hand itself) by more than 1 cm. Where this replay differs from theirs,
``docs/datasets.md`` says how.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from jaxgrasp._grasp import Grasp, make_grasp
from jaxgrasp.mujoco._extract import actuation_matrix, contact_jacobian, joint_stiffness
from jaxgrasp.mujoco._presets import (
    DEFAULT_CONTACT_STIFFNESS, DEFAULT_JOINT_STIFFNESS, SimHand, dense_moment, hand_from_spec,
    resolve_meshes,
)

#: DexGraspBench's push directions, in its order (world frame)
BENCH_DIRECTIONS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1],
                             [0, 0, 1]], float)


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """The settings of DexGraspBench's evaluation (``config/task/eval.yaml`` and
    ``src/util/hand_util.py``), each a named default.

    Attributes:
      timestep: s. impratio, noslip_iterations: MuJoCo options (elliptic cones).
      condim, friction: every geom's contact dimension and (sliding, torsional) friction.
      solref, solimp: the hand geoms' contact softness.
      object_mass: kg, through the density (:func:`object_density`).
      force_factor: the push is ``force_factor * object_mass`` N.
      interp_outer, interp_inner: a stage change is ``interp_outer`` linear control targets,
        each held ``interp_inner`` steps.
      hold_chunks, hold_chunk_steps: the push lasts ``hold_chunks * hold_chunk_steps`` steps,
        checked after each chunk.
      move_tol: m. turn_tol_deg: degrees. max_penetration: m, at the pregrasp.
    """

    timestep: float = 0.004
    impratio: float = 10.0
    noslip_iterations: int = 2
    condim: int = 4
    friction: tuple[float, float] = (0.6, 0.02)
    solref: tuple[float, float] = (0.005, 1.0)
    solimp: tuple[float, float, float] = (0.5, 0.99, 0.0001)
    object_mass: float = 0.1
    force_factor: float = 10.0
    interp_outer: int = 10
    interp_inner: int = 10
    hold_chunks: int = 10
    hold_chunk_steps: int = 50
    move_tol: float = 0.05
    turn_tol_deg: float = 15.0
    max_penetration: float = 0.01


@dataclasses.dataclass(frozen=True)
class DatasetScene:
    """A hand and one object (at one scale) compiled together.

    Attributes:
      hand: the hand as it is in ``model`` (its ``dof_adr`` index ``model``'s dofs).
      model, data: the scene. oid: the object's body id. mocap: the mocap id of the hand's
        root body (the wrist, moved kinematically).
      root_pose: (7,) the root body's pose in the hand file's world frame.
      qpos_adr: (nj,) qpos addresses of the dataset's joints. ctrl_map: (nu, nj), the
        controls of a posture, ``ctrl = ctrl_map @ q`` (a position servo's target is its
        actuator length).
      hand_bodies: (nbody,) bool, the hand's bodies.
      memo: results that depend on the model alone, computed once.
    """

    hand: SimHand
    model: "mujoco.MjModel"
    data: "mujoco.MjData"
    oid: int
    mocap: int
    root_pose: np.ndarray
    qpos_adr: np.ndarray
    ctrl_map: np.ndarray
    hand_bodies: np.ndarray
    # what depends on the model only (the actuation of a posture-free transmission)
    memo: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)


def _quat_mul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def compose(a, b) -> np.ndarray:
    """The pose ``a * b`` of two (7,) poses (x, y, z, qw, qx, qy, qz)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(a[3:], float))
    return np.r_[a[:3] + R.reshape(3, 3) @ b[:3], _quat_mul(a[3:], b[3:])]


def turn_deg(q0, q1) -> float:
    """The rotation angle in degrees between two unit quaternions (either sign)."""
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q0, q1)))))))


def piece_volume(vertices) -> float:
    """The volume of the convex hull of a piece's vertices."""
    from scipy.spatial import ConvexHull

    return float(ConvexHull(np.asarray(vertices, float)).volume)


def object_density(obj, scale: float, mass: float) -> float:
    """kg/m^3 so that the object at ``scale`` weighs ``mass``: DexGraspBench's rule from the
    dataset's stated volume (``obj.unit_volume``), else from the pieces' hulls."""
    unit = obj.unit_volume
    if unit is None:
        unit = sum(piece_volume(p) for p in obj.pieces)
    return mass / (unit * scale ** 3)


def _strip_to_joints(spec, joint_names) -> "mujoco.MjsBody":
    """Delete the joints (free joints included) and their actuators that are not the
    dataset's; make the single root body a mocap body; return it."""
    keep = set(joint_names)
    gone = {j.name for j in spec.joints if j.name not in keep}
    for a in list(spec.actuators):
        if a.target in gone:
            spec.delete(a)
    for j in list(spec.joints):
        if j.name in gone:
            spec.delete(j)
    for k, a in enumerate(spec.actuators):  # the hand's actuators are found by name
        if not a.name:
            a.name = f"actuator_{k}"
    roots = list(spec.worldbody.bodies)
    if len(roots) != 1:
        raise ValueError(f"hand_xml: expected one body below the world body, found "
                         f"{len(roots)}")
    roots[0].mocap = True
    return roots[0]


def build_scene(hand_xml, joint_names, obj, scale: float,
                settings: BenchSettings = BenchSettings()) -> DatasetScene:
    """Compile the hand of ``hand_xml`` with ``obj`` at ``scale`` under ``settings``.

    The hand keeps only the joints ``joint_names`` (a floating wrist's joints are replaced by
    moving its root body as a mocap body); each convex piece of ``obj`` is a mesh geom of the
    free body ``object``.
    """
    spec = mujoco.MjSpec.from_file(str(hand_xml))
    resolve_meshes(spec, pathlib.Path(hand_xml))
    root = _strip_to_joints(spec, joint_names)
    root_pose = np.r_[np.asarray(root.pos, float), np.asarray(root.quat, float)]
    root_pose[3:] /= np.linalg.norm(root_pose[3:])
    for g in spec.geoms:
        g.solref[:2] = settings.solref
        g.solimp[:3] = settings.solimp
    o = spec.option
    o.timestep = settings.timestep
    o.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    o.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    o.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    o.impratio = settings.impratio
    o.noslip_iterations = settings.noslip_iterations
    body = spec.worldbody.add_body(name="object")
    body.add_freejoint(name="object_free")
    density = object_density(obj, scale, settings.object_mass)
    for k, piece in enumerate(obj.pieces):
        spec.add_mesh(name=f"object_piece_{k}",
                      uservert=(np.asarray(piece, float) * scale).ravel().tolist())
        body.add_geom(name=f"object_piece_{k}", type=mujoco.mjtGeom.mjGEOM_MESH,
                      meshname=f"object_piece_{k}", density=density)
    for g in spec.geoms:
        g.friction[:2] = settings.friction
        g.condim = settings.condim
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    hand = hand_from_spec(spec, model, pathlib.Path(hand_xml), palm=root.name, exclude="object")
    oid = model.body("object").id
    jid = [model.joint(n).id for n in joint_names]
    dof = np.array([model.jnt_dofadr[j] for j in jid], int)
    acts = [model.actuator(a).id for a in hand.actuator_names]
    ctrl_map = dense_moment(model, data)[acts][:, dof]
    hand_bodies = np.zeros(model.nbody, bool)
    hand_bodies[[model.body(b).id for b in hand.body_names]] = True
    return DatasetScene(hand=hand, model=model, data=data, oid=oid,
                        mocap=int(model.body_mocapid[model.body(root.name).id]),
                        root_pose=root_pose,
                        qpos_adr=np.array([model.jnt_qposadr[j] for j in jid], int),
                        ctrl_map=ctrl_map, hand_bodies=hand_bodies)


def set_state(scene: DatasetScene, wrist_pose, posture, object_pose) -> None:
    """Put the scene at rest at a stored state (wrist, joints, object) with the controls of
    that posture, and compute its forward quantities."""
    m, d = scene.model, scene.data
    mujoco.mj_resetData(m, d)
    root = compose(np.asarray(wrist_pose, float), scene.root_pose)
    d.mocap_pos[scene.mocap], d.mocap_quat[scene.mocap] = root[:3], root[3:]
    d.qpos[scene.qpos_adr] = posture
    adr = m.jnt_qposadr[m.body_jntadr[scene.oid]]
    d.qpos[adr: adr + 7] = object_pose
    d.ctrl[:] = scene.ctrl_map @ np.asarray(posture, float)
    mujoco.mj_forward(m, d)


def _object_geoms(scene) -> np.ndarray:
    return np.flatnonzero(scene.model.geom_bodyid == scene.oid)


def scene_contacts(scene: DatasetScene, margin: float = 0.0):
    """The hand-object and hand-hand contacts of the current positions within ``margin`` (m)
    of touching (the object's geoms get ``margin`` as margin and gap, so these contacts exert
    no force, and are set back after).

    Returns:
      ``(hand_object, hand_hand)``: ``hand_object`` a list of (hand body id, distance,
      point (3,), normal (3,) from the hand into the object); ``hand_hand`` the distances.
    """
    m, d = scene.model, scene.data
    geoms = _object_geoms(scene)
    m.geom_margin[geoms] = margin
    m.geom_gap[geoms] = margin
    try:
        # the collision stage alone: data's contacts are the query's until the next forward
        # or step, which recomputes them with the margins set back
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        ho, hh = [], []
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            h1, h2 = scene.hand_bodies[b1], scene.hand_bodies[b2]
            if h1 and b2 == scene.oid:
                ho.append((int(b1), float(c.dist), c.pos.copy(), c.frame[:3].copy()))
            elif h2 and b1 == scene.oid:
                ho.append((int(b2), float(c.dist), c.pos.copy(), -c.frame[:3].copy()))
            elif h1 and h2:
                hh.append(float(c.dist))
    finally:
        m.geom_margin[geoms] = 0.0
        m.geom_gap[geoms] = 0.0
    return ho, hh


def merge_per_body(contacts):
    """One contact per hand body: the mean point and the normalised mean normal of its
    contacts (DexGraspBench's rule for its analytic metrics).

    Returns: points (nc, 3), normals (nc, 3), bodies (nc,), n_raw."""
    bodies = sorted({b for b, *_ in contacts})
    pts = np.array([np.mean([p for b, _, p, _ in contacts if b == k], axis=0)
                    for k in bodies]).reshape(-1, 3)
    nrm = np.array([np.sum([n for b, _, _, n in contacts if b == k], axis=0)
                    for k in bodies]).reshape(-1, 3)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    return pts, nrm, np.array(bodies, int), len(contacts)


@dataclasses.dataclass(frozen=True)
class StoredContacts:
    """The contacts of a stored posture.

    Attributes:
      grasp: the Grasp (None without contact). bodies: the hand bodies touching, one per
        contact. n_raw: MuJoCo's contacts before merging. penetration: m, the deepest
        hand-object penetration (0 if none).
    """

    grasp: Grasp | None
    bodies: tuple[str, ...]
    n_raw: int
    penetration: float


def _posture_free(model) -> bool:
    """Whether the actuators' moment arms and the joint couplings are the same in every
    posture: joint actuators and tendon actuators of fixed tendons, and no joint or tendon
    equality (whose polynomial slope changes with the posture)."""
    kinds = {int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT)}
    for a in range(model.nu):
        t = int(model.actuator_trntype[a])
        if t in kinds:
            continue
        if t != int(mujoco.mjtTrn.mjTRN_TENDON):
            return False
        k = model.actuator_trnid[a, 0]
        adr, num = model.tendon_adr[k], model.tendon_num[k]
        if np.any(model.wrap_type[adr: adr + num] != int(mujoco.mjtWrap.mjWRAP_JOINT)):
            return False
    couplings = (int(mujoco.mjtEq.mjEQ_JOINT), int(mujoco.mjtEq.mjEQ_TENDON))
    return not np.isin(model.eq_type, couplings).any()


def actuation(scene: DatasetScene, default_joint_stiffness: float = DEFAULT_JOINT_STIFFNESS):
    """(Kq, S) of the scene's current posture (:func:`joint_stiffness`,
    :func:`actuation_matrix`), computed once per scene where they do not depend on the
    posture (:func:`_posture_free`)."""
    m, d = scene.model, scene.data
    key = ("actuation", float(default_joint_stiffness))
    if key in scene.memo:
        return scene.memo[key]
    mujoco.mj_fwdPosition(m, d)  # the moment arms and couplings of this posture
    Kq = joint_stiffness(m, scene.hand, default_joint_stiffness, d)
    out = Kq, actuation_matrix(m, d, scene.hand, Kq)
    if _posture_free(m):
        scene.memo[key] = out
    return out


def grasp_arrays(scene: DatasetScene, *, margin: float = 0.002,
                 default_joint_stiffness: float = DEFAULT_JOINT_STIFFNESS,
                 gravity=(0.0, 0.0, -9.81)):
    """The arrays of the current state's Grasp (NumPy, no JAX: a worker process may call it)
    and its contact details; see :func:`stored_grasp`.

    Returns:
      (arrays or None without contact, body names, MuJoCo's contacts before merging, the
      deepest hand-object penetration in m).
    """
    ho, _ = scene_contacts(scene, margin)
    pen = max([0.0] + [-dist for _, dist, _, _ in ho])
    if not ho:
        return None, (), 0, pen
    points, normals, bodies, n_raw = merge_per_body(ho)
    m, d = scene.model, scene.data
    hand = scene.hand
    Kq, S = actuation(scene, default_joint_stiffness)
    mujoco.mj_comPos(m, d)  # mj_jac's inputs beside the kinematics
    arrays = dict(points=points, normals=normals,
                  J=contact_jacobian(m, d, points, bodies, hand.dof_adr),
                  S=S, Kq=Kq, center=d.xipos[scene.oid].copy(),
                  w=np.r_[float(m.body_subtreemass[scene.oid]) * np.asarray(gravity, float),
                          np.zeros(3)])
    return arrays, tuple(m.body(int(b)).name for b in bodies), n_raw, pen


def stored_grasp(scene: DatasetScene, wrist_pose, posture, object_pose, *,
                 margin: float = 0.002, contact_stiffness=DEFAULT_CONTACT_STIFFNESS,
                 default_joint_stiffness: float = DEFAULT_JOINT_STIFFNESS,
                 gravity=(0.0, 0.0, -9.81)) -> StoredContacts:
    """The :class:`jaxgrasp.Grasp` of a stored state: the hand-object contacts within
    ``margin`` (m) merged per hand body (:func:`merge_per_body`), J over the dataset's joints,
    Kq from the position servos (:func:`joint_stiffness`), S their actuation matrix
    (:func:`actuation_matrix`), the centre the object's centre of mass and ``w`` the
    object's weight under ``gravity`` (the replay itself runs without gravity; the weight,
    about its push, is the load the quality is asked to resist).
    """
    set_state(scene, wrist_pose, posture, object_pose)
    arrays, bodies, n_raw, pen = grasp_arrays(
        scene, margin=margin, default_joint_stiffness=default_joint_stiffness, gravity=gravity)
    if arrays is None:
        return StoredContacts(None, (), 0, pen)
    return StoredContacts(make_grasp(**arrays, contact_stiffness=contact_stiffness), bodies,
                          n_raw, pen)


@dataclasses.dataclass(frozen=True)
class Replay:
    """The outcome of a replay.

    Attributes:
      success: the object stayed within the tolerances in every direction.
      reason: "" on success, else what failed ("penetration 0.013 m at the pregrasp",
        "moved 0.061 m under -z", ...).
      displacement: m, the largest displacement seen at a check. rotation: degrees, the
        largest rotation. directions: how many directions were pushed.
    """

    success: bool
    reason: str
    displacement: float
    rotation: float
    directions: int


def slerp(q0, q1, t: float) -> np.ndarray:
    """The unit quaternion a fraction ``t`` of the way from ``q0`` to ``q1`` (shortest arc)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    c = float(np.dot(q0, q1))
    if c < 0:
        q1, c = -q1, -c
    if c > 1 - 1e-12:
        q = q0 + t * (q1 - q0)
    else:
        a = np.arccos(c)
        q = (np.sin((1 - t) * a) * q0 + np.sin(t * a) * q1) / np.sin(a)
    return q / np.linalg.norm(q)


def _interpolate(scene, settings, wrist_a, q_a, wrist_b, q_b, ctrl_b=None) -> None:
    """Move the wrist and the controls from one stored stage to the next: ``interp_outer``
    targets, linear in the wrist's position and the controls and spherical in its
    orientation, each held ``interp_inner`` steps; ``ctrl_b``: the controls to end at
    instead of the posture ``q_b``'s."""
    m, d = scene.model, scene.data
    ca = scene.ctrl_map @ q_a
    cb = scene.ctrl_map @ q_b if ctrl_b is None else np.asarray(ctrl_b, float)
    wa, wb = np.asarray(wrist_a, float), np.asarray(wrist_b, float)
    n = settings.interp_outer
    for j in range(n):
        t = (j + 1) / n
        wrist = np.r_[(1 - t) * wa[:3] + t * wb[:3], slerp(wa[3:], wb[3:], t)]
        root = compose(wrist, scene.root_pose)
        d.mocap_pos[scene.mocap], d.mocap_quat[scene.mocap] = root[:3], root[3:]
        d.ctrl[:] = (1 - t) * ca + t * cb
        mujoco.mj_step(m, d, settings.interp_inner)


def bench_replay(scene: DatasetScene, wrist, postures, object_pose,
                 settings: BenchSettings = BenchSettings(), stages=("pregrasp", "grasp",
                                                                    "squeeze"),
                 squeeze_ctrl=None, on_settled=None) -> Replay:
    """DexGraspBench's evaluation of one grasp (the module doc): ``wrist`` and ``postures``
    map each of ``stages`` to its (7,) wrist pose and (nj,) joint positions.

    ``squeeze_ctrl`` (nu,): the last stage ends at these controls instead of its posture's
    (a :func:`squeeze_controls` command; the wrist still moves to the last stage's pose).
    ``on_settled(scene)``: called once, in the first direction, after the stages and before
    the push (e.g. to read the contact forces of the squeeze)."""
    first = stages[0]
    set_state(scene, wrist[first], postures[first], object_pose)
    ho, hh = scene_contacts(scene, 0.0)
    deepest = max([0.0] + [-dist for _, dist, _, _ in ho] + [-x for x in hh])
    if deepest > settings.max_penetration:
        return Replay(False, f"penetration {deepest:.3g} m at the {first}", 0.0, 0.0, 0)
    m, d = scene.model, scene.data
    adr = m.jnt_qposadr[m.body_jntadr[scene.oid]]
    start = d.qpos[adr: adr + 7].copy()
    most_move = most_turn = 0.0
    for k, direction in enumerate(BENCH_DIRECTIONS):
        set_state(scene, wrist[first], postures[first], object_pose)
        for a, b in zip(stages[:-1], stages[1:]):
            _interpolate(scene, settings, wrist[a], postures[a], wrist[b], postures[b],
                         squeeze_ctrl if b == stages[-1] else None)
        if on_settled is not None and k == 0:
            on_settled(scene)
        d.xfrc_applied[scene.oid, :3] = settings.force_factor * settings.object_mass * direction
        for _ in range(settings.hold_chunks):
            mujoco.mj_step(m, d, settings.hold_chunk_steps)
            pose = d.qpos[adr: adr + 7]
            move = float(np.linalg.norm(pose[:3] - start[:3]))
            turn = turn_deg(start[3:], pose[3:] / np.linalg.norm(pose[3:]))
            most_move, most_turn = max(most_move, move), max(most_turn, turn)
            if not (move < settings.move_tol and turn < settings.turn_tol_deg):
                name = "-+"[int(direction.sum() > 0)] + "xyz"[int(np.argmax(np.abs(direction)))]
                what = (f"moved {move:.3g} m" if move >= settings.move_tol
                        else f"turned {turn:.3g} degrees")
                return Replay(False, f"{what} under {name}", most_move, most_turn, k + 1)
        if not np.all(np.isfinite(d.qpos)):
            return Replay(False, "the simulation diverged", most_move, most_turn, k + 1)
    return Replay(True, "", most_move, most_turn, len(BENCH_DIRECTIONS))


@functools.lru_cache(maxsize=8)
def _cached_scene(hand_xml: str, joint_names: tuple, obj_key, scale: float, settings):
    obj = _SCENE_OBJECTS[obj_key]
    return build_scene(hand_xml, joint_names, obj, scale, settings)


_SCENE_OBJECTS: dict = {}


def scene_for(grasps, i: int, settings: BenchSettings = BenchSettings()) -> DatasetScene:
    """The scene of row ``i`` of a :class:`jaxgrasp.datasets.GraspSet` (built once per hand,
    object and scale, and reused: a row's replay starts by resetting it)."""
    obj = grasps.objects[grasps.object_id[i]]
    key = (obj.source, obj.name)
    _SCENE_OBJECTS[key] = obj
    return _cached_scene(str(grasps.hand_xml), tuple(grasps.joint_names), key,
                         float(grasps.scale[i]), settings)


def dataset_grasps(grasps, *, stage: str = "grasp", margin: float = 0.002,
                   contact_stiffness=DEFAULT_CONTACT_STIFFNESS, progress: bool = False):
    """Every row of a :class:`jaxgrasp.datasets.GraspSet` as the arrays of a jaxgrasp
    database (:mod:`jaxgrasp.db` layout), in row order: the Grasp of the row's ``stage``
    posture (:func:`stored_grasp`), padded to the largest contact count.

    A row that was not read, or whose hand touches the object nowhere, keeps its place as a
    row without contacts (``mask`` all False, scored INFEASIBLE, quality 0); ``object_id`` is
    the row's source file. Returns (arrays, reasons): reasons[i] is "" or why row i has no
    contacts.
    """
    import jax

    from jaxgrasp import db

    if stage not in grasps.stages:
        raise ValueError(f"stage: expected one of {grasps.stages}, got {stage!r}")
    found, reasons = [], []
    rows = range(len(grasps))
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc="contacts", unit="grasp", file=__import__("sys").stderr)
    for i in rows:
        if not grasps.ok[i]:
            found.append(None)
            reasons.append(grasps.error[i])
            continue
        scene = scene_for(grasps, i)
        set_state(scene, grasps.wrist_pose[stage][i], grasps.postures[stage][i],
                  grasps.object_pose[i])
        arrays, *_ = grasp_arrays(scene, margin=margin)
        found.append(arrays)
        reasons.append("" if arrays is not None else f"no contact within {margin:g} m")
    good = [a for a in found if a is not None]
    if not good:
        raise ValueError("grasps: no row has a contact: nothing to score")
    return padded_arrays(found, list(grasps.source), contact_stiffness), reasons


def padded_arrays(found, object_ids, contact_stiffness=DEFAULT_CONTACT_STIFFNESS) -> dict:
    """The database arrays (:mod:`jaxgrasp.db` layout) of per-row :func:`grasp_arrays` dicts
    (None: a row without contacts), padded in NumPy to the largest contact count as
    :func:`jaxgrasp.stack` pads (a padded contact at the centre, normal ``PAD_NORMAL``, zero
    Jacobian rows, unit stiffness, never real)."""
    from jaxgrasp._grasp import PAD_NORMAL

    good = [a for a in found if a is not None]
    n, nc = len(found), max(len(a["points"]) for a in good)
    nq, nz = good[0]["S"].shape
    out = dict(points=np.zeros((n, nc, 3)), normals=np.tile(PAD_NORMAL, (n, nc, 1)),
               mask=np.zeros((n, nc), bool), J=np.zeros((n, 3 * nc, nq)),
               S=np.tile(good[0]["S"], (n, 1, 1)), Kq=np.tile(good[0]["Kq"], (n, 1, 1)),
               Kz=np.tile(np.eye(nz), (n, 1, 1)), center=np.zeros((n, 3)), w=np.zeros((n, 6)),
               contact_stiffness=np.ones((n, nc, 3)),
               object_id=np.asarray([str(x) for x in object_ids]))
    for i, a in enumerate(found):
        if a is None:
            continue
        k = len(a["points"])
        out["points"][i] = a["center"]
        out["points"][i, :k], out["normals"][i, :k] = a["points"], a["normals"]
        out["mask"][i, :k] = True
        out["J"][i, : 3 * k] = a["J"]
        out["S"][i], out["Kq"][i], out["center"][i], out["w"][i] = a["S"], a["Kq"], a["center"], a["w"]
        out["contact_stiffness"][i, :k] = contact_stiffness
    return out
