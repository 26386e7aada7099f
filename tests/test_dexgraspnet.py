"""DexGraspNet's format on a miniature checkout written here: a two-finger hand in the
Shadow file's style (``robot0:`` joint names, the palm the single root body, the hand's
geoms in a class as theirs are: a geom default of the main class would reach the object's
geoms too), a box of two convex pieces, and a dataset file of a few grasps, some malformed."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from jaxgrasp.datasets import read_dexgraspnet  # noqa: E402
from jaxgrasp.datasets._dexgraspnet import quat_from_sxyz  # noqa: E402
from jaxgrasp.mujoco._datasets import set_state  # noqa: E402
from jaxgrasp.mujoco._dexgraspnet import (  # noqa: E402
    DexGraspNetSettings, dexgraspnet_replay, dexgraspnet_scene_for, pressed_posture,
)

# the palm carries DexGraspNet's six wrist coordinates as joints: slides along x, y, z, then
# hinges about z, y, x (MuJoCo composes a body's joints in order, R = Rz Ry Rx, sxyz), so
# the full model, these joints set, is where DexGraspNet's kinematics puts the hand
HAND = """<mujoco model="pinch">
  <compiler angle="radian"/>
  <default><default class="robot0:DC_Hand"><geom conaffinity="0" density="300"/></default>
  </default>
  <worldbody>
    <body name="robot0:palm" childclass="robot0:DC_Hand">
      <joint name="WRJTx" type="slide" axis="1 0 0"/>
      <joint name="WRJTy" type="slide" axis="0 1 0"/>
      <joint name="WRJTz" type="slide" axis="0 0 1"/>
      <joint name="WRJRz" axis="0 0 1"/>
      <joint name="WRJRy" axis="0 1 0"/>
      <joint name="WRJRx" axis="1 0 0"/>
      <geom name="robot0:C_palm" type="box" size="0.05 0.02 0.01" pos="0 0 0.06"/>
      <body name="robot0:ffproximal" pos="0.04 0 0.05">
        <joint name="robot0:FFJ1" axis="0 1 0" range="-0.6 1.2"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.035" size="0.008"/>
        <body name="robot0:ffdistal" pos="0 0 -0.035">
          <joint name="robot0:FFJ0" axis="0 1 0" range="-0.6 1.2"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.03" size="0.008"/>
        </body>
      </body>
      <body name="robot0:thproximal" pos="-0.04 0 0.05">
        <joint name="robot0:THJ1" axis="0 -1 0" range="-0.6 1.2"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.035" size="0.008"/>
        <body name="robot0:thdistal" pos="0 0 -0.035">
          <joint name="robot0:THJ0" axis="0 -1 0" range="-0.6 1.2"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.03" size="0.008"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="robot0:A_FFJ1" joint="robot0:FFJ1" kp="1" ctrlrange="-0.6 1.2"
              forcerange="-1 1"/>
    <position name="robot0:A_FFJ0" joint="robot0:FFJ0" kp="1" ctrlrange="-0.6 1.2"
              forcerange="-1 1"/>
    <position name="robot0:A_THJ1" joint="robot0:THJ1" kp="1" ctrlrange="-0.6 1.2"
              forcerange="-1 1"/>
    <position name="robot0:A_THJ0" joint="robot0:THJ0" kp="1" ctrlrange="-0.6 1.2"
              forcerange="-1 1"/>
  </actuator>
