"""Generic hands (DH / axis chains, prismatic joints, wrist and palm), objects, the Fig. 1 arm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp import hands, objects
from jaxgrasp.hands import Finger, Hand


def _planar_2r(L1=3.0, L2=2.0):
    return Finger.from_axes([[0.0, 0.0, 0.0], [L1, 0.0, 0.0]], [[0, 0, 1], [0, 0, 1]],
                            [L2, 0.0, 0.0], name="2r")


def test_axis_chain_matches_closed_form_kinematics():
    L1, L2 = 3.0, 2.0
    hand = Hand.make([_planar_2r(L1, L2)])
    q = np.array([0.3, -0.7])
    t = 0.4
    p = np.asarray(hand.contact_points(q, [(1, 2, t), (1, 1, 1.0)]))
    expect2 = [L1 * np.cos(q[0]) + t * L2 * np.cos(q.sum()),
               L1 * np.sin(q[0]) + t * L2 * np.sin(q.sum()), 0.0]
    np.testing.assert_allclose(p[0], expect2, atol=1e-13)
    np.testing.assert_allclose(p[1], [L1 * np.cos(q[0]), L1 * np.sin(q[0]), 0.0], atol=1e-13)
    J = np.asarray(hand.contact_jacobian(q, [(1, 2, t)]))
    s1, c1, s12, c12 = np.sin(q[0]), np.cos(q[0]), np.sin(q.sum()), np.cos(q.sum())
    np.testing.assert_allclose(J, [[-L1 * s1 - t * L2 * s12, -t * L2 * s12],
                                   [L1 * c1 + t * L2 * c12, t * L2 * c12], [0, 0]], atol=1e-13)


def test_dh_and_axis_forms_of_the_same_chain_agree():
    rng = np.random.default_rng(1)
    dh = np.column_stack([rng.uniform(-1.5, 1.5, 4), rng.uniform(5, 30, 4),
                          rng.uniform(-1, 1, 4), np.zeros(4)])
    base = np.asarray(hands.transform(hands.rpy_rotation(0.1, 0.2, 0.3), [1.0, 2.0, 3.0]))
    a = Finger.from_dh(dh, base=base)
    fixed = [np.asarray(hands.dh_transform(*row)) for row in dh]
    b = Finger.from_axes(np.stack([base] + fixed[:-1]), np.tile([0, 0, 1.0], (4, 1)),
                         fixed[-1][:3, 3])
    q = rng.uniform(-1, 1, 4)
    ha, hb = Hand.make([a]), Hand.make([b])
    contacts = [(1, link, 1.0) for link in (1, 2, 3, 4)]  # link ends coincide (d = 0)
    np.testing.assert_allclose(ha.contact_points(q, contacts), hb.contact_points(q, contacts),
                               atol=1e-12)
    np.testing.assert_allclose(ha.contact_jacobian(q, contacts),
                               hb.contact_jacobian(q, contacts), atol=1e-12)


def test_paradigmatic_contact_convention_with_nonzero_d():
    # SynGrasp's contact on a DH link: origin of Rz(theta + q) Tz(d) Tx(t a) Rx(alpha)
    row = np.array([0.4, 10.0, 0.3, 5.0])
    hand = Hand.make([Finger.from_dh(row[None])])
    q, t = 0.2, 0.3
    T = np.asarray(hands.dh_transform(row[0], t * row[1], row[2] + q, row[3]))
    np.testing.assert_allclose(hand.contact_points(jnp.array([q]), [(1, 1, t)])[0], T[:3, 3],
                               atol=1e-13)


def _mixed_hand():
    wrist = Finger.from_axes([[0.0, 0.0, 0.0], [0.0, 0.0, 5.0]], [[0, 0, 1], [1, 0, 0]],
                             [0.0, 0.0, 0.0], name="wrist")
    f1 = Finger.from_axes([[10.0, 0, 0], [0, 0, 0], [0, 8.0, 0]], [[0, 1, 0], [1, 1, 0],
                          [0, 0, 1]], [6.0, 0.0, 1.0], kinds="RPR", lower=-2.0, upper=2.0,
                          name="one")
    f2 = Finger.from_dh([[np.pi / 2, 0.0, 0.0, 0.0], [0.0, 20.0, 0.0, 0.0]],
                        base=hands.transform(None, [-10.0, 0.0, 0.0]), kinds="RP", name="two")
    return Hand.make([f1, f2], wrist=wrist, q0=np.full(7, 0.1))


def test_mixed_chain_jacobian_matches_finite_differences():
    hand = _mixed_hand()
    assert hand.nq == 7 and hand.n_wrist == 2 and hand.finger_names == ("one", "two")
    contacts = [(1, 3, 0.7), ("one", 2, [1.0, 2.0, 0.5]), (2, 2, 0.4), ("palm", [3.0, 1.0, 0.0])]
    q = np.array([0.2, -0.3, 0.5, 1.5, -0.4, 0.9, 3.0])
    J = np.asarray(hand.contact_jacobian(q, contacts))
    eps = 1e-6
    fd = np.stack([(np.asarray(hand.contact_points(q + eps * e, contacts)).ravel()
                    - np.asarray(hand.contact_points(q - eps * e, contacts)).ravel()) / (2 * eps)
                   for e in np.eye(7)], 1)
    np.testing.assert_allclose(J, fd, atol=1e-7)
    # the palm contact moves with the wrist joints only; a prismatic column is its axis
    assert np.all(J[9:12, 2:] == 0) and np.any(J[9:12, :2] != 0)
    axis_world = np.asarray(hand.link_frames(q)[0][1][:3, :3] @ (np.array([1, 1, 0]) / np.sqrt(2)))
    np.testing.assert_allclose(J[3:6, 3], axis_world, atol=1e-12)


def test_grasp_kinematics_equal_the_eager_chain():
    """hand.grasp computes its points and J in one compiled program: to the last bit the
    eager contact_points / contact_jacobian, for link, link-point and palm contacts, a wrist
    and prismatic joints, and on the paradigmatic hand's 15 reference contacts."""
    mixed = _mixed_hand()
    q = np.array([0.2, -0.3, 0.5, 1.5, -0.4, 0.9, 3.0])
    par = hands.paradigmatic()
    cases = [(mixed, [(1, 3, 0.7), ("one", 2, [1.0, 2.0, 0.5]), (2, 2, 1),
                      ("palm", [3.0, 1.0, 0.0])], q),
             (par, hands.reference_contacts(15), par.q0)]
    for hand, contacts, qq in cases:
        g = hand.grasp(contacts, qq, synergies=1)
        assert np.array_equal(g.points, hand.contact_points(qq, contacts))
        assert np.array_equal(g.J, hand.contact_jacobian(qq, contacts))


