"""A Squeeze as a simulated hand's controls (jaxgrasp.mujoco.squeeze_controls) and the
squeeze benchmark on the miniature DexGraspBench folder of tests/test_datasets.py (three
slide fingers on a two-piece box)."""

import pathlib
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import jaxgrasp as jg  # noqa: E402
from jaxgrasp import datasets  # noqa: E402
from jaxgrasp.mujoco import _datasets as D  # noqa: E402
from jaxgrasp.mujoco import body_contact_forces, contact_fmax, squeeze_controls  # noqa: E402

from test_datasets import bench  # noqa: E402,F401  (the miniature folder, a fixture)

ROOT = pathlib.Path(__file__).resolve().parents[1]
PARAMS = dict(mu=0.6, fmin=0.1)


@pytest.fixture(scope="module")
def closed(bench):  # noqa: F811
    """The closed grasp's scene, its Grasp (w = 0) and PCR squeeze."""
    gs = datasets.read(bench, format="dexgraspbench")
    sc = D.scene_for(gs, 0)
    q = gs.postures["grasp"][0]
    D.set_state(sc, gs.wrist_pose["grasp"][0], q, gs.object_pose[0])
    arrays, bodies, _, _ = D.grasp_arrays(sc, margin=0.002)
    arrays["w"] = np.zeros(6)
    g = jg.make_grasp(**arrays, contact_stiffness=D.DEFAULT_CONTACT_STIFFNESS)
    fmax = contact_fmax(sc, q, g)
    p = jg.QualityParams(**PARAMS, fmax=fmax)
    r = jg.pcr(g, p)
    return gs, sc, q, g, bodies, fmax, r, jg.squeeze(g, r, p)


def test_force_limits_come_from_the_servos(closed):
    gs, sc, q, g, bodies, fmax, r, sq = closed
    # each pad's normal is its slide axis: a unit normal force needs 1 N of its servo,
    # whose force range is 5 N
    assert bodies == ("left", "right", "back")
    np.testing.assert_allclose(fmax, 5.0, rtol=1e-9)


def test_controls_are_the_posture_plus_the_reference_change(closed):
    gs, sc, q, g, bodies, fmax, r, sq = closed
    assert int(sq.status) == jg.Status.CONVERGED
    c = squeeze_controls(sc, q, sq)
    # slide servos of gear 1 on the dataset's joints (the hand's dof order): ctrl = q + dq,
    # and dq = S dz = dz
    np.testing.assert_allclose(c.ctrl, q + sq.dq, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sq.dq, sq.dz, rtol=0, atol=1e-12)
    assert c.position.all() and c.n_clipped == 0 and c.n_force_limited == 0
    # the servo forces that balance J^T lam*: each pad's normal force
    lam_n = np.einsum("ik,ik->i", sq.lam.reshape(3, 3), np.asarray(g.normals))
    np.testing.assert_allclose(c.force, lam_n, rtol=1e-9)


def test_the_simulator_settles_near_the_planned_forces(closed):
    """The model against MuJoCo on this hand: after the squeeze settles, the pads push into
    the box, each at least as hard as planned (MuJoCo's contacts are stiffer than the
    model's 1000 N/m, so the servos stop short of the travel the model allows for), within
    30 % of lam* over the three pads; the lateral pads reach their 5 N force range."""
    gs, sc, q, g, bodies, fmax, r, sq = closed
    c = squeeze_controls(sc, q, sq)
    got = {}
    wrist = {s: gs.wrist_pose[s][0] for s in gs.stages}
    post = {s: gs.postures[s][0] for s in gs.stages}
    post["squeeze"] = post["grasp"]
    rep = D.bench_replay(sc, wrist, post, gs.object_pose[0], squeeze_ctrl=c.ctrl,
                         on_settled=lambda s: got.update(body_contact_forces(s)))
    assert rep.success
    lam = sq.lam.reshape(3, 3)
    F = np.array([got[b] for b in bodies])
    n = np.asarray(g.normals)
    sim_n, plan_n = np.einsum("ik,ik->i", F, n), np.einsum("ik,ik->i", lam, n)
    assert np.all(sim_n >= plan_n * (1 - 1e-6)) and np.all(plan_n > 0)
    assert np.linalg.norm(F - lam) <= 0.3 * np.linalg.norm(lam)
    np.testing.assert_allclose(sim_n[:2], 5.0, rtol=0.01)


def test_out_of_range_commands_are_clipped_and_counted(closed):
    gs, sc, q, g, bodies, fmax, r, sq = closed
    big = jg.Squeeze(**{**sq.__dict__, "dq": 1e3 * sq.dq, "tau": 1e3 * sq.tau})
    c = squeeze_controls(sc, q, big)
    assert c.n_force_limited == 3
    lo, hi = sc.model.actuator_ctrlrange[:, 0], sc.model.actuator_ctrlrange[:, 1]
    limited = sc.model.actuator_ctrllimited.astype(bool)
    assert np.all(~limited | ((c.ctrl >= lo) & (c.ctrl <= hi)))


def test_squeeze_controls_checks_its_arguments(closed):
    gs, sc, q, g, bodies, fmax, r, sq = closed
    with pytest.raises(ValueError, match="qpos"):
        squeeze_controls(sc, q[:2], sq)
    with pytest.raises(ValueError, match="index a batch"):
        squeeze_controls(sc, q, jg.Squeeze(**{**sq.__dict__, "dq": sq.dq[None]}))
    bad = jg.Squeeze(**{**sq.__dict__, "status": np.int32(jg.Status.INFEASIBLE)})
    with pytest.raises(ValueError, match="INFEASIBLE"):
        squeeze_controls(sc, q, bad)
    with pytest.raises(TypeError, match="hand"):
        squeeze_controls("shadow", q, sq)


