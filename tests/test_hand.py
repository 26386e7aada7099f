"""The paradigmatic hand reproduces SynGrasp's 15-contact reference grasp."""

import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import hands


def _grasp15(hand, ref):
    contacts = [(int(f), int(l), t) for f, l, t in ref["contact_finger_link_t"]]
    return hand.grasp(contacts)


@pytest.mark.parametrize(
    "field,key",
    [("points", "contact_points"), ("normals", "normals"), ("center", "object_center"),
     ("J", "J_45x21"), ("S", "S_21x3"), ("Kq", "Kq"), ("Kz", "Kz")],
)
def test_grasp15_fields(hand, grasp15_ref, field, key):
    g = _grasp15(hand, grasp15_ref)
    np.testing.assert_allclose(np.asarray(getattr(g, field)), np.array(grasp15_ref[key]),
                               rtol=0, atol=1e-9)


def test_grasp15_grasp_matrix(hand, grasp15_ref):
    g = _grasp15(hand, grasp15_ref)
    np.testing.assert_allclose(np.asarray(g.grasp_matrix()), np.array(grasp15_ref["G_6x45"]),
                               rtol=0, atol=1e-9)


def test_posture(hand, grasp15_ref):
    np.testing.assert_allclose(hand.q0, grasp15_ref["q_21"], atol=0)


def test_reference_contact_lists(syngrasp_values):
    for nc, contacts in syngrasp_values["contacts"].items():
        assert hands.reference_contacts(int(nc)) == [tuple(c) for c in contacts]


def test_jacobian_matches_finite_differences(hand):
    contacts = hands.reference_contacts(5)
    q = hand.q0 + 0.1
    J = np.asarray(hand.contact_jacobian(q, contacts))
    eps = 1e-6
    fd = np.zeros_like(J)
    for j in range(hand.nq):
        dq = np.zeros(hand.nq)
        dq[j] = eps
        fd[:, j] = (np.asarray(hand.contact_points(q + dq, contacts)).ravel()
                    - np.asarray(hand.contact_points(q - dq, contacts)).ravel()) / (2 * eps)
    np.testing.assert_allclose(J, fd, atol=1e-6)


def test_contact_frames_right_handed():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    R = np.asarray(jaxgrasp.contact_frames(n))
    np.testing.assert_allclose(R[:, :, 0], n, atol=1e-15)
    np.testing.assert_allclose(np.einsum("bji,bjk->bik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("bad,match", [
    ([(0, 4, 0.5)], r"^contacts: finger must be an integer in 1\.\.5, got 0$"),
    ([(6, 4, 0.5)], r"^contacts: finger must be an integer in 1\.\.5, got 6$"),
    ([(1, 5, 0.5)], r"^contacts: link must be an integer in 1\.\.4, got 5$"),
    ([(1, 4)], r"^contacts: each contact is \(finger, link, t\), .*got \(1, 4\)$"),
])
def test_bad_contacts(hand, bad, match):
    with pytest.raises(ValueError, match=match):
        hand.grasp(bad)


def test_bad_synergies(hand):
    with pytest.raises(ValueError, match=r"^synergies: expected an integer in \[0, 15\], got 16$"):
        hand.grasp(hands.reference_contacts(3), synergies=16)
