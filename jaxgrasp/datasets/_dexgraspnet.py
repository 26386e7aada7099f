"""DexGraspNet's validated grasps (Wang et al., ICRA 2023), read as they are.

Layout of a DexGraspNet checkout:

* ``<root>/data/dataset/<object>.npy``: a pickled object array, one dict per grasp, with
  ``scale`` (the factor from the object's files to metres) and ``qpos``, a dict of joint
  name -> value: the 22 finger joints under the hand file's own joint names
  (``robot0:FFJ3`` ... ``robot0:THJ0``), the wrist's translation ``WRJTx/y/z`` (m) and its
  rotation ``WRJRx/y/z`` (rad, static-frame Euler angles x, then y, then z: transforms3d's
  default ``sxyz`` axes, ``R = Rz(WRJRz) Ry(WRJRy) Rx(WRJRx)``). DexGraspNet's kinematics
  poses a hand point ``p`` of the hand file's world frame at ``R p + t``, the object sitting
  at the origin unrotated.
* ``<root>/data/meshdata/<object>/coacd/decomposed.obj``: the object as one OBJ file whose
  ``o`` groups are its convex pieces (CoACD's decomposition).
* ``<root>/grasp_generation/mjcf/shadow_hand_wrist_free.xml``: the Shadow hand, its palm
  the single body below the world at the identity, with no wrist joints. The file predates
  current MuJoCo (an ``apirate`` option, actuators and sensors of the absent wrist joints
  ``robot0:WRJ1/0``, a ``meshdir`` relative to ``grasp_generation/``):
  :func:`loadable_hand_xml` writes a copy that current MuJoCo compiles.

The files are pickles: read only folders you trust.
"""

from __future__ import annotations

import functools
import math
import numbers
import pathlib
import tempfile
import xml.etree.ElementTree as ET

import numpy as np

from jaxgrasp.datasets._set import GraspSet, ObjectModel, assemble, check_pose, read_obj_pieces

STAGES = ("grasp",)
DEFAULT_HAND = "grasp_generation/mjcf/shadow_hand_wrist_free.xml"
#: the qpos keys of the wrist: translation (m), then the sxyz Euler angles (rad)
TRANSLATION_KEYS = ("WRJTx", "WRJTy", "WRJTz")
ROTATION_KEYS = ("WRJRx", "WRJRy", "WRJRz")
WRIST_KEYS = TRANSLATION_KEYS + ROTATION_KEYS
# <option> attributes that MuJoCo has since removed (its schema rejects them)
_OBSOLETE_OPTION = ("apirate", "collision")
# elements naming a joint that must exist for the file to compile
_JOINT_USERS = ("actuator", "sensor", "tendon", "equality")


