"""Grasped objects: centre and inward surface normals at the contacts.

Each object has a signed distance ``sdf(p)`` (negative inside) written in JAX; the inward
normal at a contact is ``-grad sdf`` at the contact point, i.e. the inward normal of the
nearest surface point (for a point on the surface: the surface normal; for a point slightly
inside or outside: the normal of the closest face). Normals are therefore differentiable in
the contact positions and in the object's parameters, and a contact that is not exactly on
the surface still gets the normal of the surface where it touches.

``Hand.grasp(contacts, obj=...)`` uses them; without an object the hand falls back on
SynGrasp's default (centre = mean of the contacts, normals towards it).

Example:
  >>> import jaxgrasp as jg
  >>> ball = jg.objects.Sphere(center=[0.0, 0.0, 0.0], radius=1.0)
  >>> jg.objects.inward_normals(ball, [[1.0, 0.0, 0.0]]).tolist()
  [[-1.0, 0.0, 0.0]]
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._grasp import PAD_NORMAL
from jaxgrasp._setup import require_float64


def _vec(x, n: int, name: str) -> jax.Array:
    require_float64()
    arr = jnp.asarray(x, jnp.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def _positive(x, name: str) -> jax.Array:
    require_float64()
    arr = jnp.asarray(x, jnp.float64)
    if not isinstance(arr, jax.core.Tracer) and not np.all(np.asarray(arr) > 0):
        raise ValueError(f"{name}: expected positive values, got {np.asarray(arr)}")
    return arr


def _rotation(R) -> jax.Array:
    require_float64()
    R = jnp.eye(3) if R is None else jnp.asarray(R, jnp.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation: expected shape (3, 3), got {R.shape}")
    if not isinstance(R, jax.core.Tracer):
        Rn = np.asarray(R)
        if not np.allclose(Rn.T @ Rn, np.eye(3), atol=1e-9) or np.linalg.det(Rn) < 0:
            raise ValueError("rotation: expected a rotation matrix (orthonormal, det +1)")
    return R


class _Shape:
    center: jax.Array

    def sdf(self, p) -> jax.Array:  # pragma: no cover - every shape defines it
        raise NotImplementedError

    def inward_normals(self, points) -> jax.Array:
        """(..., 3) unit inward normals at the points (..., 3)."""
        return inward_normals(self, points)

    def distance(self, points) -> jax.Array:
        """(...,) signed distance of the points to the surface (negative inside)."""
        return jnp.vectorize(self.sdf, signature="(3)->()")(jnp.asarray(points, jnp.float64))


def _register(cls, fields):
    """A pytree whose unflattening bypasses the checking ``__init__`` (JAX rebuilds pytrees
    with tracers and placeholders)."""
    def unflatten(_, leaves):
        obj = object.__new__(cls)
        for f, v in zip(fields, leaves):
            object.__setattr__(obj, f, v)
        return obj

    jax.tree_util.register_pytree_node(
        cls, lambda o: ([getattr(o, f) for f in fields], None), unflatten)


@dataclasses.dataclass(frozen=True)
class Sphere(_Shape):
    """A sphere of ``radius`` about ``center``."""

    center: jax.Array
    radius: jax.Array

    def __init__(self, center, radius):
        object.__setattr__(self, "center", _vec(center, 3, "center"))
        object.__setattr__(self, "radius", _positive(radius, "radius"))

    def sdf(self, p):
        return _safe_norm(p - self.center) - self.radius


@dataclasses.dataclass(frozen=True)
class Box(_Shape):
    """A box of ``half_extents`` (3,) about ``center``, axes the columns of ``rotation``."""

    center: jax.Array
    half_extents: jax.Array
    rotation: jax.Array

    def __init__(self, center, half_extents, rotation=None):
        object.__setattr__(self, "center", _vec(center, 3, "center"))
        object.__setattr__(self, "half_extents",
                           _positive(_vec(half_extents, 3, "half_extents"), "half_extents"))
        object.__setattr__(self, "rotation", _rotation(rotation))

    def sdf(self, p):
        d = jnp.abs(self.rotation.T @ (p - self.center)) - self.half_extents
        return _safe_norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d), 0.0)


@dataclasses.dataclass(frozen=True)
class Cylinder(_Shape):
    """A capped cylinder: ``radius``, ``half_height`` along the unit ``axis`` through ``center``."""

    center: jax.Array
    axis: jax.Array
    radius: jax.Array
    half_height: jax.Array

    def __init__(self, center, radius, half_height, axis=(0.0, 0.0, 1.0)):
        a = _vec(axis, 3, "axis")
        if not isinstance(a, jax.core.Tracer) and np.linalg.norm(np.asarray(a)) < 1e-12:
            raise ValueError("axis: expected a non-zero vector")
        object.__setattr__(self, "center", _vec(center, 3, "center"))
        object.__setattr__(self, "axis", a / jnp.linalg.norm(a))
        object.__setattr__(self, "radius", _positive(radius, "radius"))
        object.__setattr__(self, "half_height", _positive(half_height, "half_height"))

    def sdf(self, p):
        r = p - self.center
        z = jnp.dot(r, self.axis)
        radial = _safe_norm(r - z * self.axis)
        d = jnp.stack([radial - self.radius, jnp.abs(z) - self.half_height])
        return _safe_norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d), 0.0)


@dataclasses.dataclass(frozen=True)
class ConvexPolytope(_Shape):
    """A convex body ``{x : normals x <= offsets}`` (outward unit facet normals).

    ``sdf`` is ``max_i (n_i . x - b_i)``: exact inside and on the surface (the nearest facet),
    a lower bound outside; the inward normal is that of the facet that attains the maximum.
    Build one from points (their convex hull, via ``scipy.spatial.ConvexHull``) or from a
    mesh's vertices with :meth:`from_points`.
    """

    center: jax.Array
    normals: jax.Array
    offsets: jax.Array

    def __init__(self, normals, offsets, center):
        n = jnp.asarray(normals, jnp.float64)
        if n.ndim != 2 or n.shape[1] != 3 or n.shape[0] < 4:
            raise ValueError(f"normals: expected shape (m >= 4, 3), got {n.shape}")
        object.__setattr__(self, "normals", n / jnp.linalg.norm(n, axis=1, keepdims=True))
        object.__setattr__(self, "offsets", _vec(offsets, n.shape[0], "offsets"))
        object.__setattr__(self, "center", _vec(center, 3, "center"))

    @classmethod
    def from_points(cls, points, center=None) -> "ConvexPolytope":
        """The convex hull of (m, 3) points (e.g. ``trimesh_mesh.vertices``); centre default
        the centroid of the hull's vertices."""
        from scipy.spatial import ConvexHull, QhullError

        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
            raise ValueError(f"points: expected shape (m >= 4, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points: expected finite coordinates")
        try:
            hull = ConvexHull(pts)
        except QhullError as e:
            raise ValueError(f"points: no 3-D convex hull (flat or degenerate): {e}") from None
        eq = hull.equations  # n . x + c <= 0 inside
        c = pts[hull.vertices].mean(0) if center is None else center
        return cls(eq[:, :3], -eq[:, 3], c)

    @classmethod
    def from_mesh(cls, mesh, center=None) -> "ConvexPolytope":
        """The convex hull of a mesh: a ``trimesh.Trimesh`` (anything with ``vertices``) or a
        mesh file loaded with trimesh (``pip install trimesh``; the ``mujoco`` extra has it).
        A non-convex mesh is replaced by its hull."""
        if isinstance(mesh, (str, bytes)) or hasattr(mesh, "__fspath__"):
            try:
                import trimesh
            except ImportError as err:
                raise ImportError("objects.ConvexPolytope.from_mesh: loading a mesh file "
                                  "needs trimesh (pip install trimesh)") from err
            mesh = trimesh.load(mesh, force="mesh")
        if not hasattr(mesh, "vertices"):
            raise ValueError(f"mesh: expected a trimesh mesh or a file path, got {type(mesh)}")
        return cls.from_points(np.asarray(mesh.vertices), center=center)

    def sdf(self, p):
        return jnp.max(self.normals @ p - self.offsets)