def test_joint_limits_are_checked_and_named():
    hand = _mixed_hand()
    q = np.array(hand.q0)
    q[3] = 2.5
    assert not bool(hand.within_limits(q))
    assert bool(hand.within_limits(hand.clip(q)))
    with pytest.raises(ValueError, match=r"^q: joint 3 is 2\.5, outside its limits \[-2, 2\]$"):
        hand.grasp([(1, 3, 0.5), (2, 2, 0.5)], q=q)
    with pytest.raises(ValueError, match=r"^q0: joint 0 is 4, outside its limits \[-inf, 1\]$"):
        Hand.make([Finger.from_axes([[0, 0, 0.0]], [[0, 0, 1]], [1, 0, 0], upper=1.0)], q0=[4.0])


@pytest.mark.parametrize("bad,match", [
    ([(1, 1, 1.5)], r"^contacts: t must lie in \[0, 1\], got 1\.5$"),
    ([("three", 1, 0.5)], r"^contacts: unknown finger 'three', expected one of \('one', 'two'\)$"),
    ([(1, 4, 0.5)], r"^contacts: link must be an integer in 1\.\.3, got 4$"),
    ([("palm",)], r"^contacts: each contact is \(finger, link, t\), .*got \('palm',\)$"),
    ([(1, 1, [1.0, 2.0])], r"^contacts: a link point: expected shape \(3,\), got \(2,\)$"),
])
def test_bad_contacts(bad, match):
    with pytest.raises(ValueError, match=match):
        _mixed_hand().grasp(bad)


def test_bad_chain_arguments():
    with pytest.raises(ValueError, match=r"^dh: expected shape \(n, 4\) with n >= 1, got \(3,"
                                         r" 3\)$"):
        Finger.from_dh(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"^kinds: joint kind must be 'revolute'/'R' or"
                                         r" 'prismatic'/'P', got 'X'$"):
        Finger.from_dh(np.zeros((2, 4)), kinds="RX")
    with pytest.raises(ValueError, match=r"^axes: every joint axis must be a non-zero vector"):
        Finger.from_axes([[0, 0, 0.0]], [[0, 0, 0.0]], [1, 0, 0])
    with pytest.raises(ValueError, match=r"^limits: joint limits need lower <= upper"):
        Finger.from_dh(np.zeros((1, 4)), lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match=r"^synergies: expected shape \(2, n\), got \(3, 1\)$"):
        Hand.make([_planar_2r()], synergies=np.ones((3, 1)))


