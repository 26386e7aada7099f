"""Controllable internal forces of one contact-state configuration.

For a configuration with selection basis B (world force = B f) and component stiffness K:

* ``G_C = G B``, ``J_C = B^T J``; the configuration can balance any wrench iff
  ``K^(1/2) G_C^T`` has rank 6 (SynGrasp's feasibility test, ker(K G^T) = 0).
* ``G_K^R = K G_C^T (G_C K G_C^T)^-1`` and the quasistatic contact-force map
  ``P = (I - G_K^R G_C) K J_C X S Y`` with ``X = (J_C^T Pq + Kq)^-1 Kq``,
  ``Pq = (I - G_K^R G_C) K J_C`` and Y invertible (Prattichizzo, Malvezzi, Bicchi, RSS 2010;
  Pozzi et al. 2017, Eq. (5)-(6)). The controllable internal forces are range(P) = range(Pq X S).

Everything is computed from the thin QR ``K^(1/2) G_C^T = Q R`` (Gram-Schmidt, twice): the
projector is ``(I - G_K^R G_C) K = K^(1/2) (I - Q Q^T) K^(1/2)`` and ``G_K^R w = K^(1/2) Q R^-T
w``, so no explicit inverse is formed and rounding noise stays near 1e-15 (SynGrasp's explicit
inverse leaves noise near 1e-8 that it counts as extra directions; see the reference README).
No LAPACK routine is called (see ``_linalg``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxgrasp._linalg import safe_sqrt, thin_qr

_EPS = jnp.finfo(jnp.float64).eps
# a singular value of the internal-force map below NOISE_FACTOR * eps * (a bound of the map's
# norm) is rounding noise and never counts as a direction
NOISE_FACTOR = 1e3


def state_tables(G_blocks, J_blocks, B, kc, mask):
    """Per contact and state, its share of ``G_C K J_C`` and ``J_C^T K J_C``.

    Both products are sums over contacts of ``G_i D J_i`` and ``J_i^T D J_i`` with
    ``D = B diag(k) B^T`` fixed by the contact's state, so a configuration's products are a
    sum of table rows (one matrix product for a whole batch of configurations).

    Args:
      G_blocks: (6, nc, 3). J_blocks: (nc, 3, nq). B: (nc, 3, 3, 3) [contact, state, world,
        component]. kc, mask: (nc, 3, 3) [contact, state, component].

    Returns:
      (nc, 2, 6 nq + nq (nq + 1) / 2): per contact, attached and sliding (a detached contact
      adds nothing), ``G_i D J_i`` flat and the upper triangle of ``J_i^T D J_i``.
    """
    nq = J_blocks.shape[-1]
    D = jnp.einsum("iskc,isc,islc->iskl", B[:, :2], jnp.where(mask, kc, 0.0)[:, :2], B[:, :2])
    GJ = jnp.einsum("aik,iskl,ilq->isaq", G_blocks, D, J_blocks)
    JJ = jnp.einsum("ikp,iskl,ilq->ispq", J_blocks, D, J_blocks)
    nc = B.shape[0]
    iu = jnp.triu_indices(nq)
    return jnp.concatenate([GJ.reshape(nc, 2, 6 * nq), JJ[:, :, iu[0], iu[1]]], -1)


def unpack_tables(t, nq):
    """``(G_C K J_C, J_C^T K J_C)`` from a sum of :func:`state_tables` rows."""
    GKJ = t[: 6 * nq].reshape(6, nq)
    iu = jnp.triu_indices(nq)
    U = jnp.zeros((nq, nq), t.dtype).at[iu].set(t[6 * nq:])
    return GKJ, U + jnp.triu(U, 1).T


def _tri_inverse_upper(R):
    """Inverse of a small upper-triangular R (n, n) by unrolled back substitution."""
    n = R.shape[-1]
    rows = [None] * n
    for i in reversed(range(n)):
        e = jnp.zeros(n, R.dtype).at[i].set(1.0)
        acc = e - sum((R[i, j] * rows[j] for j in range(i + 1, n)), jnp.zeros(n, R.dtype))
        rows[i] = acc / R[i, i]
    return jnp.stack(rows)


def _pivoted_basis(M, tol_of):
    """Orthonormal basis of range(M) (m, n) by Gram-Schmidt with column pivoting.

    Each step takes the remaining column of largest norm (its norm ``r_kk`` is the k-th
    pivot of a rank-revealing QR), orthogonalises the others against it twice, and keeps it
    while ``r_kk > tol`` (``tol = tol_of(r_11)``). Returns Q (m, n) with zero columns beyond
    the rank and the kept-column mask (n,).
    """
    m, n = M.shape
    cols = M
    qs, keep = [], []
    tol = None
    alive = jnp.ones(n, bool)
    for k in range(n):
        norms = jnp.where(alive, jnp.sum(cols * cols, 0), -1.0)
        j = jnp.argmax(norms)
        r = safe_sqrt(norms[j])
        if tol is None:
            tol = tol_of(r)
        ok = r > tol
        q = jnp.where(ok, cols[:, j] / jnp.where(ok, r, 1.0), 0.0)
        alive = alive.at[j].set(False)
        for _ in range(2):
            cols = cols - q[:, None] * (q @ cols)[None, :]
        qs.append(q)
        keep.append(ok & (k == 0 or keep[-1]))
    keep = jnp.stack(keep)
    return jnp.stack(qs, 1) * keep[None, :], keep


class PartialMaps(NamedTuple):
    """The maps of a configuration as far as they are known before its linear system is
    solved: what :func:`internal_force_maps` needs besides the solution
    (:func:`internal_force_system`)."""

    sk: jax.Array  # (3 nc,) square roots of the components' stiffness
    n_comp: jax.Array  # force components in use
    Q: jax.Array  # (3 nc, 6) orthonormal basis of range(K^(1/2) G_C^T)
    P: jax.Array  # (6, nq) Q^T K^(1/2) J_C
    W: jax.Array | None  # (3 nc, nq) (I - Q Q^T) K^(1/2) J_C, None when formed from tables
    f0: jax.Array  # (3 nc,) particular reduced force
    feasible: jax.Array  # rank 6
    contact: tuple | None  # (W Kq^-1, S) when solved in contact space


def internal_force_system(G_blocks, J_blocks, Kq, KqS, w, B, kc, mask, tables, rank_rtol,
                          contact_space=None):
    """The linear system of a configuration's internal-force maps: ``(A, rhs, partial)``.

    The maps need ``N = W X S`` with ``X S = (Kq + W^T W)^-1 Kq S``. In joint space ``A``
    (nq, nq) = ``Kq + W^T W`` and ``rhs`` = ``Kq S``, the solution is ``X S``. With
    ``contact_space = (Kq^-1, S)`` (worth it when the configuration has far fewer force
    components than the hand has joints, e.g. H2's sub-problems) Woodbury's identity gives
    ``W X S = (I + C)^-1 W S`` with ``C = W Kq^-1 W^T``: ``A`` (3 nc, 3 nc) = ``I + C``,
    ``rhs`` = ``W S`` and the solution is ``N`` itself. :func:`internal_force_maps` finishes
    the maps from ``partial`` (a :class:`PartialMaps`) and the solution. The two halves are
    split so that a block of configurations can solve its systems together
    (:func:`jaxgrasp._linalg.spd_solve_many_batched`).

    Args:
      G_blocks: (6, nc, 3) grasp matrix, column block per contact (world force).
      J_blocks: (nc, 3, nq) hand Jacobian, row block per contact.
      Kq: (nq, nq) joint stiffness. KqS: (nq, nz) ``Kq @ S``.
      w: (6,) external wrench.
      B: (nc, 3, 3) selection basis of the configuration (world axis, component).
      kc: (nc, 3) stiffness of each component (0 where unused). mask: (nc, 3) used components.
      tables: the configuration's sum of :func:`state_tables` rows, or None to form the
        products from G_C and J_C.
      rank_rtol: relative rank tolerance.
      contact_space: None, or ``(Kq^-1, S)`` to solve in contact space (needs ``tables``
        None).
    """
    nc = B.shape[0]
    nq = Kq.shape[0]
    Gc = jnp.einsum("aik,ikl->ail", G_blocks, B).reshape(6, 3 * nc)
    sk = safe_sqrt(jnp.where(mask, kc, 0.0)).reshape(3 * nc)
    n_comp = jnp.sum(mask)
    if tables is None:
        Jc = jnp.einsum("ikl,ikq->ilq", B, J_blocks).reshape(3 * nc, nq)
    else:
        GKJ, JKJ = unpack_tables(tables, nq)

    # K^(1/2) G_C^T = Q R (Gram-Schmidt): Q spans range(K^(1/2) G_C^T) when R is regular
    A = sk[:, None] * Gc.T  # (3nc, 6)
    if 3 * nc < 6:  # too few components: R would not be square (and rank 6 is impossible)
        Q, R = thin_qr(jnp.pad(A, ((0, 6 - 3 * nc), (0, 0))))
        Q = Q[: 3 * nc]
    else:
        Q, R = thin_qr(A)
    # a zero (or denormal) pivot is replaced by 1 so that R^-1 and its derivatives stay
    # finite; such a configuration is infeasible anyway
    regular = jnp.diagonal(R) > 1e-150
    pivots_ok = jnp.all(regular)
    Rinv = _tri_inverse_upper(R + jnp.diag(jnp.where(regular, 0.0, 1.0)))
    # rank test on the Frobenius condition number |R|_F |R^-1|_F, which lies between
    # sigma_max / sigma_min and 6 times it (rounding noise of a rank-deficient A gives ~1e16)
    kappa = jnp.linalg.norm(R) * jnp.linalg.norm(Rinv)
    feasible = ((n_comp >= 6) & pivots_ok & jnp.isfinite(kappa)
                & (kappa * rank_rtol < 1.0))
    Rinv = jnp.where(feasible, Rinv, 0.0)

    # G_K^R w = K^(1/2) Q R^-T w ; W = (I - Q Q^T) K^(1/2) J_C with Q^T K^(1/2) J_C = R^-T GKJ
    f0 = -sk * (Q @ (Rinv.T @ w))
    if tables is None:
        # W projected twice (Gram-Schmidt) and W^T W (or W Kq^-1 W^T) formed from it:
        # ``JKJ - P^T P`` would cancel most of JKJ (contact motions mostly move the object)
        # and keep eps |JKJ| of noise
        skJ = sk[:, None] * Jc
        P = Q.T @ skJ  # (6, nq)
        W = skJ - Q @ P
        W = W - Q @ (Q.T @ W)
    else:
        P = Rinv.T @ GKJ  # (6, nq)
        W = None
    if contact_space is None:
        Uq = W.T @ W if tables is None else JKJ - P.T @ P  # W^T W
        Uq = 0.5 * (Uq + Uq.T)
        return Uq + Kq, KqS, PartialMaps(sk, n_comp, Q, P, W, f0, feasible, None)
    Kinv, S = contact_space
    WK = W @ Kinv  # (3nc, nq)
    C = WK @ W.T
    C = 0.5 * (C + C.T)
    return (jnp.eye(3 * nc, dtype=C.dtype) + C, W @ S,
            PartialMaps(sk, n_comp, Q, P, W, f0, feasible, (WK, S)))


class InternalForces(NamedTuple):
    """A configuration's particular force and controllable internal forces."""

    f0: jax.Array  # (3 nc,) particular reduced force ``-G_K^R w``
    E: jax.Array  # (3 nc, nz) orthonormal basis (reduced coordinates), zero beyond its rank
    ycols: jax.Array  # (nz,) bool, which columns of E are used
    feasible: jax.Array  # bool scalar: K^(1/2) G_C^T has rank 6


def internal_force_map(partial: PartialMaps, X, J_blocks, B):
    """``(M, XS)`` of a configuration from :func:`internal_force_system`'s ``partial`` and
    the solution X of its system (``X S`` (nq, nz) in joint space, ``N`` (3 nc, nz) in
    contact space): ``M = K^(1/2) N`` (3 nc, nz), the map ``(I - G_K^R G_C) K J_C X S`` from
    a synergy change to the configuration's force components (its range is the controllable
    internal forces), and ``X S``."""
    sk, n_comp, Q, P, W, f0, feasible, contact = partial
    nc = B.shape[0]
    nz = X.shape[1]
    # N = (I - Q Q^T) K^(1/2) J_C X S. Formed as a difference it cancels most of
    # K^(1/2) J_C X S (the synergies mostly move the object) and keeps a rounding residue in
    # range(Q) of eps |J_C X S| that is no internal force; one more projection removes it,
    # so that G E = 0 to working precision relative to E itself
    XS = X
    if contact is not None:
        WK, S = contact
        N = X
        XS = S - WK.T @ N  # (Kq + W^T W)^-1 Kq S by Woodbury, for the noise bound
    elif W is None:
        JXS = jnp.einsum("ikl,ikz->ilz", B, J_blocks @ XS).reshape(3 * nc, nz)  # J_C X S
        N = sk[:, None] * JXS - Q @ (P @ XS)
    else:
        N = W @ XS
    N = N - Q @ (Q.T @ N)
    return sk[:, None] * N, XS


def internal_force_maps(partial: PartialMaps, X, J_blocks, B, rank_rtol) -> InternalForces:
    """The :class:`InternalForces` of a configuration from :func:`internal_force_system`'s
    ``partial`` and the solution X of its system (see :func:`internal_force_map`)."""
    nz = X.shape[1]
    M, XS = internal_force_map(partial, X, J_blocks, B)  # spans range(P), (3nc, nz)
    sk, n_comp, feasible = partial.sk, partial.n_comp, partial.feasible

    bound = jnp.max(sk) ** 2 * jnp.linalg.norm(J_blocks) * jnp.linalg.norm(XS)
    dim_internal = jnp.maximum(n_comp - 6, 0)
    Um, kept = _pivoted_basis(
        M, lambda r1: jnp.maximum(rank_rtol * r1, NOISE_FACTOR * _EPS * bound))
    ycols = kept & (jnp.arange(nz) < dim_internal) & feasible
    E = jnp.where(ycols[None, :], Um, 0.0)
    return InternalForces(partial.f0, E, ycols, feasible)