for _cls, _fields in [(Sphere, ["center", "radius"]),
                      (Box, ["center", "half_extents", "rotation"]),
                      (Cylinder, ["center", "axis", "radius", "half_height"]),
                      (ConvexPolytope, ["center", "normals", "offsets"])]:
    _register(_cls, _fields)


def _safe_norm(v):
    """|v| with a zero (not NaN) gradient at v = 0."""
    s = jnp.sum(v * v)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def inward_normals(obj, points) -> jax.Array:
    """(..., 3) unit inward normals ``-grad sdf / |grad sdf|`` of ``obj`` at points (..., 3).

    Raises a ValueError (concrete points) where the normal is undefined (zero gradient: e.g.
    the centre of a sphere).
    """
    pts = jnp.asarray(points, jnp.float64)
    if pts.shape[-1:] != (3,):
        raise ValueError(f"points: expected shape (..., 3), got {pts.shape}")
    g = jnp.vectorize(jax.grad(obj.sdf), signature="(3)->(3)")(pts)
    norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
    if not isinstance(norm, jax.core.Tracer) and np.any(np.asarray(norm) < 1e-12):
        raise ValueError("points: the surface normal is undefined at some contact (e.g. the "
                         "centre of a sphere or on a cylinder's axis)")
    return -g / jnp.where(norm > 0, norm, 1.0) + 0.0  # + 0.0: no negative zeros


def centroid(points, mask=None) -> jax.Array:
    """(..., 3) the mean of the contact points (..., nc, 3), over the real ones (``mask``
    True) when a mask is given: SynGrasp's default object centre."""
    pts = jnp.asarray(points, jnp.float64)
    if mask is None:
        return jnp.mean(pts, axis=-2)
    w = jnp.asarray(mask)[..., None].astype(jnp.float64)
    return jnp.sum(pts * w, axis=-2) / jnp.maximum(jnp.sum(w, axis=-2), 1.0)


def centroid_normals(points, center=None, mask=None) -> tuple[jax.Array, jax.Array]:
    """SynGrasp's default object: ``(centre, normals)``, the centre the mean of the contact
    points (or ``center``) and each normal pointing from its contact towards it.

    The one rule for the default normals (``Hand.grasp``, the databases). Args:
      points: (..., nc, 3). center: optional (..., 3).
      mask: optional (..., nc) bools, False for padding: the mean is over the real contacts
        only. A contact at the centre itself (and padding) gets the padding normal
        ``PAD_NORMAL`` (0, 0, 1).
    """
    pts = jnp.asarray(points, jnp.float64)
    c = centroid(pts, mask) if center is None else jnp.asarray(center, jnp.float64)
    d = c[..., None, :] - pts
    norm = jnp.linalg.norm(d, axis=-1, keepdims=True)
    ok = norm > 0 if mask is None else (norm > 0) & jnp.asarray(mask)[..., None]
    return c, jnp.where(ok, d / jnp.where(ok, norm, 1.0), jnp.asarray(PAD_NORMAL))
