"""DexGraspBench's grasp files (BODex's output format), read as they are.

Layout of a DexGraspBench checkout (Chen et al., BODex, ICRA 2025):

* ``<root>/output/<run>/graspdata/<object>/<scaleNNN_poseNNN>/<i>.npy``: one pickled dict
  per grasp, with ``obj_pose`` (7: position, quaternion w x y z), ``obj_scale``,
  ``obj_path`` (the object's folder, relative to the checkout), and ``pregrasp_qpos``,
  ``grasp_qpos``, ``squeeze_qpos`` (7 floating-wrist pose + the hand's joints, in the hand
  file's joint order).
* ``<root>/<obj_path>/urdf/meshes/convex_piece_*.obj``: the object's convex pieces;
  ``<root>/<obj_path>/info/simplified.json``: its mass, density and scale, which set the
  density of the 0.1 kg rule.
* ``<root>/assets/hand/shadow/right_hand.xml``: the Shadow hand (its ``meshdir`` points to
  a Menagerie checkout; :func:`jaxgrasp.mujoco.load_hand` finds the same meshes in the
  mujoco-mjx wheel).

The files are pickles: read only folders you trust.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from jaxgrasp.datasets._set import GraspSet, ObjectModel, assemble, check_pose, read_obj_pieces

STAGES = ("pregrasp", "grasp", "squeeze")
DEFAULT_HAND = "assets/hand/shadow/right_hand.xml"


def hand_joint_names(hand_xml) -> tuple[str, ...]:
    """The hinge and slide joints of an MJCF hand in the file's order (the order of
    DexGraspBench's joint columns)."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(hand_xml))
    kinds = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    return tuple(j.name for j in spec.joints if j.type in kinds)


def _grasp_files(folder: pathlib.Path) -> list[pathlib.Path]:
    """The grasp files under a ``graspdata`` folder in a fixed order: by object, then
    scale/pose folder, then the file's number."""
    def key(p: pathlib.Path):
        rel = p.relative_to(folder).parts
        return (*rel[:-1], int(p.stem) if p.stem.isdigit() else 10 ** 9, p.stem)

    return sorted(folder.rglob("*.npy"), key=key)


def _graspdata(root: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
    """(checkout root, graspdata folder) from a checkout, a run folder or a graspdata
    folder."""
    if root.name == "graspdata":
        return root.parents[2], root
    if (root / "graspdata").is_dir():
        return root.parents[1], root / "graspdata"
    runs = sorted((root / "output").glob("*/graspdata"))
    if not runs:
        raise ValueError(f"root: no output/<run>/graspdata folder in {root}")
    if len(runs) > 1:
        raise ValueError(f"root: {root} has several runs ({', '.join(r.parent.name for r in runs)});"
                         " give the run's graspdata folder")
    return root, runs[0]


def _object(checkout: pathlib.Path, obj_path: str) -> ObjectModel:
    folder = checkout / obj_path
    files = sorted((folder / "urdf" / "meshes").glob("*.obj"))
    if not files:
        raise ValueError(f"obj_path: no convex pieces {folder}/urdf/meshes/*.obj")
    pieces = tuple(p for f in files for p in read_obj_pieces(f))
    unit = None
    info = folder / "info" / "simplified.json"
    if info.is_file():
        try:
            d = json.loads(info.read_text())
            unit = float(d["mass"]) / (float(d["density"]) * float(d["scale"]) ** 3)
        except (KeyError, ValueError, TypeError, ZeroDivisionError) as err:
            raise ValueError(f"{info}: expected numbers mass, density, scale ({err})") from None
    return ObjectModel(name=folder.name, pieces=pieces, source=str(folder), unit_volume=unit)


def _row(path: pathlib.Path, checkout: pathlib.Path, nj: int, objects: dict) -> dict:
    try:
        d = np.load(path, allow_pickle=True).item()
    except Exception as err:  # a damaged or foreign file is that row's error
        raise ValueError(f"{path}: not a grasp file ({type(err).__name__}: {err})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a pickled dict, got {type(d).__name__}")
    for key in ("obj_pose", "obj_scale", "obj_path", *(f"{s}_qpos" for s in STAGES)):
        if key not in d:
            raise ValueError(f"{path}: missing field {key!r}")
    scale = float(np.asarray(d["obj_scale"], float))
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"{path}: obj_scale: expected a positive number, got {d['obj_scale']!r}")
    wrist, postures = {}, {}
    for s in STAGES:
        q = np.asarray(d[f"{s}_qpos"], float)
        if q.shape != (7 + nj,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{path}: {s}_qpos: expected {7 + nj} finite numbers (7 wrist pose "
                             f"+ {nj} joints), got shape {q.shape}"
                             + (" with NaN" if q.shape == (7 + nj,) else ""))
        wrist[s] = check_pose(q[:7], f"{path}: {s}_qpos[:7]")
        postures[s] = q[7:]
    obj_path = str(d["obj_path"])
    name = pathlib.PurePath(obj_path).name
    if name not in objects:
        objects[name] = _object(checkout, obj_path)  # raises for a missing object
    return dict(object_id=name, scale=scale,
                object_pose=check_pose(d["obj_pose"], f"{path}: obj_pose"),
                wrist_pose=wrist, postures=postures)


def read_dexgraspbench(root, *, hand_xml=None, limit: int | None = None) -> GraspSet:
    """Read DexGraspBench grasp files into a :class:`GraspSet`.

    Args:
      root: a DexGraspBench checkout (one run under ``output/``), a run folder or its
        ``graspdata`` folder.
      hand_xml: the hand's MJCF; default the checkout's Shadow hand.
      limit: read only the first ``limit`` files (by object, then folder, then number).

    Returns:
      The GraspSet: stages pregrasp, grasp, squeeze; a file that cannot be read is a row
      whose ``error`` names the file and field, and the others are read.

    Raises:
      ValueError: the folder holds no grasp files; FileNotFoundError: no hand file.
    """
    root = pathlib.Path(root)
    if not root.is_dir():
        raise ValueError(f"root: expected a DexGraspBench folder, got {str(root)!r} (not a folder)")
    checkout, folder = _graspdata(root)
    hand_xml = pathlib.Path(hand_xml) if hand_xml is not None else checkout / DEFAULT_HAND
    if not hand_xml.is_file():
        raise FileNotFoundError(f"hand_xml: no hand file {hand_xml}")
    names = hand_joint_names(hand_xml)
    files = _grasp_files(folder)[:limit]
    if not files:
        raise ValueError(f"root: no grasp files (*.npy) under {folder}")
    objects: dict[str, ObjectModel] = {}
    rows = []
    for f in files:
        source = str(f.relative_to(checkout))
        try:
            rows.append({**_row(f, checkout, len(names), objects), "source": source})
        except ValueError as err:
            rows.append({"source": source, "error": str(err),
                         "object_id": f.relative_to(folder).parts[0]})
    return assemble("dexgraspbench", hand_xml, names, STAGES, objects, rows)
