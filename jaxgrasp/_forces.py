"""Controllable internal forces of one contact-state configuration.

For a configuration with selection basis B (world force = B f) and component stiffness K:

* ``G_C = G B``, ``J_C = B^T J``; the configuration can balance any wrench iff
  ``K^(1/2) G_C^T`` has rank 6 (SynGrasp's feasibility test, ker(K G^T) = 0).
* ``G_K^R = K G_C^T (G_C K G_C^T)^-1`` and the quasistatic contact-force map
  ``P = (I - G_K^R G_C) K J_C X S Y`` with ``X = (J_C^T Pq + Kq)^-1 Kq``,
  ``Pq = (I - G_K^R G_C) K J_C`` and Y invertible (Prattichizzo, Malvezzi, Bicchi, RSS 2010;
  Pozzi et al. 2017, Eq. (5)-(6)). The controllable internal forces are range(P) = range(Pq X S).

Everything is computed from the SVD ``K^(1/2) G_C^T = U Sigma V^T``: the projector is
``(I - G_K^R G_C) K = K^(1/2) (I - U U^T) K^(1/2)`` and ``G_K^R = K^(1/2) U Sigma^-1 V^T``, so no
explicit inverse is formed and rounding noise stays near 1e-15 (SynGrasp's explicit inverse
leaves noise near 1e-8 that it counts as extra directions; see the reference README).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = jnp.finfo(jnp.float64).eps
# a singular value of the internal-force map below NOISE_FACTOR * eps * (a bound of the map's
# norm) is rounding noise and never counts as a direction
NOISE_FACTOR = 1e3


def _safe_div(x, y):
    ok = y != 0
    return jnp.where(ok, x / jnp.where(ok, y, 1.0), 0.0)


def configuration_maps(G_blocks, J_blocks, Kq, KqS, w, B, kc, mask, rank_rtol):
    """Return the particular force, the internal-force basis and feasibility of a configuration.

    Args:
      G_blocks: (6, nc, 3) grasp matrix, column block per contact (world force).
      J_blocks: (nc, 3, nq) hand Jacobian, row block per contact.
      Kq: (nq, nq) joint stiffness. KqS: (nq, nz) ``Kq @ S``.
      w: (6,) external wrench.
      B: (nc, 3, 3) selection basis of the configuration (world axis, component).
      kc: (nc, 3) stiffness of each component (0 where unused). mask: (nc, 3) used components.
      rank_rtol: relative rank tolerance.

    Returns:
      f0: (3 nc,) particular reduced force ``-G_K^R w``.
      E: (3 nc, nz) orthonormal basis of the controllable internal forces (reduced
        coordinates), zero columns beyond its rank.
      ycols: (nz,) bool, which columns of E are used.
      feasible: bool scalar.
    """
    nc = B.shape[0]
    nz = KqS.shape[1]
    Gc = jnp.einsum("aik,ikl->ail", G_blocks, B).reshape(6, 3 * nc)
    Jc = jnp.einsum("ikl,ikq->ilq", B, J_blocks).reshape(3 * nc, -1)
    sk = jnp.sqrt(jnp.where(mask, kc, 0.0)).reshape(3 * nc)
    n_comp = jnp.sum(mask)

    A = sk[:, None] * Gc.T  # (3nc, 6)
    U, s, Vt = jnp.linalg.svd(A, full_matrices=False)
    feasible = (n_comp >= 6) & (s[-1] > rank_rtol * s[0]) & (s[0] > 0)

    f0 = -sk * (U @ _safe_div(Vt @ w, s))

    KJ = sk[:, None] * Jc
    W = KJ - U @ (U.T @ KJ)  # (I - U U^T) K^(1/2) J_C
    Uq = W.T @ W
    L = jnp.linalg.cholesky(Uq + Kq)
    XS = jax.scipy.linalg.cho_solve((L, True), KqS)
    M = sk[:, None] * (W @ XS)  # spans range(P), (3nc, nz)

    Um, sm, _ = jnp.linalg.svd(M, full_matrices=False)
    bound = jnp.max(sk) ** 2 * jnp.linalg.norm(Jc) * jnp.linalg.norm(XS)
    tol = jnp.maximum(rank_rtol * sm[0], NOISE_FACTOR * _EPS * bound)
    dim_internal = jnp.maximum(n_comp - 6, 0)
    ycols = (sm > tol) & (jnp.arange(sm.shape[0]) < dim_internal) & feasible
    if sm.shape[0] < nz:  # nz > 3 nc: pad the basis
        pad = nz - sm.shape[0]
        Um = jnp.pad(Um, ((0, 0), (0, pad)))
        ycols = jnp.pad(ycols, (0, pad))
    E = jnp.where(ycols[None, :], Um[:, :nz], 0.0)
    return f0, E, ycols[:nz], feasible
