"""Grasps of real robot hands simulated in MuJoCo, turned into jaxgrasp Grasps.

Load a hand model (MJCF: the Shadow Hand shipped in the ``mujoco-mjx`` wheel, the PSYONIC
Ability and Schunk SVH hands shipped in ``robosuite-models``, or any MJCF path), place a box,
cylinder, sphere or mesh relative to the palm, close the hand in simulation until it holds the
object under gravity, and read MuJoCo's hand-object contacts into a :class:`jaxgrasp.Grasp`:
contact points and inward normals, the hand Jacobian of the contact points restricted to the
hand's joints, the actuation matrix S from the actuator transmissions and the joint equality
couplings, the joint stiffness, and the object's weight as the external wrench.

Grasps of the field's datasets (:mod:`jaxgrasp.datasets`) get their scene
(:func:`dataset_scene`: the user's hand MJCF and an object of many convex pieces), their
contacts at a stored posture as a Grasp (:func:`stored_grasp`) and DexGraspBench's
evaluation (:func:`bench_replay`, settings :class:`BenchSettings`), and DexGraspNet's test
replayed (:func:`dexgraspnet_replay` in :func:`dexgraspnet_scene`, settings
:class:`DexGraspNetSettings`).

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

try:
    import mujoco  # noqa: F401
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "jaxgrasp.mujoco needs MuJoCo and the hand-model wheels: in a checkout of jaxgrasp, "
        "pip install \".[mujoco]\""
    ) from err

from jaxgrasp.mujoco._datasets import (
    BENCH_DIRECTIONS, BenchSettings, DatasetScene, Replay, StoredContacts, bench_replay,
    build_scene as dataset_scene, dataset_grasps, scene_for, set_state, stored_grasp,
)
from jaxgrasp.mujoco._dexgraspnet import (
    DGN_DIRECTIONS, DexGraspNetSettings, dexgraspnet_replay, dexgraspnet_scene,
    dexgraspnet_scene_for, pressed_posture,
)
from jaxgrasp.mujoco._extract import (
    SimGrasps, actuation_matrix, contact_jacobian, equality_rows, grasp_from_sim,
    grasps_from_sim, hand_contacts, joint_stiffness,
)
from jaxgrasp.mujoco._presets import (
    DEFAULT_CONTACT_STIFFNESS, DEFAULT_JOINT_STIFFNESS, HAND_NAMES, SimHand, load_hand,
)
from jaxgrasp.mujoco._squeeze import (
    Controls, body_contact_forces, contact_fmax, squeeze_controls,
)
from jaxgrasp.mujoco._replay import (
    DIRECTION_NAMES, DIRECTIONS, HoldLevels, bounding_radius, grasps_from_qpos, hold_levels,
    stored_scene,
)
from jaxgrasp.mujoco._simulate import GraspObject, PoseInfo, simulate_grasp

__all__ = [
    "BENCH_DIRECTIONS",
    "BenchSettings",
    "DatasetScene",
    "Replay",
    "StoredContacts",
    "bench_replay",
    "dataset_grasps",
    "dataset_scene",
    "scene_for",
    "set_state",
    "stored_grasp",
    "Controls",
    "body_contact_forces",
    "contact_fmax",
    "squeeze_controls",
    "DGN_DIRECTIONS",
    "DexGraspNetSettings",
    "dexgraspnet_replay",
    "dexgraspnet_scene",
    "dexgraspnet_scene_for",
    "pressed_posture",
    "DEFAULT_CONTACT_STIFFNESS",
    "DEFAULT_JOINT_STIFFNESS",
    "DIRECTION_NAMES",
    "DIRECTIONS",
    "HAND_NAMES",
    "GraspObject",
    "HoldLevels",
    "SimHand",
    "PoseInfo",
    "SimGrasps",
    "actuation_matrix",
    "bounding_radius",
    "contact_jacobian",
    "equality_rows",
    "grasp_from_sim",
    "grasps_from_qpos",
    "grasps_from_sim",
    "hand_contacts",
    "hold_levels",
    "joint_stiffness",
    "load_hand",
    "simulate_grasp",
    "stored_scene",
]
