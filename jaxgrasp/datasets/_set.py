"""The columnar grasp set that every dataset reader returns, and the objects it refers to."""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Mapping

import numpy as np


@dataclasses.dataclass(frozen=True)
class ObjectModel:
    """An object of a dataset: its convex pieces, in the units of its files.

    Attributes:
      name: the object's id in its dataset (its folder or file stem).
      pieces: one (k, 3) vertex array per convex piece, in the file's units (a grasp's
        ``scale`` times them gives metres); each becomes its own collision geom.
      source: the file or folder the pieces were read from.
      unit_volume: the object's volume at scale 1 as the dataset states it (m^3), which
        sets the density of the mass rule; None: the pieces' own volume.
    """

    name: str
    pieces: tuple[np.ndarray, ...]
    source: str
    unit_volume: float | None = None


@dataclasses.dataclass(frozen=True)
class GraspSet:
    """Grasps of one hand on a dataset's objects, one row per grasp.

    A row that could not be read keeps its place: ``error`` says which file and field, its
    numbers are NaN, and everything downstream skips it (``ok``).

    Attributes:
      dataset: "dexgraspbench" or "dexgraspnet" (or a user's name).
      hand_xml: the hand's MJCF file.
      joint_names: (nj,) the hand joints of every posture's columns, MJCF names.
      stages: the postures each grasp stores, in replay order: ("pregrasp", "grasp",
        "squeeze") for DexGraspBench, ("grasp",) for DexGraspNet.
      objects: object id -> :class:`ObjectModel`.
      object_id: (n,) str. scale: (n,) the factor from the object's files to metres.
      object_pose: (n, 7) the object's pose in the world, (x, y, z, qw, qx, qy, qz).
      wrist_pose: stage -> (n, 7) the pose in the world of the hand file's world frame.
      postures: stage -> (n, nj) joint positions, ``joint_names`` order.
      source: (n,) str, the file (and ``#k`` entry) each row was read from.
      error: (n,) str, "" for a row read whole.
    """

    dataset: str
    hand_xml: pathlib.Path
    joint_names: tuple[str, ...]
    stages: tuple[str, ...]
    objects: Mapping[str, ObjectModel]
    object_id: np.ndarray
    scale: np.ndarray
    object_pose: np.ndarray
    wrist_pose: Mapping[str, np.ndarray]
    postures: Mapping[str, np.ndarray]
    source: np.ndarray
    error: np.ndarray

    def __len__(self) -> int:
        return len(self.object_id)

    @property
    def ok(self) -> np.ndarray:
        """(n,) bool: the row was read whole."""
        return self.error == ""

    def select(self, index) -> "GraspSet":
        """The rows ``index`` (an index array, a slice or a boolean mask), in that order."""
        idx = np.arange(len(self))[index]
        kept = set(self.object_id[idx].tolist())
        return dataclasses.replace(
            self, objects={k: v for k, v in self.objects.items() if k in kept},
            object_id=self.object_id[idx], scale=self.scale[idx],
            object_pose=self.object_pose[idx],
            wrist_pose={k: v[idx] for k, v in self.wrist_pose.items()},
            postures={k: v[idx] for k, v in self.postures.items()},
            source=self.source[idx], error=self.error[idx])


def assemble(dataset, hand_xml, joint_names, stages, objects, rows) -> GraspSet:
    """A GraspSet from per-row dicts (``object_id``, ``scale``, ``object_pose``,
    ``wrist_pose`` and ``postures`` by stage, ``source``, ``error``); a row with an error
    may leave its numbers out (they become NaN)."""
    n, nj = len(rows), len(joint_names)

    def column(get, shape):
        out = np.full((n, *shape), np.nan)
        for i, r in enumerate(rows):
            if not r.get("error"):
                out[i] = get(r)
        return out

    return GraspSet(
        dataset=dataset, hand_xml=pathlib.Path(hand_xml), joint_names=tuple(joint_names),
        stages=tuple(stages), objects=dict(objects),
        object_id=np.array([str(r.get("object_id", "")) for r in rows], dtype=object),
        scale=column(lambda r: r["scale"], ()),
        object_pose=column(lambda r: r["object_pose"], (7,)),
        wrist_pose={s: column(lambda r, s=s: r["wrist_pose"][s], (7,)) for s in stages},
        postures={s: column(lambda r, s=s: r["postures"][s], (nj,)) for s in stages},
        source=np.array([str(r["source"]) for r in rows], dtype=object),
        error=np.array([str(r.get("error") or "") for r in rows], dtype=object))


def read_obj_pieces(path) -> tuple[np.ndarray, ...]:
    """The convex pieces of a Wavefront OBJ file: one (k, 3) vertex array per ``o`` (or
    ``g``) group that has faces, the whole file as one piece when it has no groups.

    Raises:
      ValueError: naming the file, when it cannot be read or holds no vertex.
    """
    path = pathlib.Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as err:
        raise ValueError(f"{path}: cannot read the mesh ({err.strerror})") from None
    verts, groups, current = [], [], None
    for line in lines:
        if line.startswith("v "):
            try:
                verts.append([float(x) for x in line.split()[1:4]])
            except ValueError:
                raise ValueError(f"{path}: a vertex line is not three numbers: {line!r}") from None
        elif line.startswith(("o ", "g ")):
            current = set()
            groups.append(current)
        elif line.startswith("f "):
            if current is None:
                current = set()
                groups.append(current)
            for token in line.split()[1:]:
                k = int(token.split("/")[0])
                current.add(k - 1 if k > 0 else len(verts) + k)
    v = np.asarray(verts, float).reshape(-1, 3)
    if not len(v) or not np.all(np.isfinite(v)):
        raise ValueError(f"{path}: expected finite vertices, found {len(v)}")
    pieces = tuple(v[sorted(g)] for g in groups if len(g) >= 4)
    return pieces or (v,)