def quat_from_sxyz(ai: float, aj: float, ak: float) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of static-frame Euler angles: a turn ``ai`` about the
    fixed x axis, then ``aj`` about the fixed y axis, then ``ak`` about the fixed z axis.

    The rotation is ``Rz(ak) Ry(aj) Rx(ai)``, so the quaternion is the Hamilton product
    ``qz(ak) qy(aj) qx(ai)`` of the three axis turns ``(cos a/2, sin a/2 * axis)``.

    Example:
      >>> quat_from_sxyz(0.0, 0.0, np.pi / 2).round(6)      # a quarter turn about z
      array([0.707107, 0.      , 0.      , 0.707107])
    """
    cx, sx = math.cos(ai / 2), math.sin(ai / 2)
    cy, sy = math.cos(aj / 2), math.sin(aj / 2)
    cz, sz = math.cos(ak / 2), math.sin(ak / 2)
    # qy qx = (cy cx, cy sx, sy cx, -sy sx); then qz times that
    w, x, y, z = cy * cx, cy * sx, sy * cx, -sy * sx
    return np.array([cz * w - sz * z, cz * x - sz * y, cz * y + sz * x, cz * z + sz * w])


def wrist_pose_from_qpos(qpos) -> np.ndarray:
    """(7,) the pose (x, y, z, qw, qx, qy, qz) in the world of the hand file's world frame
    for a DexGraspNet ``qpos`` dict (its ``WRJT*`` translation and ``WRJR*`` angles)."""
    t = [float(qpos[k]) for k in TRANSLATION_KEYS]
    return np.r_[t, quat_from_sxyz(*(float(qpos[k]) for k in ROTATION_KEYS))]


def _read_xml(hand_xml: pathlib.Path) -> ET.ElementTree:
    try:
        return ET.parse(hand_xml)
    except (OSError, ET.ParseError) as err:
        raise ValueError(f"hand_xml: cannot read {hand_xml} ({err})") from None


def hand_joint_names(hand_xml) -> tuple[str, ...]:
    """The hinge and slide joints of an MJCF hand in the file's (depth-first) order, less
    the wrist joints ``WRJT*``/``WRJR*`` (the wrist is the stored pose, not a posture
    column). Read from the XML itself, which need not compile in current MuJoCo."""
    world = _read_xml(pathlib.Path(hand_xml)).getroot().find("worldbody")
    if world is None:
        raise ValueError(f"hand_xml: {hand_xml} has no <worldbody>")
    names = []
    for j in world.iter("joint"):
        if j.get("type", "hinge") in ("hinge", "slide") and j.get("name") not in WRIST_KEYS:
            if not j.get("name"):
                raise ValueError(f"hand_xml: {hand_xml} has a joint without a name")
            names.append(j.get("name"))
    return tuple(names)


def _compiles(hand_xml: pathlib.Path) -> bool:
    import mujoco

    from jaxgrasp.mujoco._presets import resolve_meshes

    try:
        spec = mujoco.MjSpec.from_file(str(hand_xml))
        resolve_meshes(spec, hand_xml)
        spec.compile()
    except (ValueError, FileNotFoundError):
        return False
    return True


def loadable_hand_xml(hand_xml) -> pathlib.Path:
    """``hand_xml`` itself when current MuJoCo compiles it, else the path of a copy that it
    compiles, written once per process and file version to a private temporary folder.

    The copy drops the ``<option>`` attributes MuJoCo has removed, the actuators, sensors,
    tendons and equalities of joints the file does not have, and the mesh assets no geom
    uses; it makes ``meshdir`` and ``texturedir`` absolute, relative to the file's folder or,
    where that does not exist, to the folder above (DexGraspNet's scripts run from
    ``grasp_generation/``). Bodies, joints, geoms and defaults are left as they are.

    Raises:
      ValueError: naming the file, when the copy does not compile either.
    """
    hand_xml = pathlib.Path(hand_xml).resolve()
    stat = hand_xml.stat()
    return _loadable(hand_xml, stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=16)
def _loadable(hand_xml: pathlib.Path, mtime_ns: int, size: int) -> pathlib.Path:
    """:func:`loadable_hand_xml` of one version of a file (its time and size key it)."""
    if _compiles(hand_xml):
        return hand_xml
    tree = _read_xml(hand_xml)
    root = tree.getroot()
    for option in root.iter("option"):
        for key in _OBSOLETE_OPTION:
            option.attrib.pop(key, None)
    world = root.find("worldbody")
    joints = {j.get("name") for j in (world.iter("joint") if world is not None else ())}
    for section in _JOINT_USERS:
        for parent in root.iter(section):
            for child in list(parent):
                used = {child.get("joint"), child.get("joint1"), child.get("joint2"),
                        *(c.get("joint") for c in child.iter("joint"))} - {None}
                if used - joints:
                    parent.remove(child)
    used_meshes = {g.get("mesh") for g in root.iter("geom")} - {None}
    for asset in root.iter("asset"):
        for mesh in list(asset.findall("mesh")):
            if mesh.get("name", pathlib.Path(mesh.get("file", "")).stem) not in used_meshes:
                asset.remove(mesh)
    for compiler in root.iter("compiler"):
        for key in ("meshdir", "texturedir"):
            if compiler.get(key):
                options = [hand_xml.parent / compiler.get(key),
                           hand_xml.parent.parent / compiler.get(key)]
                found = next((p for p in options if p.is_dir()), options[0])
                compiler.set(key, str(found.resolve()))
    out = pathlib.Path(tempfile.mkdtemp(prefix="jaxgrasp-dexgraspnet-")) / hand_xml.name
    tree.write(out)
    if not _compiles(out):
        raise ValueError(f"hand_xml: {hand_xml} does not compile in MuJoCo, nor does the "
                         f"cleaned copy {out}")
    return out


def _number(value, where: str) -> float:
    """A finite real number (a Python or NumPy scalar, not a bool or string)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{where}: expected a number, got {type(value).__name__}")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{where}: expected a finite number, got {x}")
    return x


def _row(entry, where: str, joint_names: tuple[str, ...]) -> dict:
    """The numbers of one grasp dict; ValueError naming ``where`` (file and entry) and the
    field otherwise."""
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected a dict, got {type(entry).__name__}")
    for key in ("qpos", "scale"):
        if key not in entry:
            raise ValueError(f"{where}: missing field {key!r}")
    scale = _number(entry["scale"], f"{where}: scale")
    if not scale > 0:
        raise ValueError(f"{where}: scale: expected a positive number, got {scale}")
    qpos = entry["qpos"]
    if not isinstance(qpos, dict):
        raise ValueError(f"{where}: qpos: expected a dict of joint name -> value, got "
                         f"{type(qpos).__name__}")
    known = set(joint_names) | set(WRIST_KEYS)
    unknown = sorted(str(k) for k in qpos if k not in known)
    if unknown:
        raise ValueError(f"{where}: qpos: unknown joint name(s) {', '.join(unknown)} (the hand "
                         f"file's joints and {', '.join(WRIST_KEYS)} are known)")
    missing = [k for k in (*WRIST_KEYS, *joint_names) if k not in qpos]
    if missing:
        raise ValueError(f"{where}: qpos: missing joint(s) {', '.join(missing)}")
    values = {k: _number(qpos[k], f"{where}: qpos[{k!r}]") for k in (*WRIST_KEYS, *joint_names)}
    return dict(scale=scale,
                wrist_pose={"grasp": check_pose(wrist_pose_from_qpos(values), f"{where}: qpos")},
                postures={"grasp": np.array([values[k] for k in joint_names])})


