"""The field's grasp datasets read as they are: DexGraspBench (BODex's grasps) and
DexGraspNet, into one columnar :class:`GraspSet` (object, scale, object pose, the stored
postures, the objects' convex pieces, the hand model). Needs the ``mujoco`` extra (the hand
files are MJCF).

Scoring and replaying them: :mod:`jaxgrasp.mujoco` (``dataset_scene``,
``dataset_grasps``, ``bench_replay``); the command ``jaxgrasp score --format``; the
benchmark ``benchmarks/datasets.py``. See ``docs/datasets.md``.

Example:
  >>> from jaxgrasp import datasets
  >>> gs = datasets.read("DexGraspBench", format="dexgraspbench")   # doctest: +SKIP
  >>> len(gs), gs.stages                                             # doctest: +SKIP
  (400, ('pregrasp', 'grasp', 'squeeze'))
"""

from __future__ import annotations

from jaxgrasp.datasets._dexgraspbench import read_dexgraspbench
from jaxgrasp.datasets._set import GraspSet, ObjectModel, from_arrays, read_obj_pieces

FORMATS = ("dexgraspbench", "dexgraspnet")


def read_dexgraspnet(root, **kwargs) -> GraspSet:
    """Read a DexGraspNet checkout (``data/dataset/*.npy``); see
    :func:`jaxgrasp.datasets._dexgraspnet.read_dexgraspnet`."""
    from jaxgrasp.datasets._dexgraspnet import read_dexgraspnet as read

    return read(root, **kwargs)


def read(root, format: str, **kwargs) -> GraspSet:
    """Read a dataset folder of ``format`` ("dexgraspbench" or "dexgraspnet")."""
    if format not in FORMATS:
        raise ValueError(f"format: expected one of {FORMATS}, got {format!r}")
    return (read_dexgraspbench if format == "dexgraspbench" else read_dexgraspnet)(root, **kwargs)


__all__ = ["FORMATS", "GraspSet", "ObjectModel", "from_arrays", "read", "read_dexgraspbench",
           "read_dexgraspnet", "read_obj_pieces"]
