"""The grasp model: contacts, normals, hand Jacobian, synergies and stiffness."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._setup import require_float64

#: the unit normal of a contact that has none of its own: padded contacts
#: (``_prepare.fill_padding``) and a contact at the centre in ``objects.centroid_normals``
#: (any unit vector would do; one for both, so that a padded contact's normal is the same
#: whichever of them filled it)
PAD_NORMAL = (0.0, 0.0, 1.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Grasp:
    """A grasp by a compliant hand with synergies (immutable pytree; every field is a leaf).

    All arrays may carry the same leading batch axes (``points: (..., nc, 3)``); the measures
    then return batched results. Build one with :func:`make_grasp`, which fills the defaults
    and checks shapes, or with ``hand.grasp(...)``.

    Attributes:
      points: (nc, 3) contact points, world frame (any length unit, used consistently).
      normals: (nc, 3) inward unit contact normals (from the contact into the object).
      center: (3,) object reference point; moments of G are taken about it.
      J: (3 nc, nq) hand Jacobian, rows = world translational velocity of each contact point.
      S: (nq, nz) synergy (actuation) matrix.
      contact_stiffness: (nc, 3) stiffness (tangential, tangential, normal) of each contact.
      Kq: (nq, nq) joint stiffness (symmetric positive definite).
      Kz: (nz, nz) synergy stiffness (symmetric positive definite).
      w: (6,) external wrench acting on the object (force, moment about ``center``); the
        contact forces balance it, ``G lam = -w``.
    """

    points: jax.Array
    normals: jax.Array
    center: jax.Array
    J: jax.Array
    S: jax.Array
    contact_stiffness: jax.Array
    Kq: jax.Array
    Kz: jax.Array
    w: jax.Array

    @property
    def nc(self) -> int:
        """Number of contacts."""
        return self.points.shape[-2]

    @property
    def nq(self) -> int:
        """Number of joints."""
        return self.J.shape[-1]

    @property
    def nz(self) -> int:
        """Number of synergies."""
        return self.S.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch axes (``()`` for a single grasp)."""
        return tuple(self.points.shape[:-2])

    def replace(self, **changes) -> "Grasp":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    def broadcast(self, n: int) -> "Grasp":
        """``n`` copies of this grasp as a batch: every field gets a leading axis of length n
        (``jnp.broadcast_to``, so each field is a new array n times its size)."""
        if isinstance(n, bool) or int(n) != n or n < 0:
            raise ValueError(f"n: expected a non-negative integer, got {n!r}")
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (int(n),) + x.shape), self)

    def grasp_matrix(self) -> jax.Array:
        """The grasp matrix G: (..., 6, 3 nc), see :func:`grasp_matrix`."""
        return grasp_matrix(self.points, self.center)

    def contact_frames(self) -> jax.Array:
        """The contact frames (..., nc, 3, 3), see :func:`contact_frames`."""
        return contact_frames(self.normals)


