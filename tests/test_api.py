"""The public surface and the errors bad input gets."""

import numpy as np
import pytest

import jaxgrasp

PUBLIC = [
    "EXACT_NC_LIMIT", "Grasp", "QualityParams", "QualityResult", "SMOOTH_NC_LIMIT",
    "SmoothResult", "Status", "all_configurations", "configuration_quality", "contact_frames",
    "design", "enable_compilation_cache", "grasp_matrix", "hands", "internal_force_basis",
    "make_grasp", "measures", "objects",
    "pcr", "pgr",
    "pgr_smooth", "process_shard", "quality", "setup", "stack", "validate",
]


def test_public_surface():
    assert sorted(jaxgrasp.__all__) == sorted(PUBLIC)
    for name in PUBLIC:
        assert hasattr(jaxgrasp, name)


def test_grasp_is_immutable(ref_grasps):
    g = ref_grasps[3]
    with pytest.raises(AttributeError):
        g.points = g.points
    g2 = g.replace(w=np.ones(6))
    assert float(g.w.sum()) == 0.0 and float(g2.w.sum()) == 6.0


def test_broadcast_batches_every_field(ref_grasps):
    g = ref_grasps[3]
    b = g.broadcast(5)
    assert b.batch_shape == (5,) and b.nc == g.nc
    for name in ("points", "normals", "J", "S", "Kq", "Kz", "w", "contact_stiffness"):
        got, one = np.asarray(getattr(b, name)), np.asarray(getattr(g, name))
        assert got.shape == (5,) + one.shape and np.array_equal(got[3], one)
    with pytest.raises(ValueError, match="n: expected"):
        g.broadcast(-1)


def _args(nc=3, nq=9, nz=2):
    rng = np.random.default_rng(0)
    return rng.normal(size=(nc, 3)), np.tile([0, 0, 1.0], (nc, 1)), rng.normal(size=(3 * nc, nq)), \
        rng.normal(size=(nq, nz))


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda a: (a[0][:, :2],) + a[1:], "points"),
        (lambda a: (a[0], a[1][:2]) + a[2:], "normals"),
        (lambda a: a[:2] + (a[2][:5],) + a[3:], "J"),
        (lambda a: a[:3] + (a[3][:4],), "S"),
    ],
)
def test_make_grasp_shape_errors(mutate, match):
    with pytest.raises(ValueError, match=match):
        jaxgrasp.make_grasp(*mutate(_args()))


def test_make_grasp_refuses_float32():
    p, n, J, S = _args()
    with pytest.raises(TypeError, match="float64"):
        jaxgrasp.make_grasp(p.astype(np.float32), n, J, S)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(method="bogus"), "method"),
        (dict(convention="matlab"), "convention"),
        (dict(method="h2", h=0), "h"),
        (dict(method="h2", h=4), "h"),
        (dict(eta_deg=0.0), "eta_deg"),
    ],
)
def test_pgr_option_errors(ref_grasps, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxgrasp.pgr(ref_grasps[3], **kwargs)


@pytest.mark.parametrize(
    "params,match",
    [
        (dict(mu=0.0), "mu"), (dict(fmin=-1.0), "fmin"), (dict(fmin=5.0, fmax=5.0), "fmax"),
        (dict(k=0.0), "k"),
    ],
)
def test_param_errors(ref_grasps, params, match):
    with pytest.raises(ValueError, match=match):
        jaxgrasp.pcr(ref_grasps[3], jaxgrasp.QualityParams(**params))


def test_exact_limit(hand):
    contacts = [(f, l, 0.5) for f in range(1, 6) for l in (1, 2, 3, 4)][:17]
    g = hand.grasp(contacts)
    with pytest.raises(ValueError, match="allow_large"):
        jaxgrasp.pgr(g, method="exact")


def test_states_errors(ref_grasps):
    with pytest.raises(ValueError, match="states"):
        jaxgrasp.configuration_quality(ref_grasps[3], [1, 2])
    with pytest.raises(ValueError, match="states"):
        jaxgrasp.configuration_quality(ref_grasps[3], [1, 2, 4])


def test_non_finite_grasp_is_flagged(ref_grasps):
    g = ref_grasps[3]
    bad = g.replace(points=g.points.at[0, 0].set(np.nan))
    r = jaxgrasp.pcr(bad)
    assert int(r.status) == jaxgrasp.Status.NONFINITE and np.isnan(float(r.value))


def test_smooth_pgr_arguments_are_checked(ref_grasps):
    g = ref_grasps[3]
    with pytest.raises(ValueError, match="temperature"):
        jaxgrasp.pgr_smooth(g, temperature=0.0)
    with pytest.raises(ValueError, match="method"):
        jaxgrasp.pgr_smooth(g, temperature=1.0, method="h1")
    with pytest.raises(ValueError, match="h:"):
        jaxgrasp.pgr_smooth(g, temperature=1.0, method="h2", h=4)
    big = jaxgrasp.hands.paradigmatic().grasp(jaxgrasp.hands.reference_contacts(12))
    with pytest.raises(ValueError, match="allow_large"):
        jaxgrasp.pgr_smooth(big, temperature=1.0)


def test_all_configurations_in_permn_order():
    c = jaxgrasp.all_configurations(2)
    assert c.tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3], [3, 1], [3, 2], [3, 3]]
