"""The public surface and the errors bad input gets."""

import numpy as np
import pytest

import jaxgrasp

PUBLIC = [
    "EXACT_NC_LIMIT", "Grasp", "QualityParams", "QualityResult", "SMOOTH_NC_LIMIT",
    "SmoothResult", "Squeeze", "Status", "all_configurations", "configuration_quality", "contact_frames",
    "design", "enable_compilation_cache", "grasp_matrix", "hands", "internal_force_basis",
    "make_grasp", "measures", "objects",
    "pcr", "pgr",
    "pgr_smooth", "process_shard", "quality", "setup", "squeeze", "stack", "validate",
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
    with pytest.raises(ValueError, match=r"^n: expected a non-negative integer, got -1$"):
        g.broadcast(-1)


def _args(nc=3, nq=9, nz=2):
    rng = np.random.default_rng(0)
    return rng.normal(size=(nc, 3)), np.tile([0, 0, 1.0], (nc, 1)), rng.normal(size=(3 * nc, nq)), \
        rng.normal(size=(nq, nz))


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda a: (a[0][:, :2],) + a[1:], r"^points: expected shape \(\.\.\., nc, 3\), got \(3,"
                                           r" 2\)"),
        (lambda a: (a[0], a[1][:2]) + a[2:], r"^normals: expected shape \(\.\.\., 3, 3\), got \(2,"
                                             r" 3\)"),
        (lambda a: a[:2] + (a[2][:5],) + a[3:], r"^J: expected shape \(\.\.\., 3\*nc=9, nq\) for"
                                                r" nc=3 contacts, got \(5, 9\)"),
        (lambda a: a[:3] + (a[3][:4],), r"^S: expected shape \(\.\.\., nq=9, nz\) matching J's 9"
                                        r" columns, got \(4, 2\)"),
    ],
)
def test_make_grasp_shape_errors(mutate, match):
    with pytest.raises(ValueError, match=match):
        jaxgrasp.make_grasp(*mutate(_args()))


def test_make_grasp_refuses_float32():
    p, n, J, S = _args()
    with pytest.raises(TypeError, match="^points: got dtype float32; jaxgrasp needs float64"):
        jaxgrasp.make_grasp(p.astype(np.float32), n, J, S)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(method="bogus"), r"^method: expected one of \('exact', 'h1', 'h2'\), got 'bogus'"),
        (dict(convention="matlab"), r"^convention: expected one of \('paper', 'syngrasp'\), got"
                                    r" 'matlab'"),
        (dict(method="h2", h=0), r"^h: expected an integer in \[1, nc=3\], got 0$"),
        (dict(method="h2", h=4), r"^h: expected an integer in \[1, nc=3\], got 4$"),
        (dict(eta_deg=0.0), r"^eta_deg: expected a positive angle in degrees, got 0\.0$"),
    ],
)
def test_pgr_option_errors(ref_grasps, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxgrasp.pgr(ref_grasps[3], **kwargs)


@pytest.mark.parametrize(
    "params,match",
    [
        (dict(mu=0.0), r"params\.mu: expected a friction coefficient > 0"),
        (dict(fmin=-1.0), r"params\.fmin: expected a minimum normal force >= 0"),
        (dict(fmin=5.0, fmax=5.0), r"params\.fmax: expected a maximum force > fmin"),
        (dict(k=0.0), r"params\.k: expected a barrier margin > 0"),
        # one rule for the measures and `jaxgrasp score`: non-finite values are refused, and
        # an array's first bad entry is named
        (dict(fmax=np.inf), r"^params\.fmax: expected a maximum force > fmin, got inf \(not "
                            r"a finite number\) \(fmin = 1\)$"),
        (dict(mu=np.array([0.8, 0.0, -1.0])), r"^params\.mu, index 1: expected a friction "
                                              r"coefficient > 0, got 0 \(2 of 3 bad\)$"),
    ],
)
def test_param_errors(ref_grasps, params, match):
    with pytest.raises(ValueError, match=match):
        jaxgrasp.pcr(ref_grasps[3], jaxgrasp.QualityParams(**params))


def test_exact_limit(hand):
    contacts = [(f, l, 0.5) for f in range(1, 6) for l in (1, 2, 3, 4)][:17]
    g = hand.grasp(contacts)
    with pytest.raises(ValueError, match=r"^method: exact with nc=17 contacts means 3\^17 = "
                       r"1\.29e\+08 configurations; above nc=16 pass allow_large=True"):
        jaxgrasp.pgr(g, method="exact")


def test_states_errors(ref_grasps):
    with pytest.raises(ValueError, match=r"^states: expected shape \(3,\) .*got \(2,\)$"):
        jaxgrasp.configuration_quality(ref_grasps[3], [1, 2])
    with pytest.raises(ValueError, match=r"^states: every entry must be 1 \(attached\), "
                       r"2 \(sliding\) or 3 \(detached\)"):
        jaxgrasp.configuration_quality(ref_grasps[3], [1, 2, 4])


def test_non_finite_grasp_is_flagged(ref_grasps):
    g = ref_grasps[3]
    bad = g.replace(points=g.points.at[0, 0].set(np.nan))
    r = jaxgrasp.pcr(bad)
    assert int(r.status) == jaxgrasp.Status.NONFINITE and np.isnan(float(r.value))


def test_smooth_pgr_arguments_are_checked(ref_grasps):
    g = ref_grasps[3]
    with pytest.raises(ValueError, match=r"^temperature: expected a positive value, got 0\.0$"):
        jaxgrasp.pgr_smooth(g, temperature=0.0)
    with pytest.raises(ValueError, match=r"^method: expected 'exact' or 'h2', got 'h1'$"):
        jaxgrasp.pgr_smooth(g, temperature=1.0, method="h1")
    with pytest.raises(ValueError, match=r"^h: expected an integer in \[1, nc=3\], got 4$"):
        jaxgrasp.pgr_smooth(g, temperature=1.0, method="h2", h=4)
    big = jaxgrasp.hands.paradigmatic().grasp(jaxgrasp.hands.reference_contacts(12))
    with pytest.raises(ValueError, match=r"nc=12: the smooth PGR solves all 3\^12 = 5\.31e\+05 "
                       r"configurations; above nc=10 pass allow_large=True"):
        jaxgrasp.pgr_smooth(big, temperature=1.0)


def test_all_configurations_in_permn_order():
    c = jaxgrasp.all_configurations(2)
    assert c.tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3], [3, 1], [3, 2], [3, 3]]
