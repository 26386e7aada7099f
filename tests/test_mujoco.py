"""Real hands from MuJoCo: loading, simulated grasps, contacts, J, S, Kq, w and the measures."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import jaxgrasp as jg  # noqa: E402
from jaxgrasp import mujoco as jgm  # noqa: E402

PARAMS = jg.QualityParams(mu=1.0, fmin=0.01, fmax=10.0)
BALL = jgm.GraspObject("sphere", (0.02,), mass=0.05, pos=(-0.005, 0.045, 0.05))
PALM_UP = dict(gravity=(0.0, -9.81, 0.0), gravity_frame="palm")


@pytest.fixture(scope="module")
def ability():
    return jgm.load_hand("ability")


@pytest.fixture(scope="module")
def ability_grasp(ability):
    grasp, info = jgm.grasp_from_sim(ability, BALL, **PALM_UP)
    model, data, oid, _ = jgm.simulate_grasp(ability, BALL, **PALM_UP)
    return grasp, info, (model, data, oid)


@pytest.mark.timeout(60)
def test_load_hands(ability):
    shadow = jgm.load_hand("shadow")
    assert (shadow.nq, shadow.nu, shadow.palm) == (24, 24, "rh_palm")
    assert shadow.model.neq == 0 and "rh_ffdistal" in shadow.body_names
    assert (ability.nq, ability.nu, ability.model.neq) == (10, 6, 4)
    assert "index_q2" in ability.joint_names and "index_q2" not in ability.actuator_names
    free = jgm.load_hand("ability", coupled=False)
    assert (free.nq, free.nu, free.model.neq) == (10, 10, 0)
    svh = jgm.load_hand("schunk_svh")
    assert (svh.nq, svh.nu) == (20, 20)
    assert not svh.position_servos.any() and shadow.position_servos.all()
    # robosuite's SVH ships no armature; the preset's 1e-4 kg m^2 keeps the closing stable
    assert np.all(svh.model.dof_armature >= 1e-4) and np.all(ability.model.dof_armature == 0)
    assert np.all(jgm.load_hand("ability", armature=2e-4).model.dof_armature >= 2e-4)
    with pytest.raises(ValueError, match="armature: expected"):
        jgm.load_hand("schunk_svh", armature=-1.0)
    by_path = jgm.load_hand(shadow.path)
    assert by_path.joint_names == shadow.joint_names and by_path.palm == "rh_forearm"
    with pytest.raises(FileNotFoundError, match="neither a hand name"):
        jgm.load_hand("no_such_hand")
    with pytest.raises(ValueError, match="close: no actuator"):
        jgm.load_hand("ability", close={"index_q2": 1.0})


@pytest.mark.timeout(60)
def test_grasp_holds_and_contacts_point_into_object(ability_grasp):
    grasp, info, _ = ability_grasp
    assert info.held and info.reason == "" and info.displacement < 0.005
    assert grasp.nc == info.n_contacts >= 3 and info.n_raw_contacts >= grasp.nc
    assert "thumb_base" in info.bodies  # the palm carries the ball
    n = np.asarray(grasp.normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    depth = np.sum((np.asarray(grasp.center) - np.asarray(grasp.points)) * n, axis=1)
    np.testing.assert_allclose(depth, BALL.size[0], atol=2e-3)  # inward, about the radius
    assert np.all(info.normal_forces > 0)
    # the external wrench is the weight: force m g (world), no moment about the centre
    model = ability_grasp[2][0]
    np.testing.assert_allclose(grasp.w[:3], BALL.mass * model.opt.gravity, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(grasp.w[:3]), BALL.mass * 9.81, rtol=1e-12)
    np.testing.assert_allclose(grasp.w[3:], 0.0)


@pytest.mark.timeout(60)
def test_jacobian_matches_finite_differences(ability, ability_grasp):
    grasp, info, (model, data, oid) = ability_grasp
    mujoco.mj_forward(model, data)
    points, normals, bodies, _, _ = jgm.hand_contacts(model, data, oid)
    np.testing.assert_allclose(points, grasp.points, atol=1e-12)
    J = jgm.contact_jacobian(model, data, points, bodies, ability.dof_adr)
    np.testing.assert_allclose(J, grasp.J, atol=1e-12)
    assert J.shape == (3 * grasp.nc, ability.nq)
    # each contact is a point fixed on its hand body; move every hand joint by +-h
    local = [data.xmat[b].reshape(3, 3).T @ (p - data.xpos[b]) for p, b in zip(points, bodies)]
    d2 = mujoco.MjData(model)
    h = 1e-6
    fd = np.zeros_like(J)
    for col, name in enumerate(ability.joint_names):
        qadr = model.jnt_qposadr[model.joint(name).id]
        pos = []
        for step in (h, -h):
            d2.qpos[:] = data.qpos
            d2.qpos[qadr] += step
            mujoco.mj_kinematics(model, d2)
            pos.append(np.concatenate([d2.xpos[b] + d2.xmat[b].reshape(3, 3) @ r
                                       for r, b in zip(local, bodies)]))
        fd[:, col] = (pos[0] - pos[1]) / (2 * h)
    np.testing.assert_allclose(J, fd, atol=1e-8)
    # no dependence on the object's free joint: its dofs are not columns, and moving the
    # object does not move the hand's contact points
    free = model.jnt_dofadr[model.joint("object_free").id]
    assert not set(range(free, free + 6)) & set(ability.dof_adr)
    jacp = np.zeros((3, model.nv))
    for p, b in zip(points, bodies):
        mujoco.mj_jac(model, data, jacp, None, p, int(b))
        np.testing.assert_array_equal(jacp[:, free:free + 6], 0.0)


@pytest.mark.timeout(60)
def test_actuation_follows_the_coupling(ability, ability_grasp):
    grasp, _, (model, data, oid) = ability_grasp
    S = np.asarray(grasp.S)
    assert S.shape == (ability.nq, ability.nu) == (10, 6)
    col = {a: k for k, a in enumerate(ability.actuator_names)}
    row = {j: k for k, j in enumerate(ability.joint_names)}
    for finger in ("index", "middle", "ring", "pinky"):
        s = S[:, col[f"{finger}_q1"]]
        expect = np.zeros(10)
        expect[row[f"{finger}_q1"]] = 1.0
        expect[row[f"{finger}_q2"]] = 1.05851325  # the follower moves with its leader
        np.testing.assert_allclose(s, expect, atol=1e-9)
    np.testing.assert_allclose(S[:, col["thumb_q1"]], np.eye(10)[row["thumb_q1"]], atol=1e-12)
    C = jgm.equality_rows(model, data, ability.dof_adr)
    assert C.shape == (4, 10)
    np.testing.assert_allclose(C @ S, 0.0, atol=1e-9)  # S moves within the couplings
    # motors give no stiffness: the documented default
    np.testing.assert_allclose(grasp.Kq, jgm.DEFAULT_JOINT_STIFFNESS * np.eye(10), atol=1e-12)
    # user synergies in actuator coordinates
    syn = np.ones((6, 1))
    g1, _ = jgm.grasp_from_sim(ability, BALL, synergies=syn, **PALM_UP)
    np.testing.assert_allclose(g1.S, S @ syn, atol=1e-12)


@pytest.mark.timeout(60)
def test_tendon_and_equality_actuation_synthetic():
    xml = """<mujoco><worldbody><body><joint name='a' axis='0 1 0'/><geom size='.01'/>
      <body pos='0 0 .05'><joint name='b' axis='0 1 0'/><geom size='.01'/>
      <body pos='0 0 .05'><joint name='c' axis='0 1 0'/><geom size='.01'/>
      </body></body></body></worldbody>
      <tendon><fixed name='t'><joint joint='a' coef='0.01'/><joint joint='b' coef='0.02'/>
      </fixed></tendon>
      <equality><joint joint1='c' joint2='b' polycoef='0 0.5 0 0 0'/></equality>
      <actuator><position name='pull' tendon='t' kp='100'/><motor name='m' joint='c' gear='2'/>
      </actuator></mujoco>"""
    import pathlib
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "finger.xml"
        path.write_text(xml)
        hand = jgm.load_hand(path)
    model = hand.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    Kq = jgm.joint_stiffness(model, hand, data=data)
    m = np.array([0.01, 0.02, 0.0])
    # the servo stiffens the tendon direction; the rest gets the default
    np.testing.assert_allclose(Kq @ m, (100 * m @ m + 0) * m, rtol=1e-9)
    S = jgm.actuation_matrix(model, data, hand, Kq)
    C = jgm.equality_rows(model, data, hand.dof_adr)
    np.testing.assert_allclose(C, [[0.0, -0.5, 1.0]], atol=1e-12)
    np.testing.assert_allclose(m @ S[:, 0], 1.0, rtol=1e-9)  # unit tendon length
    np.testing.assert_allclose(C @ S, 0.0, atol=1e-12)
    # the motor on the follower c moves its leader b: dq_c = 1/gear, dq_b = 2 dq_c
    np.testing.assert_allclose(2 * S[2, 1], 1.0, rtol=1e-9)
    np.testing.assert_allclose(S[1, 1], 2 * S[2, 1], rtol=1e-9)


@pytest.mark.timeout(60)
def test_measures_of_the_simulated_grasp(ability_grasp):
    grasp, _, _ = ability_grasp
    r = jg.pcr(grasp, PARAMS)
    assert np.isfinite(float(r.value)) and float(r.value) > 0
    assert jg.Status(int(r.status)) == jg.Status.CONVERGED
    np.testing.assert_allclose(grasp.grasp_matrix() @ r.lam, -grasp.w, atol=1e-9)
    b = jg.pgr(grasp, PARAMS, method="exact")
    assert jg.Status(int(b.status)) == jg.Status.CONVERGED
    assert float(b.value) >= float(r.value) * (1 - 1e-9)


@pytest.mark.timeout(60)
def test_batch_flags_failures(ability):
    far = (0.0, 0.5, 0.5)  # nowhere near the hand: it falls
    res = jgm.grasps_from_sim(ability, BALL, [BALL.pos, far, (BALL.pos, (1.0, 0, 0, 0))],
                              **PALM_UP)
    assert len(res.info) == 3
    assert res.held.tolist() == [True, False, True]
    assert res.info[1].reason in ("dropped", "no contact") and res.grasps[1] is None
    groups = res.by_nc()
    idx = np.concatenate([i for i, _ in groups.values()])
    assert sorted(idx.tolist()) == [0, 2]
    for nc, (i, batch) in groups.items():
        assert batch.batch_shape == (len(i),) and batch.nc == nc


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_shadow_hand_power_grasp():
    shadow = jgm.load_hand("shadow")
    ball = jgm.GraspObject("sphere", (0.03,), mass=0.1, pos=(0.005, -0.045, 0.09))
    grasp, info = jgm.grasp_from_sim(shadow, ball)
    assert info.held, info
    assert grasp.nq == 24 and grasp.nc >= 4 and len(set(info.bodies)) >= 4
    S = np.asarray(grasp.S)
    np.testing.assert_allclose(np.sort(S.sum(0)), 1.0)  # one joint per position servo
    np.testing.assert_allclose(np.abs(S).sum(), 24.0)
    kp = {shadow.joint_names[np.argmax(S[:, a])]: shadow.model.actuator_gainprm[a, 0]
          for a in range(24)}
    np.testing.assert_allclose(np.diag(grasp.Kq), [kp[j] for j in shadow.joint_names])
    depth = np.sum((np.asarray(grasp.center) - np.asarray(grasp.points)) * grasp.normals, 1)
    assert np.all(depth > 0.02)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_stored_grasp_replays_to_the_simulated_grasp(ability, ability_grasp):
    grasp, info, _ = ability_grasp
    assert info.object_pose.shape == (7,) and info.qpos.shape == (ability.nq,)
    g, ri = jgm.grasps_from_qpos(ability, BALL, info.object_pose, info.qpos, **PALM_UP)
    assert ri.bodies == info.bodies and g.nc == grasp.nc
    # the same contacts at rest: the points within 0.5 mm (merging is weighted by the
    # normal forces, which are those of the state at rest), the normals within 2 degrees
    np.testing.assert_allclose(np.asarray(g.points), np.asarray(grasp.points), atol=5e-4)
    cos = np.sum(np.asarray(g.normals) * np.asarray(grasp.normals), axis=-1)
    assert np.all(cos > np.cos(np.deg2rad(2.0))), cos
    np.testing.assert_allclose(np.asarray(g.w), np.asarray(grasp.w), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.S), np.asarray(grasp.S), atol=1e-9)
    # (pos, quat) pairs and batches; a bad posture in a batch is flagged, the others go on
    g2, _ = jgm.grasps_from_qpos(ability, BALL, (info.object_pose[:3], info.object_pose[3:]),
                                 info.qpos, **PALM_UP)
    np.testing.assert_array_equal(np.asarray(g2.points), np.asarray(g.points))
    bad = np.where(np.arange(ability.nq) == 0, np.nan, info.qpos)
    res = jgm.grasps_from_qpos(ability, BALL, np.stack([info.object_pose] * 2),
                               np.stack([info.qpos, bad]), **PALM_UP)
    assert res.held.tolist() == [True, False] and "qpos" in res.info[1].reason
    np.testing.assert_array_equal(np.asarray(res.grasps[0].points), np.asarray(g.points))
    with pytest.raises(ValueError, match="qpos"):
        jgm.grasps_from_qpos(ability, BALL, info.object_pose, info.qpos[:3])
    with pytest.raises(ValueError, match="object_pose"):
        jgm.grasps_from_qpos(ability, BALL, info.object_pose[:3], info.qpos)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_hold_levels_label_by_pushing(ability, ability_grasp):
    _, info, _ = ability_grasp
    light = jgm.hold_levels(ability, BALL, info.object_pose, info.qpos, torques=False)
    assert light.force.shape == (6,) and np.all(np.isfinite(light.force))
    assert np.all((light.force == 0) | ((light.force >= 0.25) & (light.force <= 10.0)))
    assert not np.any(light.torque) and light.unstable == 0
    assert light.success == bool(np.all(light.force >= 1)) and light.torque_arm == 0.02
    # the Shadow hand's power grasp of the README: the same grip on heavier balls holds
    # fewer weights (a push in units of the weight grows with the mass) in every direction
    shadow = jgm.load_hand("shadow")
    ball = jgm.GraspObject("sphere", (0.03,), mass=0.1, pos=(0.005, -0.045, 0.09))
    _, sinfo = jgm.grasp_from_sim(shadow, ball)
    levels = [jgm.hold_levels(shadow, ball.replace(mass=m), sinfo.object_pose, sinfo.qpos)
              for m in (0.5, 2.0)]
    assert levels[0].success and not levels[1].success
    for kind in ("force", "torque"):
        a, b = getattr(levels[0], kind), getattr(levels[1], kind)
        assert np.all(b <= a) and np.sum(b) < np.sum(a), (kind, a, b)
    with pytest.raises(ValueError, match="max_level"):
        jgm.hold_levels(ability, BALL, info.object_pose, info.qpos, max_level=0.5)


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_svh_closes_stably_and_weightless_closing(ability):
    # the SVH's closing controller on its light links diverged without armature (QACC
    # warnings, joints far past their ranges); with the preset it closes on a ball and holds
    svh = jgm.load_hand("schunk_svh")
    ball = jgm.GraspObject("sphere", (0.02,), mass=0.05, pos=(-0.01, 0.048, 0.125))
    model, data, oid, info = jgm.simulate_grasp(svh, ball, **PALM_UP)
    assert info.reason in ("", "dropped"), info.reason
    ids = [model.joint(j).id for j in svh.joint_names]
    q, (lo, hi) = data.qpos[model.jnt_qposadr[ids]], model.jnt_range[ids].T
    assert np.all(q >= lo - 0.05) and np.all(q <= hi + 0.05)
    # an open palm-up hand and a cube ~2 cm above its palm: with its weight compensated
    # while the hand (not) closes, the cube starts to fall only after closing and is still
    # falling in the hold phase; with weightless_closing=False it has landed by then
    still = jgm.load_hand("ability", close={a: 0.0 for a in ability.actuator_names})
    high = jgm.GraspObject("box", (0.015,) * 3, mass=0.05, pos=(-0.005, 0.045, 0.06))
    kw = dict(close_time=0.5, settle_time=0.01, hold_time=0.2, **PALM_UP)
    floating = jgm.simulate_grasp(still, high, **kw)[3]
    landed = jgm.simulate_grasp(still, high, weightless_closing=False, **kw)[3]
    assert floating.reason == "dropped" and landed.held, (floating, landed)


def _box_stl(path, half):
    """A binary STL (MuJoCo reads no ASCII STL) of the box [-half, half]: 12 outward
    triangles."""
    h = np.asarray(half, float)
    faces = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            u, v = [a for a in range(3) if a != axis]
            quad = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[u], p[v] = sign * h[axis], a * h[u], b * h[v]
                quad.append(p)
            n = np.zeros(3)
            n[axis] = sign
            if np.dot(np.cross(quad[1] - quad[0], quad[2] - quad[0]), n) < 0:
                quad = quad[::-1]
            faces += [(n, quad[0], quad[1], quad[2]), (n, quad[0], quad[2], quad[3])]
    rec = np.zeros(len(faces), dtype=[("f", "<f4", (12,)), ("attr", "<u2")])
    rec["f"] = [np.concatenate(face) for face in faces]
    path.write_bytes(b"\0" * 80 + np.uint32(len(faces)).tobytes() + rec.tobytes())
    return str(path)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_mesh_object_is_the_box_it_describes(tmp_path):
    # an STL box (file in mm, scale 1e-3) against the primitive box of the same half-sizes:
    # the same bounding radius and inertia, a held Shadow grasp, and its stored form replays
    half = (0.02, 0.015, 0.03)
    path = _box_stl(tmp_path / "box.stl", [1000 * x for x in half])
    pose = dict(mass=0.1, pos=(0.005, -0.045, 0.09))
    mesh = jgm.GraspObject("mesh", (1e-3,), mesh=path, **pose)
    box = jgm.GraspObject("box", half, **pose)
    # (the STL stores float32 coordinates)
    assert jgm.bounding_radius(mesh) == pytest.approx(jgm.bounding_radius(box), rel=1e-6)
    shadow = jgm.load_hand("shadow")
    grasp, info = jgm.grasp_from_sim(shadow, mesh)
    assert info.held and grasp.nc >= 2, info
    inertia = []
    for obj in (mesh, box):
        model, _, oid = jgm.stored_scene(shadow, obj, info.object_pose, info.qpos)
        inertia.append(model.body_inertia[oid].copy())
    np.testing.assert_allclose(np.sort(inertia[0]), np.sort(inertia[1]), rtol=1e-6)
    g, _ = jgm.grasps_from_qpos(shadow, mesh, info.object_pose, info.qpos)
    assert g.nc == grasp.nc
    np.testing.assert_allclose(np.asarray(g.points), np.asarray(grasp.points), atol=5e-4)
    with pytest.raises(ValueError, match="mesh: a file exactly when shape is 'mesh'"):
        jgm.GraspObject("box", half, mesh=path)
    with pytest.raises(ValueError, match="mesh: a file exactly when shape is 'mesh'"):
        jgm.GraspObject("mesh", (1.0,))
    with pytest.raises(ValueError, match="mesh: expected an existing"):
        jgm.GraspObject("mesh", (1.0,), mesh=str(tmp_path / "none.stl"))
    with pytest.raises(ValueError, match="size: a mesh needs 1 positive sizes"):
        jgm.GraspObject("mesh", (1.0, 2.0), mesh=path)