def test_objects_inward_normals():
    s = objects.Sphere([1.0, 2.0, 3.0], 2.0)
    d = np.array([[1.0, 2.0, 2.0], [0.0, -3.0, 4.0]]) / np.array([[3.0], [5.0]])
    pts = np.array([1.0, 2.0, 3.0]) + 2.0 * d
    np.testing.assert_allclose(s.inward_normals(pts), -d, atol=1e-15)
    np.testing.assert_allclose(s.distance(pts), 0.0, atol=1e-14)
    R = np.asarray(hands.rpy_rotation(0.3, -0.2, 0.5))
    box = objects.Box([0.0, 1.0, 0.0], [1.0, 2.0, 3.0], rotation=R)
    local = np.array([[1.0, 0.3, -1.0], [-0.2, -2.0, 1.0], [0.5, 0.5, 3.0], [0.9, 0.1, 0.0]])
    n_local = np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1], [-1, 0, 0.0]])
    world = local @ R.T + [0.0, 1.0, 0.0]
    np.testing.assert_allclose(box.inward_normals(world), n_local @ R.T, atol=1e-12)
    cyl = objects.Cylinder([0.0, 0.0, 0.0], 1.0, 2.0, axis=[0.0, 1.0, 0.0])
    np.testing.assert_allclose(cyl.inward_normals([[0.6, 0.5, 0.8], [0.1, 2.0, 0.2]]),
                               [[-0.6, 0.0, -0.8], [0.0, -1.0, 0.0]], atol=1e-12)
    cube = objects.ConvexPolytope.from_points(
        np.array(np.meshgrid([-1, 1], [-2, 2], [-3, 3])).reshape(3, -1).T)
    for p in local:
        p_axis = p @ np.eye(3)
        np.testing.assert_allclose(cube.inward_normals(p_axis), objects.Box(
            [0, 0, 0.0], [1.0, 2.0, 3.0]).inward_normals(p_axis), atol=1e-12)
    with pytest.raises(ValueError, match=r"^points: the surface normal is undefined at some"
                                         r" contact"):
        s.inward_normals([[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match=r"^radius: expected positive values, got -1\.0$"):
        objects.Sphere([0, 0, 0.0], -1.0)
    with pytest.raises(ValueError, match=r"^points: no 3-D convex hull \(flat or degenerate\)"):
        objects.ConvexPolytope.from_points(np.c_[np.random.default_rng(0).normal(size=(9, 2)),
                                                 np.zeros(9)])


def test_hand_grasp_takes_the_object_normals_and_centre():
    hand = hands.fig1_arm()
    obj = hands.fig1_object()
    g = hand.grasp([(1, 1, 0.5), (1, 3, 0.5)], obj=obj)
    np.testing.assert_allclose(g.center, obj.center)
    np.testing.assert_allclose(g.normals, obj.inward_normals(g.points), atol=0)
    g0 = hand.grasp([(1, 1, 0.5), (1, 3, 0.5)])  # SynGrasp default: towards the centroid
    c, n = objects.centroid_normals(g0.points)
    np.testing.assert_allclose(g0.normals, n, atol=1e-15)


def test_fig1_arm_geometry():
    g = hands.fig1_grasp(1)
    obj = hands.fig1_object()
    np.testing.assert_allclose(obj.distance(g.points), 0.0, atol=1e-12)  # links tangent
    dirs = np.diff(np.vstack(hands.fig1_arm().joint_positions(hands.fig1_arm().q0)), axis=0)
    np.testing.assert_allclose(np.sum(dirs * np.asarray(g.normals), 1), 0.0, atol=1e-12)
    np.testing.assert_allclose(g.S, [[1.0], [1.0], [1.0], [1.0]])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_fig1_arm_robustness_shape():
    """The paper's Fig. 2(a, b) findings on our arm: PGR >= PCR, PGR non-decreasing in the
    synergies and mu, and with two synergies PGR finds a stable grasp while PCR ~ 0."""
    from jaxgrasp.hands._arm import TENDONS

    mus = np.array([0.5, 0.8, 1.5])
    grasps = []
    for n in (1, 2, 3, 4):  # S padded with zero columns: one compiled program for all n
        S = np.zeros((4, 4))
        S[:, :n] = TENDONS[:, :n]
        grasps += [hands.fig1_grasp(S)] * len(mus)
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *grasps)
    p = jg.QualityParams(mu=np.tile(mus, 4)[:, None])
    a, b = jg.pcr(batch, p), jg.pgr(batch, p)
    assert np.all(np.asarray(a.status) == 0) and np.all(np.asarray(b.status) == 0)
    out = {n: (np.asarray(a.value[3 * i:3 * i + 3]), np.asarray(b.value[3 * i:3 * i + 3]))
           for i, n in enumerate((1, 2, 3, 4))}
    for n, (pcr, pgr) in out.items():
        assert np.all(pgr >= pcr * (1 - 1e-9)), n
        assert np.all(np.diff(pgr) >= -1e-9 * pgr[1:]), n  # in mu
    for n in (2, 3, 4):
        assert np.all(out[n][1] >= out[n - 1][1] * (1 - 1e-9))  # in the synergies
    pcr2, pgr2 = out[2]
    assert np.all(pcr2 < 1e-9) and pgr2[1] > 1.0 and pgr2[2] > 1.0
    assert np.all(out[3][0][1:] > 1.0)  # three tendons: the all-attached grasp is stable


@pytest.mark.slow
def test_gradient_in_the_geometry_of_the_hand():
    """d PCR / d (link length) through Finger.from_dh, against central differences."""
    from jaxgrasp.hands._arm import Q_GRASP, TENDONS

    def quality(L):
        dh = jnp.stack([jnp.zeros(4), L, jnp.zeros(4), jnp.zeros(4)], 1)
        hand = Hand.make([Finger.from_dh(dh)], synergies=TENDONS, q0=Q_GRASP)
        g = hand.grasp(hands._arm.CONTACTS, synergies=3, obj=hands.fig1_object())
        return jg.pcr(g).value

    L = jnp.array([40.0, 40.0, 40.0, 40.0])
    grad = np.asarray(jax.grad(quality)(L))
    h = 1e-3
    fd = np.array([(quality(L + h * e) - quality(L - h * e)) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * abs(float(quality(L))))
    assert np.all(np.isfinite(grad)) and np.any(np.abs(grad) > 1e-6)
    # the hand is a pytree: gradients with respect to its fields
    g_hand = jax.grad(lambda hd: jg.pcr(hd.grasp(hands._arm.CONTACTS, synergies=3,
                                                 obj=hands.fig1_object())).value)(
        hands.fig1_arm())
    assert isinstance(g_hand, Hand) and np.all(np.isfinite(g_hand.fingers[0].segments))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_fig1_arm_notebook_runs(run_small_notebook):
    ns = run_small_notebook("fig1_arm.ipynb")
    assert ns["checks"] and all(ns["checks"].values()), ns["checks"]


def test_close_on_puts_the_contacts_on_the_surface():
    arm, ball = hands.fig1_arm(), hands.fig1_object()
    contacts = [(1, link, 0.5) for link in (1, 2, 3, 4)]
    c = hands.close_on(arm, ball, contacts, q_start=np.radians([0.0, 70.0, 70.0, 70.0]))
    assert c.converged and c.steps < 30
    np.testing.assert_allclose(c.q, arm.q0, atol=1e-8)  # the tangent posture of the model
    np.testing.assert_allclose(ball.distance(arm.grasp(contacts, q=c.q).points), 0.0, atol=1e-9)
    # one tendon cannot place 4 contacts: a least-squares posture, reported as not converged
    c1 = hands.close_on(arm, ball, contacts, q_start=np.radians([0.0, 50.0, 50.0, 50.0]),
                        synergies=1)
    assert not c1.converged and c1.z.shape == (1,)
    np.testing.assert_allclose(c1.q, np.radians([0.0, 50.0, 50.0, 50.0]) + float(c1.z[0]),
                               atol=1e-12)
    with pytest.raises(ValueError, match=r"^q_start: joint 0 is 4, outside its limits"):
        hands.close_on(arm, ball, contacts, q_start=np.full(4, 4.0))


def test_convex_object_from_a_mesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.box(extents=[2.0, 4.0, 6.0])
    path = tmp_path / "box.stl"
    mesh.export(path)
    box = objects.Box([0, 0, 0.0], [1.0, 2.0, 3.0])
    pts = np.array([[1.0, 0.3, -1.0], [-0.2, -2.0, 1.0], [0.5, 0.5, 3.0]])
    for poly in (objects.ConvexPolytope.from_mesh(mesh), objects.ConvexPolytope.from_mesh(path)):
        np.testing.assert_allclose(poly.inward_normals(pts), box.inward_normals(pts), atol=1e-12)
        np.testing.assert_allclose(poly.distance(pts), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match=r"^mesh: expected a trimesh mesh or a file path, got"
                                         r" <class 'int'>$"):
        objects.ConvexPolytope.from_mesh(42)
