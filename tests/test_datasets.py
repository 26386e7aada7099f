"""DexGraspBench's format read as it is, scenes of many-piece objects and the benchmark's
replay, on a miniature folder written here (two slide-joint fingers on a two-piece box)."""

import json
import pickle

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import jaxgrasp  # noqa: E402
from jaxgrasp import datasets  # noqa: E402

HALF = 0.02  # the box's half size, m

# a palm with two fingers sliding along x towards each other and a third along -y, position
# servos kp 200 N/m
HAND = """<mujoco model="mini">
  <compiler autolimits="true"/>
  <worldbody>
    <body name="palm" pos="0 0 0.05">
      <geom type="box" size="0.05 0.02 0.005"/>
      <body name="left" pos="-0.05 0 -0.05">
        <joint name="L" type="slide" axis="1 0 0" range="-0.03 0.05"/>
        <geom type="box" size="0.004 0.015 0.015" mass="0.02"/>
      </body>
      <body name="right" pos="0.05 0 -0.05">
        <joint name="R" type="slide" axis="-1 0 0" range="-0.03 0.05"/>
        <geom type="box" size="0.004 0.015 0.015" mass="0.02"/>
      </body>
      <body name="back" pos="0 0.05 -0.05">
        <joint name="B" type="slide" axis="0 -1 0" range="-0.03 0.05"/>
        <geom type="box" size="0.015 0.004 0.015" mass="0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="aL" joint="L" kp="200" forcerange="-5 5"/>
    <position name="aR" joint="R" kp="200" forcerange="-5 5"/>
    <position name="aB" joint="B" kp="200" forcerange="-5 5"/>
  </actuator>
</mujoco>
"""


def _box_obj(lo, hi) -> str:
    v = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    return ("".join(f"v {x} {y} {z}\n" for x, y, z in v)
            + "".join("f " + " ".join(map(str, f)) + "\n" for f in faces))


def _grasp(q, *, scale=1.0, obj="assets/obj/box"):
    wrist = [0, 0, 0, 1, 0, 0, 0]
    return {"obj_pose": np.array([0, 0, 0, 1.0, 0, 0, 0]), "obj_scale": np.float64(scale),
            "obj_path": obj,
            **{f"{s}_qpos": np.r_[wrist, q].astype(float) for s in ("pregrasp", "grasp")},
            "squeeze_qpos": np.r_[wrist, np.asarray(q) + 0.005].astype(float)}