def _as_f64(name: str, x, shape: tuple) -> np.ndarray | jax.Array:
    if isinstance(x, jax.core.Tracer):
        arr = x
    else:
        arr = jnp.asarray(x)
    if arr.dtype == jnp.float32 or arr.dtype == jnp.float16 or arr.dtype == jnp.bfloat16:
        raise TypeError(
            f"{name}: got dtype {arr.dtype}; jaxgrasp needs float64 (the barrier coefficients "
            "reach 1e12 and float32 loses every digit of the cost)"
        )
    if not (jnp.issubdtype(arr.dtype, jnp.floating) or jnp.issubdtype(arr.dtype, jnp.integer)):
        raise TypeError(f"{name}: expected a real array, got dtype {arr.dtype}")
    arr = arr.astype(jnp.float64)
    nb = arr.ndim - len(shape)
    if nb < 0 or tuple(arr.shape[nb:]) != shape:
        want = "(..., " + ", ".join(str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
    return arr


def make_grasp(
    points,
    normals,
    J,
    S,
    *,
    center=None,
    contact_stiffness=1.0,
    Kq=None,
    Kz=None,
    w=None,
) -> Grasp:
    """Return a checked :class:`Grasp`, filling SynGrasp's defaults.

    Args:
      points: (..., nc, 3) contact points, world frame.
      normals: (..., nc, 3) inward unit normals.
      J: (..., 3 nc, nq) hand Jacobian.
      S: (..., nq, nz) synergy matrix.
      center: (..., 3) object centre; default the mean of the contact points (SynGrasp).
      contact_stiffness: scalar, (3,) = (tangential, tangential, normal), or (..., nc, 3).
      Kq: (..., nq, nq) joint stiffness; default identity.
      Kz: (..., nz, nz) synergy stiffness; default identity.
      w: (..., 6) external wrench on the object; default zero.

    Returns:
      The Grasp. Shapes are checked here (a ``ValueError`` names the argument). Values
      (finite, unit normals, stiffness >= 0, Kq and Kz symmetric positive definite; see
      :func:`jaxgrasp.validate`) are checked too when the arrays are concrete: an unbatched
      grasp that fails raises a ``ValueError``, failing members of a batch get a warning and,
      in the measures, status NONFINITE / INVALID with value NaN (the others unaffected).

    Example:
      >>> import numpy as np, jaxgrasp
      >>> jaxgrasp.setup()
      >>> g = jaxgrasp.make_grasp(np.eye(3), -np.eye(3), np.eye(9), np.ones((9, 1)))
      >>> g.nc, g.nq, g.nz
      (3, 9, 1)
    """
    require_float64()
    points = jnp.asarray(points)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., nc, 3), got {tuple(points.shape)}")
    nc = points.shape[-2]
    if nc < 1:
        raise ValueError("points: a grasp needs at least one contact")
    points = _as_f64("points", points, (nc, 3))
    batch = points.shape[:-2]
    normals = _as_f64("normals", normals, (nc, 3))
    J = jnp.asarray(J)
    if J.ndim < 2 or J.shape[-2] != 3 * nc:
        raise ValueError(
            f"J: expected shape (..., 3*nc={3 * nc}, nq) for nc={nc} contacts, "
            f"got {tuple(J.shape)}"
        )
    nq = J.shape[-1]
    J = _as_f64("J", J, (3 * nc, nq))
    S = jnp.asarray(S)
    if S.ndim < 2 or S.shape[-2] != nq:
        raise ValueError(
            f"S: expected shape (..., nq={nq}, nz) matching J's {nq} columns, got {tuple(S.shape)}"
        )
    nz = S.shape[-1]
    if nz < 1:
        raise ValueError(f"S: expected at least one synergy column (nz >= 1), got shape "
                         f"{tuple(S.shape)}")
    S = _as_f64("S", S, (nq, nz))
    if center is None:
        center = jnp.mean(points, axis=-2)
    center = _as_f64("center", center, (3,))
    ks = jnp.asarray(contact_stiffness, dtype=jnp.float64)
    if ks.ndim == 0:
        ks = jnp.full((nc, 3), ks)
    elif ks.shape == (3,):
        ks = jnp.broadcast_to(ks, (nc, 3))
    ks = _as_f64("contact_stiffness", ks, (nc, 3))
    Kq = jnp.eye(nq) if Kq is None else _as_f64("Kq", Kq, (nq, nq))
    Kz = jnp.eye(nz) if Kz is None else _as_f64("Kz", Kz, (nz, nz))
    w = jnp.zeros(6) if w is None else _as_f64("w", w, (6,))
    leaves = dict(
        points=points, normals=normals, center=center, J=J, S=S,
        contact_stiffness=ks, Kq=Kq, Kz=Kz, w=w,
    )
    core = dict(points=2, normals=2, center=1, J=2, S=2, contact_stiffness=2, Kq=2, Kz=2, w=1)
    shapes = [tuple(v.shape[: v.ndim - core[k]]) for k, v in leaves.items()]
    try:
        full = np.broadcast_shapes(batch, *shapes)
    except ValueError:
        raise ValueError(
            "batch axes of the grasp arrays do not broadcast: "
            + ", ".join(f"{k}{s}" for k, s in zip(leaves, shapes))
        ) from None
    if not any(isinstance(v, jax.core.Tracer) for v in leaves.values()):
        _check_values(leaves, full)
    leaves = {
        k: jnp.broadcast_to(v, full + tuple(v.shape[v.ndim - core[k]:])) for k, v in leaves.items()
    }
    return Grasp(**leaves)