</mujoco>
"""
FINGERS = ("robot0:FFJ1", "robot0:FFJ0", "robot0:THJ1", "robot0:THJ0")
# each distal capsule's tip then sits 0.3 mm inside the box's side at x = +-0.015 m
CLOSED = (0.15, 0.264, 0.15, 0.264)
OPEN = (-0.4, -0.4, -0.4, -0.4)
SCALE = 0.1


def _cube(lo, hi) -> list[np.ndarray]:
    return [np.array([x, y, z]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
            for z in (lo[2], hi[2])]


def _box_obj() -> str:
    """A 0.3 x 0.3 x 0.6 box (file units; 3 x 3 x 6 cm at SCALE) as two ``o`` groups."""
    lines, base = [], 0
    for k, (lo, hi) in enumerate((((-0.15, -0.15, -0.3), (0.15, 0.15, 0.0)),
                                  ((-0.15, -0.15, 0.0), (0.15, 0.15, 0.3)))):
        lines.append(f"o piece{k}")
        lines += [f"v {x} {y} {z}" for x, y, z in _cube(lo, hi)]
        # the 12 triangles of the cube's faces (vertex index bits: x 4, y 2, z 1)
        for a, b, c, d in ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6),
                           (0, 2, 6, 4), (1, 5, 7, 3)):
            lines.append(f"f {base + a + 1} {base + b + 1} {base + c + 1}")
            lines.append(f"f {base + a + 1} {base + c + 1} {base + d + 1}")
        base += 8
    return "\n".join(lines) + "\n"


def _qpos(fingers, t=(0.0, 0.0, 0.0), r=(0.0, 0.0, 0.0)) -> dict:
    q = {f"WRJT{a}": v for a, v in zip("xyz", t)}
    q.update({f"WRJR{a}": v for a, v in zip("xyz", r)})
    q.update(dict(zip(FINGERS, fingers)))
    return q


@pytest.fixture
def checkout(tmp_path):
    """A DexGraspNet-shaped folder: ``box.npy`` (6 entries, 3 malformed) with its mesh and
    ``gone.npy`` (1 entry) whose mesh is missing."""
    mjcf = tmp_path / "grasp_generation" / "mjcf"
    mjcf.mkdir(parents=True)
    (mjcf / "shadow_hand_wrist_free.xml").write_text(HAND)
    (tmp_path / "data" / "meshdata" / "box" / "coacd").mkdir(parents=True)
    (tmp_path / "data" / "meshdata" / "box" / "coacd" / "decomposed.obj").write_text(_box_obj())
    ds = tmp_path / "data" / "dataset"
    ds.mkdir(parents=True)
    nan = _qpos(CLOSED)
    nan["robot0:FFJ0"] = float("nan")
    unknown = {**_qpos(CLOSED), "robot0:XXJ9": 0.1}
    entries = [
        {"qpos": _qpos(CLOSED), "scale": SCALE},
        {"qpos": _qpos(OPEN), "scale": SCALE},
        {"qpos": _qpos(CLOSED)},  # no scale
        {"qpos": nan, "scale": SCALE},
        {"qpos": unknown, "scale": SCALE},
        # a quarter turn about z maps the square box onto itself: the same grasp
        {"qpos": _qpos(CLOSED, r=(0.0, 0.0, np.pi / 2)), "scale": SCALE},
    ]
    np.save(ds / "box.npy", np.array(entries, dtype=object), allow_pickle=True)
    np.save(ds / "gone.npy", np.array([{"qpos": _qpos(CLOSED), "scale": SCALE}], dtype=object),
            allow_pickle=True)
    return tmp_path


def test_reads_rows_pieces_and_errors(checkout):
    gs = read_dexgraspnet(checkout)
    assert gs.dataset == "dexgraspnet" and gs.stages == ("grasp",)
    assert gs.joint_names == FINGERS
    assert len(gs) == 7
    assert list(gs.source[:2]) == ["data/dataset/box.npy#0", "data/dataset/box.npy#1"]
    assert gs.source[6] == "data/dataset/gone.npy#0"
    assert len(gs.objects["box"].pieces) == 2 and gs.objects["box"].unit_volume is None
    assert list(gs.ok) == [True, True, False, False, False, True, False]
    assert "box.npy#2" in gs.error[2] and "'scale'" in gs.error[2]
    assert "box.npy#3" in gs.error[3] and "robot0:FFJ0" in gs.error[3]
    assert "box.npy#4" in gs.error[4] and "robot0:XXJ9" in gs.error[4]
    assert "decomposed.obj" in gs.error[6] and "gone" in gs.error[6]
    assert np.isnan(gs.postures["grasp"][2]).all()
    np.testing.assert_allclose(gs.postures["grasp"][0], CLOSED)
    np.testing.assert_allclose(gs.object_pose[0], [0, 0, 0, 1, 0, 0, 0])


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(ValueError, match="data/dataset"):
        read_dexgraspnet(tmp_path / "nowhere")


@pytest.mark.parametrize("angles", [(0.3, -1.2, 2.5), (np.pi / 2, 0.0, 0.0), (-2.0, 1.4, -0.7)])
def test_sxyz_quaternion_matches_rotation_matrices(angles):
    def turn(axis, a):
        c, s = np.cos(a), np.sin(a)
        i, j = (axis + 1) % 3, (axis + 2) % 3
        R = np.eye(3)
        R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
        return R

    expected = turn(2, angles[2]) @ turn(1, angles[1]) @ turn(0, angles[0])
    got = np.zeros(9)
    mujoco.mju_quat2Mat(got, quat_from_sxyz(*angles))
    np.testing.assert_allclose(got.reshape(3, 3), expected, atol=1e-12)


def test_wrist_pose_puts_the_hand_where_the_wrist_joints_do(checkout):
    """The scene's mocap hand at the read wrist pose has its bodies where the full file, its
    six wrist joints set to the stored values, has them."""
    rng = np.random.default_rng(3)
    entries = [{"qpos": _qpos(rng.uniform(-0.5, 1.0, 4), t=rng.uniform(-0.2, 0.2, 3),
                              r=rng.uniform(-3, 3, 3)), "scale": SCALE} for _ in range(5)]
    path = checkout / "data" / "dataset" / "box.npy"
    np.save(path, np.array(entries, dtype=object), allow_pickle=True)
    gs = read_dexgraspnet(checkout)
    full = mujoco.MjModel.from_xml_string(HAND)
    fd = mujoco.MjData(full)
    bodies = ("robot0:ffdistal", "robot0:thdistal", "robot0:palm")
    checked = 0
    for i, e in enumerate(entries):
        for name, v in e["qpos"].items():
            fd.qpos[full.jnt_qposadr[full.joint(name).id]] = v
        mujoco.mj_kinematics(full, fd)
        scene = dexgraspnet_scene_for(gs, i)
        set_state(scene, gs.wrist_pose["grasp"][i], gs.postures["grasp"][i], gs.object_pose[i])
        for b in bodies:
            np.testing.assert_allclose(scene.data.xpos[scene.model.body(b).id],
                                       fd.xpos[full.body(b).id], atol=1e-12)
            checked += 1
    assert checked == 15


def test_press_step_closes_the_fingers(checkout):
    gs = read_dexgraspnet(checkout)
    scene = dexgraspnet_scene_for(gs, 0)
    q = gs.postures["grasp"][0]
    target = pressed_posture(scene, gs.wrist_pose["grasp"][0], q, gs.object_pose[0])
    # each finger's contact is its distal tip against the box's side: both joints flex
    assert np.all(target > q + 1e-3)
    wide = pressed_posture(scene, gs.wrist_pose["grasp"][1], gs.postures["grasp"][1],
                           gs.object_pose[1])
    np.testing.assert_array_equal(wide, gs.postures["grasp"][1])  # no contact, no step


@pytest.mark.parametrize("row,holds", [(0, True), (5, True), (1, False)])
def test_replay_closed_holds_open_fails(checkout, row, holds):
    gs = read_dexgraspnet(checkout)
    settings = DexGraspNetSettings()
    scene = dexgraspnet_scene_for(gs, row, settings)
    r = dexgraspnet_replay(scene, gs.wrist_pose["grasp"][row], gs.postures["grasp"][row],
                           gs.object_pose[row], settings)
    assert r.success is holds, r.reason
    if holds:
        assert r.directions == 6 and r.displacement < 0.03  # held, not dropped
    else:
        assert r.directions == 1 and "lost contact" in r.reason
