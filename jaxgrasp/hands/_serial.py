"""Hands made of serial chains: forward kinematics and contact Jacobians in JAX.

A finger is a serial chain of revolute and prismatic joints. Joint j of a finger has a fixed
transform ``O_j`` (from the frame of the previous link, or from the palm frame for j = 1, to
the joint frame) and a motion ``M_j(q_j)`` about or along a unit axis of the joint frame; the
frame of link j is ``palm O_1 M_1 ... O_j M_j``. Link j is the segment ``seg[j]`` (two points
in its frame); a contact at fraction t of link j is ``start + t (end - start)``.

Standard Denavit-Hartenberg rows ``(alpha, a, theta, d)``, ``T_j = Rz(theta + q_j) Tz(d) Tx(a)
Rx(alpha)``, are the special case axis = z, ``O_1`` = the finger base, ``O_{j+1}`` =
``Rz(theta_j) Tz(d_j) Tx(a_j) Rx(alpha_j)``, and link j the segment from ``(0, 0, d)`` to
``(a cos theta, a sin theta, d)``: SynGrasp's contact point ``T_1 ... T_{l-1} T_l(a t)``.
A prismatic DH joint adds q_j to d_j instead.

The palm is carried by an optional wrist chain (same joint model, links not contactable);
palm contacts are points fixed in the palm frame. Joint order: ``[wrist joints, finger 1
joints, finger 2 joints, ...]``.

Every numeric field of a :class:`Finger` or :class:`Hand` is a pytree leaf, so kinematics and
everything computed from it are differentiable in the posture q, in the geometry (pass the
hand through ``jax.grad``) and in the contact position t on the link.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._cache import stored_program
from jaxgrasp._grasp import Grasp, make_grasp
from jaxgrasp._setup import require_float64
from jaxgrasp.objects import centroid, centroid_normals

REVOLUTE, PRISMATIC = "revolute", "prismatic"
_KINDS = {"r": REVOLUTE, "revolute": REVOLUTE, "p": PRISMATIC, "prismatic": PRISMATIC}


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


def transform(rotation=None, translation=None) -> jax.Array:
    """A (4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    R = jnp.eye(3) if rotation is None else jnp.asarray(rotation, jnp.float64)
    p = jnp.zeros(3) if translation is None else jnp.asarray(translation, jnp.float64)
    top = jnp.concatenate([R, p[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)


def rpy_rotation(roll, pitch, yaw) -> jax.Array:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's fixed-axis roll-pitch-yaw)."""
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _motion(kind: str, axis, q) -> jax.Array:
    """The (4, 4) joint motion: rotation by q about the unit ``axis`` or translation along it."""
    if kind == PRISMATIC:
        return transform(None, q * axis)
    K = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    R = jnp.eye(3) + jnp.sin(q) * K + (1.0 - jnp.cos(q)) * (K @ K)  # Rodrigues
    return transform(R, None)


def _kinds(kinds, n: int, name: str) -> tuple[str, ...]:
    if isinstance(kinds, str) and kinds.lower() in _KINDS:
        kinds = [kinds] * n
    elif isinstance(kinds, str):
        kinds = list(kinds)  # "RRPR"
    kinds = list(kinds)
    if len(kinds) != n:
        raise ValueError(f"{name}: expected {n} joint kinds, got {len(kinds)}")
    out = []
    for k in kinds:
        if str(k).lower() not in _KINDS:
            raise ValueError(f"{name}: joint kind must be 'revolute'/'R' or 'prismatic'/'P', "
                             f"got {k!r}")
        out.append(_KINDS[str(k).lower()])
    return tuple(out)


def _limits(lower, upper, n: int, name: str):
    lo = jnp.broadcast_to(jnp.asarray(-jnp.inf if lower is None else lower, jnp.float64), (n,))
    hi = jnp.broadcast_to(jnp.asarray(jnp.inf if upper is None else upper, jnp.float64), (n,))
    if not isinstance(lo, jax.core.Tracer) and not isinstance(hi, jax.core.Tracer):
        if np.any(np.asarray(lo) > np.asarray(hi)):
            raise ValueError(f"{name}: joint limits need lower <= upper, got {np.asarray(lo)} "
                             f"and {np.asarray(hi)}")
    return lo, hi


def _shaped(x, shape: tuple, name: str) -> jax.Array:
    arr = jnp.asarray(x, jnp.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


@dataclasses.dataclass(frozen=True)
class Finger:
    """A serial chain of revolute / prismatic joints (see the module doc for the model).

    Build one with :meth:`from_dh` or :meth:`from_axes`.

    Attributes:
      name: label.
      kinds: per joint, ``"revolute"`` or ``"prismatic"``.
      origins: (n, 4, 4) fixed transform of each joint frame in the previous link's frame
        (the first in the palm frame: the finger's base pose).
      axes: (n, 3) unit joint axes in the joint frames.
      segments: (n, 2, 3) start and end point of each link in the link's frame.
      lower, upper: (n,) joint limits (rad or length; +-inf when unlimited).
    """

    name: str
    kinds: tuple[str, ...]
    origins: jax.Array
    axes: jax.Array
    segments: jax.Array
    lower: jax.Array
    upper: jax.Array

    @property
    def n_joints(self) -> int:
        return len(self.kinds)

    @classmethod
    def from_dh(cls, dh, *, base=None, kinds="revolute", lower=None, upper=None,
                name: str = "finger") -> "Finger":
        """A finger from standard DH rows ``(alpha, a, theta, d)`` at zero joint values.

        Args:
          dh: (n, 4) rows; revolute joint j adds q_j to theta_j, prismatic joint j to d_j.
          base: (4, 4) pose of the first joint frame in the palm frame (default identity).
          kinds: one kind for all joints, a string such as ``"RRPR"``, or a sequence.
          lower, upper: joint limits, scalars or (n,).
        """
        require_float64()
        dh = jnp.asarray(dh, jnp.float64)
        if dh.ndim != 2 or dh.shape[1] != 4 or dh.shape[0] < 1:
            raise ValueError(f"dh: expected shape (n, 4) with n >= 1, got {dh.shape}")
        n = dh.shape[0]
        base = jnp.eye(4) if base is None else _shaped(base, (4, 4), "base")
        fixed = [dh_transform(*dh[j]) for j in range(n)]
        origins = jnp.stack([base] + fixed[:-1])
        a, theta, d = dh[:, 1], dh[:, 2], dh[:, 3]
        zero = jnp.zeros_like(a)
        start = jnp.stack([zero, zero, d], -1)
        end = jnp.stack([a * jnp.cos(theta), a * jnp.sin(theta), d], -1)
        lo, hi = _limits(lower, upper, n, "limits")
        return cls(name=name, kinds=_kinds(kinds, n, "kinds"), origins=origins,
                   axes=jnp.tile(jnp.array([0.0, 0.0, 1.0]), (n, 1)),
                   segments=jnp.stack([start, end], 1), lower=lo, upper=hi)

    @classmethod
    def from_axes(cls, origins, axes, tip, *, kinds="revolute", lower=None, upper=None,
                  name: str = "finger") -> "Finger":
        """A finger from joint frames and axes, URDF style.

        Args:
          origins: (n, 4, 4) pose of each joint frame in the previous link's frame (the first
            in the palm frame), or (n, 3) translations (no rotation).
          axes: (n, 3) joint axes in the joint frames (normalised here).
          tip: (3,) end of the last link in its frame. Link j runs from its joint to the next
            joint's origin, the last link from its joint to ``tip``.
          kinds, lower, upper: as in :meth:`from_dh`.
        """
        require_float64()
        origins = jnp.asarray(origins, jnp.float64)
        if origins.ndim == 2 and origins.shape[1] == 3:
            origins = jax.vmap(lambda p: transform(None, p))(origins)
        if origins.ndim != 3 or origins.shape[1:] != (4, 4) or origins.shape[0] < 1:
            raise ValueError(f"origins: expected shape (n, 4, 4) or (n, 3), got {origins.shape}")
        n = origins.shape[0]
        axes = _shaped(axes, (n, 3), "axes")
        norm = jnp.linalg.norm(axes, axis=-1, keepdims=True)
        if not isinstance(norm, jax.core.Tracer) and np.any(np.asarray(norm) < 1e-12):
            raise ValueError("axes: every joint axis must be a non-zero vector")
        tip = _shaped(tip, (3,), "tip")
        ends = jnp.concatenate([origins[1:, :3, 3], tip[None]], 0)
        lo, hi = _limits(lower, upper, n, "limits")
        return cls(name=name, kinds=_kinds(kinds, n, "kinds"), origins=origins,
                   axes=axes / norm, segments=jnp.stack([jnp.zeros_like(ends), ends], 1),
                   lower=lo, upper=hi)

    def link_frames(self, q, palm=None) -> jax.Array:
        """(n, 4, 4) world poses of the link frames at joint values q (n,), palm pose ``palm``."""
        T = jnp.eye(4) if palm is None else palm
        frames = []
        for j, kind in enumerate(self.kinds):
            T = T @ self.origins[j] @ _motion(kind, self.axes[j], q[j])
            frames.append(T)
        return jnp.stack(frames)


jax.tree_util.register_dataclass(
    Finger, data_fields=["origins", "axes", "segments", "lower", "upper"],
    meta_fields=["name", "kinds"])


def check_synergy_count(n_synergies, nmax: int) -> None:
    """A count of synergies in [0, nmax] (plain Python: nothing compiles)."""
    if int(n_synergies) != n_synergies or not 0 <= n_synergies <= nmax:
        raise ValueError(f"synergies: expected an integer in [0, {nmax}], got {n_synergies}")


@dataclasses.dataclass(frozen=True)
class Hand:
    """A hand: fingers (serial chains) on a palm carried by an optional wrist chain.

    Build one with :meth:`Hand.make`; ``hands.paradigmatic()`` and ``hands.fig1_arm()`` are
    built-in examples.

    Attributes:
      name: label.
      fingers: the fingers, in joint order.
      wrist: the chain that carries the palm (``None`` for a fixed palm).
      synergies: (nq, n_max) synergy / actuation matrix (rows of undriven joints are zero).
      q0: (nq,) default posture.
      Kq: (nq, nq) joint stiffness used when ``grasp`` is not given one.
      driven_joints: (nq,) bools, the joints a synergy may move (synergy design keeps the
        other rows of S at zero).
    """

    name: str
    fingers: tuple[Finger, ...]
    wrist: Finger | None
    synergies: jax.Array
    q0: jax.Array
    Kq: jax.Array
    driven_joints: tuple[bool, ...] = ()

    @classmethod
    def make(cls, fingers: Sequence[Finger], *, wrist: Finger | None = None, synergies=None,
             q0=None, Kq=None, driven=None, name: str = "hand") -> "Hand":
        """A checked hand.

        Args:
          fingers: the fingers (:class:`Finger`), at least one.
          wrist: optional chain carrying the palm (its joints come first in q).
          synergies: (nq, n) synergy or actuation matrix; default the identity (every joint
            actuated).
          q0: (nq,) default posture, clipped to nothing: it must lie within the joint limits.
          Kq: (nq, nq) joint stiffness, default identity.
          driven: (nq,) bools, the joints synergies may move; default the non-zero rows of
            ``synergies``.
        """
        fingers = tuple(fingers)
        if len(fingers) == 0 or not all(isinstance(f, Finger) for f in fingers):
            raise ValueError("fingers: expected a non-empty sequence of hands.Finger")
        if wrist is not None and not isinstance(wrist, Finger):
            raise ValueError("wrist: expected a hands.Finger (a chain) or None")
        nq = (wrist.n_joints if wrist is not None else 0) + sum(f.n_joints for f in fingers)
        S = jnp.eye(nq) if synergies is None else jnp.asarray(synergies, jnp.float64)
        if S.ndim != 2 or S.shape[0] != nq:
            raise ValueError(f"synergies: expected shape ({nq}, n), got {S.shape}")
        q0 = jnp.zeros(nq) if q0 is None else _shaped(q0, (nq,), "q0")
        Kq = jnp.eye(nq) if Kq is None else _shaped(Kq, (nq, nq), "Kq")
        if driven is None:
            driven = np.any(np.asarray(S) != 0, axis=1)
        driven = np.asarray(driven, bool)
        if driven.shape != (nq,):
            raise ValueError(f"driven: expected shape ({nq},), got {driven.shape}")
        hand = cls(name=name, fingers=fingers, wrist=wrist, synergies=S, q0=q0, Kq=Kq,
                   driven_joints=tuple(bool(d) for d in driven))
        if not isinstance(q0, jax.core.Tracer):
            hand.check_limits(q0, "q0")
        return hand

    # -- joints -------------------------------------------------------------------------
    @property
    def n_fingers(self) -> int:
        return len(self.fingers)

    @property
    def finger_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fingers)

    @property
    def n_wrist(self) -> int:
        """Number of wrist joints (they come first in q)."""
        return 0 if self.wrist is None else self.wrist.n_joints

    @property
    def nq(self) -> int:
        """Number of joints, the wrist included."""
        return self.n_wrist + sum(f.n_joints for f in self.fingers)

    @property
    def lower(self) -> jax.Array:
        chains = ([self.wrist] if self.wrist is not None else []) + list(self.fingers)
        return jnp.concatenate([c.lower for c in chains])

    @property
    def upper(self) -> jax.Array:
        chains = ([self.wrist] if self.wrist is not None else []) + list(self.fingers)
        return jnp.concatenate([c.upper for c in chains])

    @property
    def driven(self) -> np.ndarray:
        """(nq,) bool: the joints synergies may move (see ``driven_joints``)."""
        return np.array(self.driven_joints, bool)

    def joint_index(self, finger: int, joint: int) -> int:
        """Index in q of joint ``joint`` (1-based) of finger ``finger`` (1-based)."""
        return self.n_wrist + sum(f.n_joints for f in self.fingers[: finger - 1]) + joint - 1

    def finger_slice(self, finger: int) -> slice:
        """The slice of q holding the joints of finger ``finger`` (1-based)."""
        start = self.joint_index(finger, 1)
        return slice(start, start + self.fingers[finger - 1].n_joints)

    def within_limits(self, q) -> jax.Array:
        """Whether every joint of q (..., nq) lies within its limits."""
        q = jnp.asarray(q)
        return jnp.all((q >= self.lower) & (q <= self.upper), axis=-1)

    def clip(self, q) -> jax.Array:
        """q clipped to the joint limits."""
        return jnp.clip(jnp.asarray(q, jnp.float64), self.lower, self.upper)

    def check_limits(self, q, name: str = "q") -> None:
        """Raise a ValueError naming the first joint of a concrete q outside its limits
        (nothing is checked under a trace)."""
        if any(isinstance(x, jax.core.Tracer) for x in (q, self.lower, self.upper)):
            return
        qa, lo, hi = np.asarray(q), np.asarray(self.lower), np.asarray(self.upper)
        bad = np.flatnonzero((qa < lo) | (qa > hi))
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"{name}: joint {j} is {qa[j]:.6g}, outside its limits "
                             f"[{lo[j]:.6g}, {hi[j]:.6g}]")

    def synergy_matrix(self, n_synergies: int) -> jax.Array:
        """(nq, n_synergies): the first columns of the synergy matrix."""
        check_synergy_count(n_synergies, self.synergies.shape[1])
        return self.synergies[:, : int(n_synergies)]

    def synergies_from(self, synergies) -> jax.Array:
        """(nq, nz) synergy matrix from a count (the first columns of the hand's) or a matrix."""
        if np.ndim(synergies) == 0:
            return self.synergy_matrix(synergies)
        S = jnp.asarray(synergies, jnp.float64)
        if S.ndim != 2 or S.shape[0] != self.nq:
            raise ValueError(f"synergies: expected a count or shape ({self.nq}, nz), got "
                             f"{S.shape}")
        return S

    # -- kinematics ---------------------------------------------------------------------
    def palm_pose(self, q) -> jax.Array:
        """(4, 4) world pose of the palm frame at posture q."""
        if self.wrist is None:
            return jnp.eye(4)
        return self.wrist.link_frames(jnp.asarray(q)[: self.n_wrist])[-1]

    def link_frames(self, q) -> list[jax.Array]:
        """Per finger, the (n_joints, 4, 4) world poses of its link frames at posture q."""
        q = jnp.asarray(q)
        palm = self.palm_pose(q)
        return [f.link_frames(q[self.finger_slice(i + 1)], palm)
                for i, f in enumerate(self.fingers)]

    def joint_positions(self, q) -> list[jax.Array]:
        """Per finger, (n_joints + 1, 3) world points: each link's start, then the last end."""
        out = []
        for f, T in zip(self.fingers, self.link_frames(q)):
            starts = jnp.einsum("jab,jb->ja", T[:, :3, :3], f.segments[:, 0]) + T[:, :3, 3]
            tip = T[-1, :3, :3] @ f.segments[-1, 1] + T[-1, :3, 3]
            out.append(jnp.concatenate([starts, tip[None]], 0))
        return out

    def parse_contact(self, c):
        """Normalise a contact: ``(finger, link, t)``, ``(finger, link, point)`` or
        ``("palm", point)``; finger by 1-based index or name. Raises a ``ValueError`` naming
        ``contacts`` for anything else (the one contact parser of the hands, the design and
        ``close_on``)."""
        if isinstance(c, (tuple, list)) and len(c) == 2 and c[0] == "palm":
            return ("palm", _shaped(c[1], (3,), "contacts: a palm point"))
        if not isinstance(c, (tuple, list)) or len(c) != 3:
            raise ValueError(f"contacts: each contact is (finger, link, t), (finger, link, "
                             f"point) or ('palm', point), got {c!r}")
        f, l, t = c
        if isinstance(f, str):
            if f not in self.finger_names:
                raise ValueError(f"contacts: unknown finger {f!r}, expected one of "
                                 f"{self.finger_names}")
            f = self.finger_names.index(f) + 1
        if isinstance(f, bool) or int(f) != f or not 1 <= int(f) <= self.n_fingers:
            raise ValueError(f"contacts: finger must be an integer in 1..{self.n_fingers}, "
                             f"got {f!r}")
        nl = self.fingers[int(f) - 1].n_joints
        if isinstance(l, bool) or int(l) != l or not 1 <= int(l) <= nl:
            raise ValueError(f"contacts: link must be an integer in 1..{nl}, got {l!r}")
        if np.ndim(t) == 1:
            t = _shaped(t, (3,), "contacts: a link point")
        elif np.ndim(t) != 0:
            raise ValueError(f"contacts: t must be a scalar in [0, 1] or a (3,) point, got {t!r}")
        elif not isinstance(t, jax.core.Tracer) and not 0.0 <= float(t) <= 1.0:
            raise ValueError(f"contacts: t must lie in [0, 1], got {float(t)}")
        return int(f), int(l), t

    def contact_points(self, q, contacts: Sequence) -> jax.Array:
        """(nc, 3) world positions of the contacts at posture q."""
        q = jnp.asarray(q, jnp.float64)
        palm = self.palm_pose(q)
        frames = self.link_frames(q)
        pts = []
        for c in (self.parse_contact(c) for c in contacts):
            if c[0] == "palm":
                pts.append(palm[:3, :3] @ c[1] + palm[:3, 3])
                continue
            fi, l, t = c
            T = frames[fi - 1][l - 1]
            if np.ndim(t) == 1:
                local = t
            else:
                s = self.fingers[fi - 1].segments[l - 1]
                local = s[0] + t * (s[1] - s[0])
            pts.append(T[:3, :3] @ local + T[:3, 3])
        return jnp.stack(pts)

    def indexed_contact_points(self, q, finger, link, t) -> jax.Array:
        """(nc, 3) contact points given as arrays (traceable, for batches of grasps whose
        contacts differ): ``finger``, ``link`` (nc,) 1-based ints (clipped to valid values:
        padding may hold anything), ``t`` (nc,) fractions along the links."""
        q = jnp.asarray(q, jnp.float64)
        frames = jnp.concatenate(self.link_frames(q))
        segs = jnp.concatenate([f.segments for f in self.fingers])
        sizes = np.array([f.n_joints for f in self.fingers])
        offsets = jnp.asarray(np.concatenate([[0], np.cumsum(sizes)[:-1]]))
        fi = jnp.clip(jnp.asarray(finger, jnp.int32), 1, self.n_fingers) - 1
        li = jnp.clip(jnp.asarray(link, jnp.int32), 1, jnp.asarray(sizes)[fi]) - 1
        k = offsets[fi] + li
        T, sg = frames[k], segs[k]
        local = sg[:, 0] + jnp.asarray(t, jnp.float64)[:, None] * (sg[:, 1] - sg[:, 0])
        return jnp.einsum("cab,cb->ca", T[:, :3, :3], local) + T[:, :3, 3]

    def indexed_contact_jacobian(self, q, finger, link, t) -> jax.Array:
        """(3 nc, nq) Jacobian of :meth:`indexed_contact_points` in q."""
        jac = jax.jacfwd(lambda qq: self.indexed_contact_points(qq, finger, link, t))(
            jnp.asarray(q, jnp.float64))
        return jac.reshape(-1, self.nq)

    def contact_jacobian(self, q, contacts: Sequence) -> jax.Array:
        """(3 nc, nq) translational Jacobian of the contact points, ``jax.jacfwd`` in q."""
        jac = jax.jacfwd(lambda qq: self.contact_points(qq, contacts))(
            jnp.asarray(q, jnp.float64))
        return jac.reshape(-1, self.nq)

    def grasp(
        self,
        contacts: Sequence,
        q=None,
        synergies=3,
        *,
        obj=None,
        center=None,
        normals=None,
        contact_stiffness=1.0,
        Kq=None,
        Kz=None,
        w=None,
    ) -> Grasp:
        """Return the Grasp of the given contacts at posture q.

        Without ``obj``, SynGrasp's default object: the centre is the mean of the contact
        points and every normal points from its contact towards it. With an object
        (``jaxgrasp.objects``), its centre and its inward surface normals at the contacts.

        Args:
          contacts: ``(finger, link, t)`` (finger and link 1-based or finger by name, t in
            [0, 1] along the link), ``(finger, link, point)`` (a (3,) point in the link frame)
            or ``("palm", point)`` (a point in the palm frame).
          q: (nq,) posture; default ``hand.q0``. Must lie within the joint limits.
          synergies: number of synergies (first columns of the synergy matrix), or an
            (nq, nz) matrix.
          obj: an object of ``jaxgrasp.objects`` giving the centre and the normals.
          center, normals: override the object (or the default object).
          contact_stiffness, Kz, w: as in :func:`jaxgrasp.make_grasp`; Kq default the hand's.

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
        if not isinstance(q, jax.core.Tracer):
            self.check_limits(q)
        S = self.synergies_from(synergies)
        layout, locations = [], []
        for c in (self.parse_contact(c) for c in contacts):  # errors before any tracing
            layout.append("palm" if c[0] == "palm" else c[:2])
            x = c[-1]
            locations.append(x if isinstance(x, jax.Array) else np.asarray(x, np.float64))
        points, J = stored_program(_contact_kinematics, (self, q, tuple(locations)),
                                   layout=tuple(layout))
        if obj is not None:
            center = obj.center if center is None else center
            normals = obj.inward_normals(points) if normals is None else normals
        if normals is None:
            center, normals = centroid_normals(points, center)
        elif center is None:
            center = centroid(points)
        center = jnp.asarray(center, dtype=jnp.float64)
        return make_grasp(
            points, normals, J, S, center=center, contact_stiffness=contact_stiffness,
            Kq=self.Kq if Kq is None else Kq, Kz=Kz, w=w,
        )


jax.tree_util.register_dataclass(
    Hand, data_fields=["fingers", "wrist", "synergies", "q0", "Kq"],
    meta_fields=["name", "driven_joints"])


@functools.partial(jax.jit, static_argnames="layout")
def _contact_kinematics(hand: Hand, q, locations: tuple, layout: tuple):
    """:meth:`Hand.contact_points` and :meth:`Hand.contact_jacobian` of the contacts
    ``layout[i]`` (``"palm"`` or ``(finger, link)``) at ``locations[i]`` (t or a point), as
    one program per hand structure and layout (stored whole where the compilation cache is
    on, so that a later process does not trace it). Eager, the two are a few hundred small
    programs per new layout and a few tenths of a second per call; compiled, they are the
    same operations, so the same values to the last bit (tests/test_hand_models.py)."""
    contacts = [("palm", x) if where == "palm" else (*where, x)
                for where, x in zip(layout, locations)]
    return hand.contact_points(q, contacts), hand.contact_jacobian(q, contacts)