def _check_values(leaves: dict, batch: tuple) -> None:
    """Refuse an unbatched grasp whose values make its quality undefined; warn about the
    members of a batch that fail (the measures flag them: status NONFINITE / INVALID)."""
    import warnings

    from jaxgrasp._validate import batch_reasons

    reasons = batch_reasons(leaves, batch)
    bad = np.flatnonzero(reasons.ravel() != "")
    if not bad.size:
        return
    first = reasons.ravel()[bad[0]]
    if not batch:
        raise ValueError(first)
    where = np.unravel_index(bad[:5], batch)
    idx = [tuple(int(a[i]) for a in where) for i in range(min(5, bad.size))]
    warnings.warn(f"make_grasp: {bad.size} of {reasons.size} grasps have invalid values (first "
                  f"at {idx[0]}: {first}); the measures give them status NONFINITE / INVALID "
                  f"and value NaN (grasps {idx}{' ...' if bad.size > 5 else ''})",
                  UserWarning, stacklevel=3)


def grasp_matrix(points: jax.Array, center: jax.Array) -> jax.Array:
    """Return the grasp matrix G for hard-finger contacts.

    ``G = [[I, I, ...], [r_1 x, r_2 x, ...]]`` with ``r_i = p_i - c``: column block i maps
    the world-frame force of contact i to the wrench it exerts on the object (force, moment
    about the centre); Prattichizzo & Trinkle, Springer Handbook of Robotics, ch. 28.

    Args:
      points: (..., nc, 3) contact points.
      center: (..., 3) object centre.

    Returns:
      (..., 6, 3 nc) grasp matrix.
    """
    r = points - center[..., None, :]
    nc = points.shape[-2]
    zero = jnp.zeros_like(r[..., 0])
    rx, ry, rz = r[..., 0], r[..., 1], r[..., 2]
    # skew(r) for every contact: (..., nc, 3, 3)
    skew = jnp.stack(
        [
            jnp.stack([zero, -rz, ry], -1),
            jnp.stack([rz, zero, -rx], -1),
            jnp.stack([-ry, rx, zero], -1),
        ],
        -2,
    )
    eye = jnp.broadcast_to(jnp.eye(3), skew.shape)
    blocks = jnp.concatenate([eye, skew], axis=-2)  # (..., nc, 6, 3)
    return jnp.moveaxis(blocks, -3, -2).reshape(*points.shape[:-2], 6, 3 * nc)


def contact_frames(normals: jax.Array) -> jax.Array:
    """Return a right-handed contact frame ``[n, t, o]`` (columns) for every normal.

    ``t`` is the normalised cross product of ``n`` with the world axis least aligned with it
    (the first such axis on ties), ``o = n x t``; the choice depends only on ``n``.

    Args:
      normals: (..., nc, 3) unit normals.

    Returns:
      (..., nc, 3, 3) rotation matrices whose columns are n, t, o.
    """
    n = normals
    axis = jnp.argmin(jnp.abs(n), axis=-1)
    e = jax.nn.one_hot(axis, 3, dtype=n.dtype)
    t = jnp.cross(n, e)
    tn = jnp.linalg.norm(t, axis=-1, keepdims=True)
    t = t / jnp.where(tn > 0, tn, 1.0)
    o = jnp.cross(n, t)
    return jnp.stack([n, t, o], axis=-1)


def group_by_nc(grasps) -> dict:
    """``{nc: (indices, batched Grasp)}``: unbatched grasps grouped by contact count, in the
    order each count first appears, each group one batch (one compiled program per nc;
    ``jaxgrasp.stack`` and ``contact_mask`` make one batch of all of them instead)."""
    groups: dict[int, list[int]] = {}
    for i, g in enumerate(grasps):
        groups.setdefault(g.nc, []).append(i)
    return {nc: (np.array(idx), jax.tree_util.tree_map(lambda *x: jnp.stack(x),
                                                       *[grasps[i] for i in idx]))
            for nc, idx in groups.items()}