def check_pose(pose, where: str) -> np.ndarray:
    """A finite (7,) pose with a nonzero quaternion, normalised; ValueError naming
    ``where`` otherwise."""
    p = np.asarray(pose, float)
    if p.shape != (7,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: expected a finite (7,) pose (x, y, z, qw, qx, qy, qz), got "
                         f"shape {p.shape}" + ("" if p.shape != (7,) else " with NaN"))
    q = np.linalg.norm(p[3:])
    if not q > 0:
        raise ValueError(f"{where}: the quaternion is zero")
    return np.r_[p[:3], p[3:] / q]


def from_arrays(hand_xml, objects, object_id, scale, object_pose, postures, *,
                wrist_pose=None, joint_names=None, dataset: str = "user") -> GraspSet:
    """A GraspSet of your own grasps (one stage, "grasp"), checked.

    Args:
      hand_xml: the hand's MJCF file (metres, as MuJoCo's units are).
      objects: object id -> :class:`ObjectModel`, or -> a list of (k, 3) vertex arrays
        (the convex pieces, in the units that ``scale`` turns into metres).
      object_id: (n,) which object each grasp holds. scale: a number or (n,).
      object_pose: (7,) or (n, 7) the object's pose in the world (x, y, z, qw, qx, qy, qz).
      postures: (n, nj) joint positions in ``joint_names`` order, or a list of dicts
        joint name -> position (every joint of ``joint_names`` given).
      wrist_pose: (7,) or (n, 7), the pose in the world of the hand file's world frame
        (default: the identity: the hand stays where its file puts it).
      joint_names: the dataset's hand joints (default: the file's hinge and slide joints,
        in its order).

    Raises:
      ValueError: naming the argument (and the grasp) that is malformed.
    """
    import pathlib as _p

    from jaxgrasp.datasets._dexgraspbench import hand_joint_names

    hand_xml = _p.Path(hand_xml)
    if not hand_xml.is_file():
        raise ValueError(f"hand_xml: no file {hand_xml}")
    names = tuple(joint_names) if joint_names is not None else hand_joint_names(hand_xml)
    known = set(hand_joint_names(hand_xml))
    unknown = [j for j in names if j not in known]
    if unknown:
        raise ValueError(f"joint_names: {unknown[0]!r} is not a hinge or slide joint of "
                         f"{hand_xml.name}")
    models = {k: v if isinstance(v, ObjectModel) else
              ObjectModel(str(k), tuple(np.asarray(p, float).reshape(-1, 3) for p in v),
                          f"{k} (given)") for k, v in objects.items()}
    ids = np.asarray(object_id, dtype=object).reshape(-1)
    n = len(ids)
    missing = [str(k) for k in ids if k not in models]
    if missing:
        raise ValueError(f"object_id: {missing[0]!r} is not a key of objects")
    if isinstance(postures, (list, tuple)) and postures and isinstance(postures[0], dict):
        rows = []
        for i, d in enumerate(postures):
            extra = sorted(set(d) - set(names))
            if extra or len(d) != len(names):
                absent = sorted(set(names) - set(d))
                raise ValueError(f"postures[{i}]: " + (f"unknown joint {extra[0]!r}" if extra
                                 else f"no value for joint {absent[0]!r}"))
            rows.append([float(d[j]) for j in names])
        q = np.asarray(rows, float)
    else:
        q = np.asarray(postures, float)
    if q.shape != (n, len(names)) or not np.all(np.isfinite(q)):
        raise ValueError(f"postures: expected finite ({n}, {len(names)}) joint positions, got "
                         f"shape {q.shape}")
    s = np.broadcast_to(np.asarray(scale, float), (n,))
    if not np.all(s > 0):
        raise ValueError(f"scale: expected positive factors, got {scale}")

    def poses(x, what):
        x = np.broadcast_to(np.asarray(x, float), (n, 7))
        return np.array([check_pose(p, f"{what}[{i}]") for i, p in enumerate(x)]).reshape(n, 7)

    obj = poses(object_pose, "object_pose")
    wrist = poses([0, 0, 0, 1, 0, 0, 0] if wrist_pose is None else wrist_pose, "wrist_pose")
    return GraspSet(dataset=dataset, hand_xml=hand_xml, joint_names=names, stages=("grasp",),
                    objects=models, object_id=ids, scale=s.copy(), object_pose=obj,
                    wrist_pose={"grasp": wrist}, postures={"grasp": q},
                    source=np.array([f"{dataset}#{i}" for i in range(n)], dtype=object),
                    error=np.full(n, "", dtype=object))
