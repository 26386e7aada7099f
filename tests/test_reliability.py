"""Bad input: clear errors for a single grasp, explicit statuses inside a batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import Status, hands


@pytest.fixture(scope="module")
def parts():
    g = hands.paradigmatic().grasp(hands.reference_contacts(3))
    return {k: np.asarray(getattr(g, k)) for k in ("points", "normals", "J", "S")}


def _bad(parts, **change):
    a = dict(parts)
    kw = {k: change.pop(k) for k in list(change) if k in ("Kq", "Kz", "contact_stiffness")}
    a.update(change)
    return lambda: jaxgrasp.make_grasp(a["points"], a["normals"], a["J"], a["S"], **kw)


@pytest.mark.parametrize("change,error,match", [
    (lambda p: dict(J=p["J"][:6]), ValueError, r"J: expected shape \(\.\.\., 3\*nc=9"),
    (lambda p: dict(S=p["S"][:5]), ValueError, "S: expected shape"),
    (lambda p: dict(S=p["S"][:, :0]), ValueError, r"^S: expected at least one synergy column \(nz"
                                                  r" >= 1\)"),
    (lambda p: dict(points=p["points"] * np.nan), ValueError, "points: non-finite"),
    (lambda p: dict(normals=p["normals"] * 0), ValueError, "normals: a zero normal"),
    (lambda p: dict(normals=p["normals"] * 1.01), ValueError, "normals: expected unit vectors"),
    (lambda p: dict(contact_stiffness=-1.0), ValueError, "contact_stiffness: negative"),
    (lambda p: dict(Kq=np.triu(np.ones((21, 21))) + np.eye(21)), ValueError, "Kq: not symm"),
    (lambda p: dict(Kq=np.diag(np.r_[np.ones(20), -1.0])), ValueError, "Kq: not positive def"),
    (lambda p: dict(Kz=-np.eye(3)), ValueError, "Kz: not positive definite"),
    (lambda p: dict(points=p["points"].astype(np.float32)), TypeError, r"^points: got dtype"
        r" float32; jaxgrasp needs float64"),
])
def test_single_grasp_errors_name_the_argument(parts, change, error, match):
    with pytest.raises(error, match=match):
        _bad(parts, **change(parts))()


@pytest.mark.parametrize("params,match", [
    (dict(mu=0.0), r"params\.mu: expected a friction coefficient > 0"),
    (dict(fmin=-1.0), r"params\.fmin: expected a minimum normal force >= 0"),
    (dict(fmin=30.0), r"params\.fmax: expected a maximum force > fmin"),
    (dict(k=0.0), r"params\.k: expected a barrier margin > 0"),
])
def test_bad_parameters(parts, params, match):
    g = _bad(parts)()
    with pytest.raises(ValueError, match=match):
        jaxgrasp.pcr(g, jaxgrasp.QualityParams(**params))


def test_validate_gives_a_string_for_one_grasp_and_an_array_for_a_batch(parts):
    g = jaxgrasp.make_grasp(parts["points"], parts["normals"], parts["J"], parts["S"])
    assert jaxgrasp.validate(g) == "" and isinstance(jaxgrasp.validate(g), str)
    bad = jaxgrasp.validate(g.replace(normals=2 * g.normals))
    assert isinstance(bad, str) and bad.startswith("normals: expected unit vectors")
    two = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), g)
    reasons = jaxgrasp.validate(two)
    assert reasons.shape == (2,) and reasons.tolist() == ["", ""]


@pytest.mark.slow
def test_a_bad_grasp_in_a_batch_is_flagged_and_poisons_nothing(parts):
    n = 6
    P = np.repeat(parts["points"][None], n, 0)
    N = np.repeat(parts["normals"][None], n, 0)
    K = np.ones((n, 3, 3))
    P[5] += 3.0  # another good grasp (translated contacts)
    N[1, 0] = 0.0                         # zero normal
    P[2, 1, 0] = np.nan                   # NaN point
    N[3, 2] *= 2.0                        # non-unit normal
    K[4, 1, 2] = -1.0                     # negative stiffness
    with pytest.warns(UserWarning, match="4 of 6 grasps have invalid values"):
        batch = jaxgrasp.make_grasp(P, N, parts["J"], parts["S"], contact_stiffness=K)
    reasons = jaxgrasp.validate(batch)
    assert reasons[0] == reasons[5] == "" and all(reasons[1:5])
    good = dict(points=P.copy(), normals=N.copy())
    for i in (1, 2, 3, 4):
        good["points"][i], good["normals"][i] = P[0], N[0]
    clean = jaxgrasp.make_grasp(good["points"], good["normals"], parts["J"], parts["S"],
                                contact_stiffness=np.where(K < 0, 1.0, K))
    for fn in (jaxgrasp.pcr, lambda g: jaxgrasp.pgr(g, method="exact")):
        r, ref = fn(batch), fn(clean)
        assert np.asarray(r.status).tolist() == [0, Status.INVALID, Status.NONFINITE,
                                                 Status.INVALID, Status.INVALID, 0]
        assert np.all(np.isnan(np.asarray(r.value)[1:5]))
        for i in (0, 5):  # same program, same lanes: the same bits
            assert np.asarray(r.value)[i] == np.asarray(ref.value)[i]
            np.testing.assert_array_equal(np.asarray(r.lam)[i], np.asarray(ref.lam)[i])
        alone = fn(jax.tree_util.tree_map(lambda x: x[0], clean))
        # alone: another program, to the accuracy of the Newton criterion (rtol 1e-12)
        np.testing.assert_allclose(np.asarray(r.value)[0], alone.value, rtol=1e-10)


def test_invalid_values_set_by_replace_are_flagged_not_used(parts):
    g = _bad(parts)()
    r = jaxgrasp.pcr(g.replace(normals=2 * g.normals))
    assert int(r.status) == Status.INVALID and np.isnan(float(r.value))
    r = jaxgrasp.pcr(g.replace(Kq=jnp.diag(jnp.r_[jnp.ones(20), -1.0])))
    assert int(r.status) == Status.INVALID
