"""Classical grasp quality measures, beside PCR and PGR.

Batched over the grasp's leading axes and jit-compiled, except the Ferrari-Canny epsilon,
computed one grasp at a time on the host (L1: a convex hull, qhull through
``scipy.spatial.ConvexHull``; L-infinity: an enumeration of facet normals in NumPy). G is the
grasp matrix of :func:`jaxgrasp.grasp_matrix` (rows force, then moment
about the grasp's ``center``, in the grasp's own units: with lengths in mm the moment rows
are in N mm, so the G-based measures mix units exactly as SynGrasp's do).

* :func:`sigma_min_G`: smallest singular value of G, the distance of G from losing rank
  (Pozzi et al. 2017, Sec. IV-C and Fig. 7; SynGrasp ``SGminSVG``).
* :func:`isotropy_index`: ``sigma_min(G) / sigma_max(G)`` in [0, 1] (SynGrasp
  ``SGgraspIsotropyIndex``).
* :func:`wrench_ellipsoid_volume`: volume of the ellipsoid ``{G f : |f| <= 1}`` of the
  wrenches that unit-norm contact forces produce, ``pi^3 / 6 * prod sigma_i(G)`` (the
  6-ball volume times the product of the six singular values; SynGrasp's "volume of the
  ellipsoid in the wrench space" up to that constant).
* :func:`synergy_manipulability`: singular values of ``(G^T)^+ J S``, the object twist per
  unit synergy velocity with rigid contacts (the kinematic manipulability ellipsoid of the
  hand actuated through its synergies; SynGrasp ``SGmanipulabilityEllipsoid`` without its
  compliance terms).
* :func:`force_manipulability`: singular values of ``G (S^T J^T)^+``, the object wrench per
  unit synergy force, the contact forces being the least-norm ones that the synergy forces
  balance (``sigma_z = S^T J^T lam``); the dual of the kinematic map.
* :func:`ferrari_canny`: the Ferrari-Canny epsilon (Ferrari & Canny, ICRA 1992), the radius
  of the largest wrench ball around the origin inside the hull of the wrenches that the
  contacts can apply with unit normal force (L1: total normal force <= 1; L-infinity: each
  normal force <= 1), friction cones linearised by ``n_edges`` edges.

A ``contact_mask`` (False for padded contacts, as in :func:`jaxgrasp.pcr`) removes contacts
from every measure.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._batching import blocked_vmap
from jaxgrasp._grasp import Grasp, contact_frames, grasp_matrix
from jaxgrasp._checks import check_mask
from jaxgrasp._linf import linf_epsilon, n_candidates, spans_wrench_space

__all__ = [
    "ferrari_canny",
    "force_manipulability",
    "isotropy_index",
    "sigma_min_G",
    "singular_values_G",
    "synergy_manipulability",
    "wrench_ellipsoid_volume",
]

#: most candidate facet normals of an L-infinity :func:`ferrari_canny` (above it:
#: ``ValueError``): ``jaxgrasp._linf.n_candidates(nc, n_edges)``, about
#: ``C(nc, 5) (2 n_edges)^5``; ~0.1 s per million
LINF_MAX_CANDIDATES = 200_000_000


def _check(grasp, contact_mask):
    if not isinstance(grasp, Grasp):
        raise TypeError(f"grasp: expected a jaxgrasp.Grasp, got {type(grasp).__name__}")
    batch = grasp.batch_shape
    if contact_mask is None:
        return jnp.ones(batch + (grasp.nc,), bool)
    return check_mask(contact_mask, batch, grasp.nc)


def _masked_G(points, center, mask):
    G = grasp_matrix(points, center)
    return G * jnp.repeat(mask, 3)[None, :]


def _svals(A):
    return jnp.linalg.svd(A, compute_uv=False)


def _batched(fn, grasp, mask, fields):
    """``fn(*fields, mask)`` over the flattened batch (blocks of 64), reshaped back."""
    batch = grasp.batch_shape
    n = math.prod(batch)
    xs = tuple(getattr(grasp, f).reshape((n,) + getattr(grasp, f).shape[len(batch):])
               for f in fields) + (mask.reshape(n, grasp.nc),)
    out = _run(fn, xs)
    return out.reshape(batch + out.shape[1:])


@functools.partial(jax.jit, static_argnums=0)
def _run(fn, xs):
    return blocked_vmap(lambda x: fn(*x), xs)


def _sv_G(points, center, mask):
    return _svals(_masked_G(points, center, mask))


def singular_values_G(grasp: Grasp, *, contact_mask=None) -> jax.Array:
    """The six singular values of G, largest first: (..., 6)."""
    mask = _check(grasp, contact_mask)
    return _batched(_sv_G, grasp, mask, ("points", "center"))


def sigma_min_G(grasp: Grasp, *, contact_mask=None) -> jax.Array:
    """Smallest singular value of the grasp matrix (Pozzi et al. 2017, Fig. 7): (...)."""
    return singular_values_G(grasp, contact_mask=contact_mask)[..., -1]


def isotropy_index(grasp: Grasp, *, contact_mask=None) -> jax.Array:
    """``sigma_min(G) / sigma_max(G)``: 1 for an isotropic grasp, 0 when G loses rank."""
    s = singular_values_G(grasp, contact_mask=contact_mask)
    return s[..., -1] / jnp.where(s[..., 0] > 0, s[..., 0], 1.0)


def wrench_ellipsoid_volume(grasp: Grasp, *, contact_mask=None) -> jax.Array:
    """Volume of ``{G f : |f| <= 1}``: ``pi^3 / 6 * prod_i sigma_i(G)`` (0 if rank < 6)."""
    s = singular_values_G(grasp, contact_mask=contact_mask)
    return jnp.pi**3 / 6.0 * jnp.prod(s, axis=-1)


def _pinv(A, rtol):
    """Pseudo-inverse with a relative singular value cut ``rtol``."""
    u, s, vt = jnp.linalg.svd(A, full_matrices=False)
    keep = s > rtol * s[0]
    inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    return (vt.T * inv) @ u.T


def _sv_kin(points, center, J, S, mask):
    G = _masked_G(points, center, mask)
    Jm = J * jnp.repeat(mask, 3)[:, None]
    return _svals(_pinv(G.T, 1e-12) @ Jm @ S)


def _sv_force(points, center, J, S, mask):
    G = _masked_G(points, center, mask)
    Jm = J * jnp.repeat(mask, 3)[:, None]
    return _svals(G @ _pinv(S.T @ Jm.T, 1e-12))


def synergy_manipulability(grasp: Grasp, *, contact_mask=None) -> jax.Array:
    """Singular values of ``(G^T)^+ J S`` (object twist per synergy velocity): (..., min(6, nz)).

    With lengths in mm and angles in rad, the translational part is in mm per unit synergy
    and the rotational part in rad per unit synergy; the ellipsoid's volume is the product.
    """
    mask = _check(grasp, contact_mask)
    return _batched(_sv_kin, grasp, mask, ("points", "center", "J", "S"))


def force_manipulability(grasp: Grasp, *, contact_mask=None) -> jax.Array:
    """Singular values of ``G (S^T J^T)^+`` (object wrench per synergy force): (..., min(6, nz))."""
    mask = _check(grasp, contact_mask)
    return _batched(_sv_force, grasp, mask, ("points", "center", "J", "S"))


def primitive_wrenches(grasp: Grasp, mu=0.8, n_edges: int = 8, torque_scale=None,
                       contact_mask=None):
    """The wrenches of the linearised friction-cone edges, unit normal force: (..., nc, m, 6).

    Edge j of contact i is ``f_ij = n_i + mu (cos(2 pi j / m) t_i + sin(2 pi j / m) o_i)``
    (contact frame of :func:`jaxgrasp.contact_frames`) and its wrench ``[f_ij; s r_i x f_ij]``
    with ``r_i = p_i - c`` and ``s = torque_scale`` (default ``1 / max_i |r_i|``, which makes
    the measure independent of the length unit; padded contacts of ``contact_mask`` do not
    count in it).
    """
    mask = _check(grasp, contact_mask)
    frames = contact_frames(grasp.normals)  # (..., nc, 3, 3) columns n, t, o
    a = 2.0 * jnp.pi * jnp.arange(n_edges) / n_edges
    mu = jnp.asarray(mu, grasp.points.dtype)[..., None, None, None]
    f = (frames[..., None, :, 0] + mu * (jnp.cos(a)[:, None] * frames[..., None, :, 1]
                                         + jnp.sin(a)[:, None] * frames[..., None, :, 2]))
    r = grasp.points - grasp.center[..., None, :]
    if torque_scale is None:
        rmax = jnp.max(jnp.where(mask, jnp.linalg.norm(r, axis=-1), 0.0), axis=-1)
        torque_scale = 1.0 / jnp.where(rmax > 0, rmax, 1.0)
    s = jnp.asarray(torque_scale, r.dtype)[..., None, None, None]
    tau = s * jnp.cross(r[..., :, None, :], f)
    return jnp.concatenate([f, tau], -1)


def _hull_epsilon(points):
    """Distance from the origin to the boundary of conv(points) (0 if not strictly inside)."""
    from scipy.spatial import ConvexHull, QhullError

    if points.shape[0] < 7 or not spans_wrench_space(points):
        return 0.0
    try:
        hull = ConvexHull(points)
    except QhullError:  # flat (rank < 6) up to rounding
        return 0.0
    # facets: normal . x + offset <= 0 inside, |normal| = 1; origin inside iff offset < 0
    d = -hull.equations[:, -1]
    return float(max(d.min(), 0.0))


def ferrari_canny(grasp: Grasp, mu=0.8, *, norm: str = "L1", n_edges: int = 8,
                  torque_scale=None, contact_mask=None) -> np.ndarray:
    """The Ferrari-Canny epsilon quality: (...) numpy floats, 0 without force closure.

    ``min_{|u| = 1} max_{w in W} u . w`` for the wrench set W of unit normal forces:
    ``L1`` (W = hull of all primitive wrenches, total normal force <= 1; qhull) or ``Linf``
    (W = Minkowski sum over contacts of hull{0, the contact's primitive wrenches}, each
    normal force <= 1; the minimum over an enumeration of W's candidate facet normals, exact,
    without building W: :mod:`jaxgrasp._linf`. Its cost grows as ``C(nc, 5) (2 n_edges)^5``:
    ~0.1 s for 6 contacts with 4 edges, ~3 s for 10; refused above
    ``LINF_MAX_CANDIDATES``).

    Args:
      grasp: a Grasp, optionally batched.
      mu: friction coefficient (a scalar, or one per grasp).
      norm: "L1" or "Linf".
      n_edges: edges of each linearised friction cone (>= 3).
      torque_scale: factor of the moment rows (default ``1 / max_i |p_i - c|`` per grasp).
      contact_mask: optional (..., nc) bools, False for padded contacts.
    """
    mask = np.asarray(_check(grasp, contact_mask))
    if norm not in ("L1", "Linf"):
        raise ValueError(f"norm: expected 'L1' or 'Linf', got {norm!r}")
    if int(n_edges) != n_edges or n_edges < 3:
        raise ValueError(f"n_edges: expected an integer >= 3, got {n_edges!r}")
    mu_np = np.asarray(mu, float)
    if not np.all(mu_np >= 0):
        raise ValueError(f"mu: expected a friction coefficient >= 0, got {mu}")
    n_active = int(mask.sum(axis=-1).max(initial=0))
    if norm == "Linf" and n_candidates(n_active, n_edges) > LINF_MAX_CANDIDATES:
        raise ValueError(
            f"norm='Linf': {n_candidates(n_active, n_edges):,} candidate facets for "
            f"{n_active} contacts with n_edges={n_edges} (limit LINF_MAX_CANDIDATES = "
            f"{LINF_MAX_CANDIDATES:,}); use norm='L1' or fewer edges")
    batch = grasp.batch_shape
    W = np.asarray(primitive_wrenches(grasp, mu, n_edges, torque_scale, contact_mask))
    W = W.reshape((-1,) + W.shape[len(batch):])
    mask = mask.reshape(-1, grasp.nc)
    out = np.zeros(W.shape[0])
    for b in range(W.shape[0]):
        w = W[b][mask[b]]  # (n, m, 6)
        if not np.all(np.isfinite(w)):
            out[b] = np.nan
            continue
        if norm == "L1":
            out[b] = _hull_epsilon(w.reshape(-1, 6))
        else:
            out[b] = linf_epsilon(w)
    return out.reshape(batch)