def _checkout(root: pathlib.Path) -> pathlib.Path:
    """The checkout from a checkout, its ``data`` folder or its ``data/dataset`` folder."""
    for candidate in (root, root.parent, root.parent.parent):
        if (candidate / "data" / "dataset").is_dir():
            return candidate
    raise ValueError(f"root: expected a DexGraspNet checkout with a data/dataset folder, got "
                     f"{str(root)!r} (no {root / 'data' / 'dataset'})")


def read_dexgraspnet(root, *, hand_xml=None) -> GraspSet:
    """Read DexGraspNet's grasps into a :class:`GraspSet`.

    Args:
      root: a DexGraspNet checkout (or its ``data`` or ``data/dataset`` folder).
      hand_xml: the hand's MJCF, whose joint names are the ``qpos`` keys; default the
        checkout's ``grasp_generation/mjcf/shadow_hand_wrist_free.xml``.

    Returns:
      The GraspSet: dataset "dexgraspnet", stage "grasp"; ``joint_names`` the hand file's
      hinge and slide joints in its order, less any ``WRJT*``/``WRJR*`` wrist joints;
      ``hand_xml`` the file, or a copy that current MuJoCo compiles
      (:func:`loadable_hand_xml`); rows by object file name, then entry; ``source``
      ``data/dataset/<object>.npy#<entry>``; ``wrist_pose["grasp"]`` (n, 7) the pose of the
      hand file's world frame (``WRJT*``, and the quaternion of the ``WRJR*`` angles,
      :func:`quat_from_sxyz`); ``object_pose`` the identity; each object's convex pieces
      the ``o`` groups of its ``decomposed.obj`` (``unit_volume`` None). A malformed entry
      is a row whose ``error`` names the file, the entry and the field; an object whose mesh
      cannot be read gives each of its rows an error naming the mesh; the rest are read.

    Raises:
      ValueError: no ``data/dataset`` folder, or no ``.npy`` file in it;
      FileNotFoundError: no hand file.
    """
    checkout = _checkout(pathlib.Path(root))
    folder = checkout / "data" / "dataset"
    hand_xml = pathlib.Path(hand_xml) if hand_xml is not None else checkout / DEFAULT_HAND
    if not hand_xml.is_file():
        raise FileNotFoundError(f"hand_xml: no hand file {hand_xml}")
    names = hand_joint_names(hand_xml)
    files = sorted(folder.glob("*.npy"), key=lambda p: p.name)
    if not files:
        raise ValueError(f"root: no grasp files (*.npy) in {folder}")
    objects: dict[str, ObjectModel] = {}
    rows = []
    identity = np.array([0.0, 0, 0, 1, 0, 0, 0])
    for f in files:
        rel = f"data/dataset/{f.name}"
        name = f.stem
        mesh = checkout / "data" / "meshdata" / name / "coacd" / "decomposed.obj"
        try:
            objects[name] = ObjectModel(name=name, pieces=read_obj_pieces(mesh),
                                        source=str(mesh), unit_volume=None)
            mesh_error = ""
        except ValueError as err:
            mesh_error = f"{rel}: object {name}: {err}"
        try:
            entries = np.load(f, allow_pickle=True)
        except Exception as err:  # a damaged or foreign file is one row's error
            rows.append({"source": rel, "object_id": name,
                         "error": f"{rel}: not a grasp file ({type(err).__name__}: {err})"})
            continue
        if entries.ndim != 1:
            rows.append({"source": rel, "object_id": name, "error": f"{rel}: expected a 1-d "
                         f"array of grasp dicts, got shape {entries.shape}"})
            continue
        for k, entry in enumerate(entries):
            source = f"{rel}#{k}"
            row = {"source": source, "object_id": name}
            if mesh_error:
                rows.append({**row, "error": mesh_error})
                continue
            try:
                rows.append({**row, **_row(entry, source, names), "object_pose": identity})
            except ValueError as err:
                rows.append({**row, "error": str(err)})
    return assemble("dexgraspnet", loadable_hand_xml(hand_xml), names, STAGES, objects, rows)
