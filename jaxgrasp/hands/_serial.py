"""Hands made of serial DH chains: forward kinematics and contact Jacobians in JAX."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._grasp import Grasp, make_grasp


def dh_transform(alpha, a, theta, d) -> jax.Array:
    """Return the standard DH transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` as a (4, 4) array."""
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa, a * ct]),
            jnp.stack([st, ct * ca, -ct * sa, a * st]),
            jnp.stack([zero, sa, ca, d * one]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def _rot_z(angle) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class SerialHand:
    """A hand of revolute DH chains (fingers) on a palm, with an optional wrist joint.

    Joint order: ``[wrist (if any), finger 1 joints, finger 2 joints, ...]``. The wrist is
    revolute about the world z axis through the origin and moves every finger.

    Attributes:
      name: label.
      finger_names: one name per finger.
      bases: per finger, the (4, 4) pose of its first joint frame in the hand frame.
      dh: per finger, (n_joints, 4) DH rows ``(alpha, a, theta, d)`` at zero joint angle;
        joint j adds q_j to theta of row j.
      wrist: whether joint 0 is the virtual wrist.
      synergies: (n_finger_joints, n_synergies) postural synergy matrix (wrist row excluded).
      mean_posture: (n_finger_joints,) posture at which ``grasp`` evaluates by default.
    """

    name: str
    finger_names: tuple[str, ...]
    bases: tuple[np.ndarray, ...]
    dh: tuple[np.ndarray, ...]
    wrist: bool
    synergies: np.ndarray
    mean_posture: np.ndarray

    @property
    def n_fingers(self) -> int:
        return len(self.dh)

    @property
    def nq(self) -> int:
        """Number of joints, the wrist included."""
        return int(self.wrist) + sum(len(d) for d in self.dh)

    @property
    def q0(self) -> np.ndarray:
        """Default posture: wrist at 0, fingers at the mean posture."""
        return np.concatenate([np.zeros(int(self.wrist)), self.mean_posture])

    def joint_index(self, finger: int, joint: int) -> int:
        """Index in q of joint ``joint`` (1-based) of finger ``finger`` (1-based)."""
        return int(self.wrist) + sum(len(d) for d in self.dh[: finger - 1]) + joint - 1

    def synergy_matrix(self, n_synergies: int) -> np.ndarray:
        """(nq, n_synergies): the first synergies, with a zero row for the wrist."""
        nmax = self.synergies.shape[1]
        if not 0 <= n_synergies <= nmax:
            raise ValueError(f"synergies: expected an integer in [0, {nmax}], got {n_synergies}")
        S = self.synergies[:, :n_synergies]
        if self.wrist:
            S = np.vstack([np.zeros((1, n_synergies)), S])
        return S

    def _check_contact(self, c) -> tuple[int, int, float]:
        if len(c) != 3:
            raise ValueError(f"contacts: each contact is (finger, link, t), got {c!r}")
        f, l, t = c
        if int(f) != f or not 1 <= int(f) <= self.n_fingers:
            raise ValueError(f"contacts: finger must be an integer in 1..{self.n_fingers}, got {f!r}")
        nl = len(self.dh[int(f) - 1])
        if int(l) != l or not 1 <= int(l) <= nl:
            raise ValueError(f"contacts: link must be an integer in 1..{nl}, got {l!r}")
        return int(f), int(l), t

    def contact_position(self, q: jax.Array, finger: int, link: int, t) -> jax.Array:
        """Return the world position (3,) of a contact on ``link`` of ``finger`` at fraction t.

        The contact sits at the origin of ``base T_1 ... T_{l-1} T_l(a scaled by t)``
        (SynGrasp's convention), rotated by the wrist joint if there is one.
        """
        q = jnp.asarray(q)
        dh = jnp.asarray(self.dh[finger - 1])
        T = jnp.asarray(self.bases[finger - 1])
        first = self.joint_index(finger, 1)
        for j in range(link):
            alpha, a, theta, d = dh[j]
            scale = t if j == link - 1 else 1.0
            T = T @ dh_transform(alpha, a * scale, theta + q[first + j], d)
        p = T[:3, 3]
        if self.wrist:
            p = _rot_z(q[0]) @ p
        return p

    def contact_points(self, q: jax.Array, contacts: Sequence) -> jax.Array:
        """(nc, 3) world positions of the contacts ``[(finger, link, t), ...]`` at posture q."""
        checked = [self._check_contact(c) for c in contacts]
        return jnp.stack([self.contact_position(q, f, l, t) for f, l, t in checked])

    def contact_jacobian(self, q: jax.Array, contacts: Sequence) -> jax.Array:
        """(3 nc, nq) translational Jacobian of the contact points, ``jax.jacfwd`` in q."""
        jac = jax.jacfwd(lambda qq: self.contact_points(qq, contacts))(jnp.asarray(q))
        return jac.reshape(-1, self.nq)

    def grasp(
        self,
        contacts: Sequence,
        q=None,
        synergies: int = 3,
        *,
        center=None,
        normals=None,
        contact_stiffness=1.0,
        Kq=None,
        Kz=None,
        w=None,
    ) -> Grasp:
        """Return the Grasp of the given contacts at posture q.

        SynGrasp's default object: the centre is the mean of the contact points and every
        normal points from its contact towards it.

        Args:
          contacts: sequence of ``(finger, link, t)``, finger and link 1-based, t in [0, 1].
          q: (nq,) posture; default ``hand.q0``.
          synergies: number of synergies (first columns of the synergy matrix).
          center, normals: override the default object.
          contact_stiffness, Kq, Kz, w: as in :func:`jaxgrasp.make_grasp`.

        Example:
          >>> from jaxgrasp import hands
          >>> g = hands.paradigmatic().grasp([(1, 4, 0.5), (2, 4, 0.5), (3, 4, 0.5)])
          >>> g.J.shape, g.S.shape
          ((9, 21), (21, 3))
        """
        if len(contacts) == 0:
            raise ValueError("contacts: expected at least one (finger, link, t)")
        q = jnp.asarray(self.q0 if q is None else q, dtype=jnp.float64)  # may be traced
        if q.shape != (self.nq,):
            raise ValueError(f"q: expected shape ({self.nq},), got {q.shape}")
        points = self.contact_points(q, contacts)
        J = self.contact_jacobian(q, contacts)
        if center is None:
            center = jnp.mean(points, axis=0)
        center = jnp.asarray(center, dtype=jnp.float64)
        if normals is None:
            d = center[None, :] - points
            normals = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        return make_grasp(
            points, normals, J, self.synergy_matrix(synergies), center=center,
            contact_stiffness=contact_stiffness, Kq=Kq, Kz=Kz, w=w,
        )