@pytest.mark.slow
def test_squeeze_benchmark_quick_on_the_miniature_folder(bench, tmp_path):  # noqa: F811
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import squeeze as bench_squeeze

    assert bench_squeeze.main(["--dexgraspbench", str(bench), "--out", str(tmp_path),
                               "--quick", "--workers", "1", "--boot", "200",
                               "--scales", "0.5"]) == 0
    import _prediction

    rows = _prediction.read_rows(tmp_path / "squeeze.csv")
    kinds = bench_squeeze.KINDS + ("pgr_x0.5",)
    # the two readable grasps, each under every kind (the quick run's first 3 rows)
    assert sorted({r["grasp"] for r in rows}) == ["dexgraspbench/0", "dexgraspbench/1"]
    assert [r["squeeze"] for r in rows] == list(kinds) * 2
    by = {(r["grasp"], r["squeeze"]): r for r in rows}
    # the closed grasp holds under its own squeeze and under PGR's; the open one never does
    assert by["dexgraspbench/0", "dataset"]["success"] == "1"
    assert by["dexgraspbench/0", "pgr"]["success"] == "1"
    assert all(by["dexgraspbench/1", k]["success"] == "0" for k in ("dataset", "none"))
    text = (tmp_path / "squeeze.md").read_text()
    assert "| pgr - dataset |" in text and "Model against the simulator" in text
    assert "| pgr_x0.5 - dataset |" in text
    with pytest.raises(SystemExit):
        bench_squeeze.main(["--dexgraspbench", str(bench), "--out", str(tmp_path),
                            "--scales", "0,x"])
    assert (tmp_path / "squeeze.png").stat().st_size > 0
    # the report and the figure again from the table alone: the same report
    (tmp_path / "squeeze.png").unlink()
    assert bench_squeeze.main(["--out", str(tmp_path), "--replot", "--boot", "200"]) == 0
    assert (tmp_path / "squeeze.md").read_text() == text
    assert (tmp_path / "squeeze.png").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_squeeze_reproduces_the_forces_on_every_mujoco_hand():
    """A simulated grasp of each built-in MuJoCo hand (its servos' Kq, its transmission's S,
    the object's weight as w), PCR and PGR H2 in both conventions: the dense NumPy map
    reproduces lam* - lam0 from dz to 1e-9, and the controls are the posture plus M dq."""
    import reference_impl as ref

    from jaxgrasp import mujoco as jgm

    cases = {
        "shadow": (jgm.GraspObject("sphere", (0.03,), mass=0.1, pos=(0.005, -0.045, 0.09)),
                   {}),
        "ability": (jgm.GraspObject("sphere", (0.02,), mass=0.05, pos=(-0.005, 0.045, 0.05)),
                    dict(gravity=(0.0, -9.81, 0.0), gravity_frame="palm")),
        "schunk_svh": (jgm.GraspObject("sphere", (0.02,), mass=0.05,
                                       pos=(-0.01, 0.048, 0.125)),
                       dict(gravity=(0.0, -9.81, 0.0), gravity_frame="palm")),
    }
    params = jg.QualityParams(mu=1.0, fmin=0.01, fmax=10.0)
    checked = 0
    for name, (obj, kw) in cases.items():
        hand = jgm.load_hand(name)
        g, info = jgm.grasp_from_sim(hand, obj, **kw)
        if g is None or g.nc < 3:
            continue
        a = dict(points=np.asarray(g.points), normals=np.asarray(g.normals),
                 center=np.asarray(g.center), J=np.asarray(g.J), S=np.asarray(g.S),
                 stiffness=np.broadcast_to(np.asarray(g.contact_stiffness), (g.nc, 3)),
                 Kq=np.asarray(g.Kq), Kz=np.asarray(g.Kz), w=np.asarray(g.w))
        for convention in ("paper", "syngrasp"):
            for r in (jg.pcr(g, params, convention=convention),
                      jg.pgr(g, params, method="h2", h=3, convention=convention)):
                if int(r.status) == jg.Status.INFEASIBLE:
                    continue
                sq = jg.squeeze(g, r, params, convention=convention)
                assert int(sq.status) == jg.Status.CONVERGED, (name, convention, sq.residual)
                Pm, lam0 = ref.force_map(a, np.asarray(r.states), convention)
                lam = np.asarray(r.lam)
                assert np.linalg.norm(Pm @ sq.dz - (lam - lam0)) <= 1e-9 * np.linalg.norm(lam)
                checked += 1
        c = squeeze_controls(hand, info.qpos, sq)
        servo = c.position
        assert c.ctrl.shape == (hand.nu,) and np.all(np.isfinite(c.ctrl))
        # a servo's control moves by its actuator's share of dq (M S = I: dz itself)
        free = servo & ~hand.model.actuator_ctrllimited.astype(bool)
        base = squeeze_controls(hand, info.qpos, jg.Squeeze(**{
            **sq.__dict__, "dq": np.zeros_like(sq.dq), "tau": np.zeros_like(sq.tau)}))
        np.testing.assert_allclose((c.ctrl - base.ctrl)[free], sq.dz[free], atol=1e-9)
    assert checked >= 6