def _save(path, d):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.array(d, dtype=object), allow_pickle=True)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A miniature DexGraspBench checkout: the hand, a box of two convex pieces, and grasps
    0 closed (pads 5 mm into the box: they touch it), 1 wide open, 2-5 malformed."""
    root = tmp_path_factory.mktemp("dgb")
    (root / "assets/hand/shadow").mkdir(parents=True)
    (root / "assets/hand/shadow/right_hand.xml").write_text(HAND)
    meshes = root / "assets/obj/box/urdf/meshes"
    meshes.mkdir(parents=True)
    (meshes / "convex_piece_000.obj").write_text(_box_obj((-HALF, -HALF, -HALF), (0, HALF, HALF)))
    (meshes / "convex_piece_001.obj").write_text(_box_obj((0, -HALF, -HALF), (HALF, HALF, HALF)))
    (root / "assets/obj/box/info").mkdir()
    (root / "assets/obj/box/info/simplified.json").write_text(
        json.dumps({"mass": 8 * HALF ** 3 * 500.0, "density": 500.0, "scale": 1.0}))
    grasps = root / "output/mini/graspdata/box/scale100_pose000"
    touch = 0.05 - HALF - 0.004  # the slide that brings a pad's face to the box
    _save(grasps / "0.npy", _grasp([touch + 0.001] * 3))
    _save(grasps / "1.npy", _grasp([-0.03] * 3))
    bad = _grasp([touch] * 3)
    del bad["obj_scale"]
    _save(grasps / "2.npy", bad)
    nan = _grasp([touch] * 3)
    nan["grasp_qpos"][8] = np.nan
    _save(grasps / "3.npy", nan)
    _save(grasps / "4.npy", {**_grasp([touch] * 3), "grasp_qpos": np.zeros(5)})
    _save(grasps / "5.npy", _grasp([touch] * 3, obj="assets/obj/nowhere"))
    (grasps / "6.npy").write_bytes(b"not a numpy file")
    return root


def test_reads_rows_in_order_and_flags_each_malformed_file(bench):
    gs = datasets.read(bench, format="dexgraspbench")
    assert len(gs) == 7 and gs.stages == ("pregrasp", "grasp", "squeeze")
    assert gs.joint_names == ("L", "R", "B")
    assert [s.rsplit("/", 1)[1] for s in gs.source] == [f"{k}.npy" for k in range(7)]
    assert gs.ok.tolist() == [True, True, False, False, False, False, False]
    err = gs.error
    assert "2.npy: missing field 'obj_scale'" in err[2]
    assert "3.npy: grasp_qpos: expected 10 finite numbers" in err[3] and "NaN" in err[3]
    assert "4.npy: grasp_qpos: expected 10 finite numbers" in err[4] and "(5,)" in err[4]
    assert "obj_path: no convex pieces" in err[5] and "nowhere" in err[5]
    assert "6.npy: not a grasp file" in err[6]
    assert np.isnan(gs.scale[2]) and gs.scale[0] == 1.0
    box = gs.objects["box"]
    assert len(box.pieces) == 2 and all(p.shape == (8, 3) for p in box.pieces)
    assert box.unit_volume == pytest.approx(8 * HALF ** 3)
    assert len(datasets.read(bench, format="dexgraspbench", limit=2)) == 2


def test_reader_errors_name_the_argument(bench, tmp_path):
    with pytest.raises(ValueError, match="format: expected one of"):
        datasets.read(bench, format="dexgrasp")
    with pytest.raises(ValueError, match="root: expected a DexGraspBench folder"):
        datasets.read(tmp_path / "absent", format="dexgraspbench")
    with pytest.raises(ValueError, match="root: no output/<run>/graspdata folder"):
        datasets.read(tmp_path, format="dexgraspbench")
    with pytest.raises(FileNotFoundError, match="hand_xml: no hand file"):
        datasets.read(bench, format="dexgraspbench", hand_xml=tmp_path / "hand.xml")


def test_obj_groups_are_pieces(tmp_path):
    f = tmp_path / "two.obj"
    a = _box_obj((0, 0, 0), (1, 1, 1))
    # the second group's faces index the file's vertices 9..16
    b = ["f " + " ".join(str(int(t) + 8) for t in ln.split()[1:]) if ln.startswith("f ") else ln
         for ln in _box_obj((2, 0, 0), (3, 1, 1)).splitlines()]
    f.write_text("o convex_0\n" + a + "o convex_1\n" + "\n".join(b) + "\n")
    pieces = datasets.read_obj_pieces(f)
    assert len(pieces) == 2 and all(p.shape == (8, 3) for p in pieces)
    assert pieces[0][:, 0].max() == 1 and pieces[1][:, 0].min() == 2
    with pytest.raises(ValueError, match="cannot read the mesh"):
        datasets.read_obj_pieces(tmp_path / "none.obj")


@pytest.fixture(scope="module")
def scene(bench):
    from jaxgrasp.mujoco import _datasets as D

    gs = datasets.read(bench, format="dexgraspbench")
    return gs, D.scene_for(gs, 0)


def test_scene_has_each_piece_as_a_geom_and_the_benchmark_mass(scene):
    gs, sc = scene
    m = sc.model
    geoms = np.flatnonzero(m.geom_bodyid == sc.oid)
    assert len(geoms) == 2
    assert float(m.body_subtreemass[sc.oid]) == pytest.approx(0.1, rel=1e-6)
    assert m.opt.timestep == 0.004 and m.opt.noslip_iterations == 2
    assert int(m.opt.cone) == int(mujoco.mjtCone.mjCONE_ELLIPTIC)
    assert np.all(m.geom_condim == 4) and np.allclose(m.geom_friction[:, 0], 0.6)
    assert sc.hand.joint_names == ("L", "R", "B") and sc.ctrl_map.shape == (3, 3)


def test_stored_grasp_has_one_contact_per_touching_body(scene):
    from jaxgrasp.mujoco import _datasets as D

    jaxgrasp.setup()
    gs, sc = scene
    sg = D.stored_grasp(sc, gs.wrist_pose["grasp"][0], gs.postures["grasp"][0],
                        gs.object_pose[0])
    assert sg.bodies == ("left", "right", "back") and sg.n_raw >= 3
    g = sg.grasp
    assert g.nc == 3 and g.J.shape == (9, 3) and g.S.shape == (3, 3)
    pts, nrm = np.asarray(g.points), np.asarray(g.normals)
    # on the box's faces x = -HALF, x = +HALF, y = +HALF, pressing inwards
    assert np.allclose(pts[[0, 1, 2], [0, 0, 1]], [-HALF, HALF, HALF], atol=2e-3)
    assert np.allclose(nrm, [[1, 0, 0], [-1, 0, 0], [0, -1, 0]], atol=1e-6)
    open_ = D.stored_grasp(sc, gs.wrist_pose["grasp"][1], gs.postures["grasp"][1],
                           gs.object_pose[1])
    assert open_.grasp is None and open_.bodies == ()


def test_replay_holds_a_closed_grasp_and_drops_an_open_one(scene):
    from jaxgrasp.mujoco import _datasets as D

    gs, sc = scene

    def replay(i):
        return D.bench_replay(sc, {s: gs.wrist_pose[s][i] for s in gs.stages},
                              {s: gs.postures[s][i] for s in gs.stages}, gs.object_pose[i])

    held = replay(0)
    assert held.success and held.directions == 6 and held.displacement < 0.05, held
    dropped = replay(1)
    assert not dropped.success and "under -x" in dropped.reason, dropped
    assert dropped.displacement >= 0.05 and dropped.directions == 1


def test_deep_pregrasp_penetration_fails_before_any_push(scene):
    from jaxgrasp.mujoco import _datasets as D

    gs, sc = scene
    deep = {s: gs.postures[s][0] + 0.015 for s in gs.stages}
    r = D.bench_replay(sc, {s: gs.wrist_pose[s][0] for s in gs.stages}, deep,
                       gs.object_pose[0])
    assert not r.success and r.reason.startswith("penetration") and r.directions == 0


def test_hand_meshes_missing_from_their_folder_are_found_in_the_wheel(tmp_path):
    from jaxgrasp.mujoco._presets import resolve_meshes

    xml = tmp_path / "hand.xml"
    xml.write_text('<mujoco><compiler meshdir="../nowhere"/><asset><mesh file="palm.obj"/>'
                   '</asset><worldbody><body><geom type="mesh" mesh="palm"/></body>'
                   '</worldbody></mujoco>')
    spec = mujoco.MjSpec.from_file(str(xml))
    resolve_meshes(spec, xml)
    assert spec.meshes[0].file.endswith("shadow_hand/assets/palm.obj")
    spec.compile()
    xml.write_text(xml.read_text().replace("palm.obj", "no_such_mesh.obj"))
    spec = mujoco.MjSpec.from_file(str(xml))
    with pytest.raises(FileNotFoundError, match="mesh 'no_such_mesh.obj' is neither at"):
        resolve_meshes(spec, xml)


def test_pickled_grasp_files_are_plain_dicts(bench):
    # the reader takes exactly what np.save of a dict writes (BODex's files)
    path = next((bench / "output/mini/graspdata").rglob("0.npy"))
    with open(path, "rb") as f:
        assert f.read(6) == b"\x93NUMPY"
    assert isinstance(np.load(path, allow_pickle=True).item(), dict)
    assert pickle.dumps(1)  # the files are pickles: the module doc says to read trusted ones


@pytest.mark.slow
def test_score_takes_a_dataset_folder_row_for_row(bench, scene, tmp_path, capsys):
    """`jaxgrasp score --format dexgraspbench`: one results row per grasp file in the
    dataset's order, unreadable and contactless files scored 0 (INFEASIBLE) without stopping
    the others, the values those of the library's calls, and the version and options beside
    the CSV."""
    from jaxgrasp._cli import main
    from jaxgrasp import measures, scoring
    from jaxgrasp.mujoco import _datasets as D

    gs, sc = scene
    g = D.stored_grasp(sc, gs.wrist_pose["grasp"][0], gs.postures["grasp"][0],
                       gs.object_pose[0]).grasp
    opts = ["--format", "dexgraspbench", "--mu", "0.6", "--fmin", "0.01", "--fmax", "5",
            "--quiet"]
    want = {"fc_l1": float(measures.ferrari_canny(g, 0.6, norm="L1")),
            "pcr": float(jaxgrasp.pcr(g, jaxgrasp.QualityParams(mu=0.6, fmin=0.01,
                                                                fmax=5.0)).value)}
    for method, value in want.items():
        out = tmp_path / f"{method}.csv"
        assert main(["score", str(bench), "--out", str(out), "--method", method, *opts]) == 0
        res = scoring.read_results(out)
        assert res["index"].tolist() == list(range(7))
        assert list(res["object_id"]) == list(gs.source)
        assert res["status"][0] == jaxgrasp.Status.CONVERGED and value > 0
        np.testing.assert_allclose(res["value"][0], value, rtol=1e-9)
        assert np.all(res["value"][1:] == 0)
        assert np.all(res["status"][1:] == jaxgrasp.Status.INFEASIBLE)
        side = json.loads((tmp_path / f"{method}.csv.json").read_text())
        assert side["jaxgrasp_version"] == jaxgrasp.__version__
        assert side["run"]["method"] == method and side["run"]["params"]["mu"] == 0.6
        text = out.read_text().splitlines()
        if method == "fc_l1":  # a closed-form measure searches no configuration
            assert text[1].split(",")[5:7] == ["", ""]
    err = capsys.readouterr().err
    assert "7 grasp files in" in err and "5 unreadable, 1 without contacts" in err
    assert "the first unreadable: " in err and "2.npy: missing field 'obj_scale'" in err
    rc = main(["score", str(tmp_path / "none"), "--out", str(tmp_path / "x.csv"), *opts])
    assert rc == 2
    assert "DB (--format dexgraspbench): expected a DexGraspBench folder" in capsys.readouterr().err
    assert main(["score", str(bench), "--out", str(tmp_path / "y.csv")]) == 2
    assert "is a folder, not a database file; for a dataset folder pass --format" in \
        capsys.readouterr().err
