"""Small dense kernels written as unrolled array operations.

Under ``vmap`` over many problems, a LAPACK call on a tiny matrix runs one small factorisation
after another; the Newton system (n = number of synergies) is solved here with scalar
operations instead, which XLA vectorises across the batch.

Nothing here calls LAPACK: on the CPU, jaxlib 0.10.2 deadlocks when programs with LAPACK
custom calls (Cholesky, QR, SVD) run on two host devices at once, and the configuration
search runs on every local device. (Measured at batch 1024 on the 2-core CI machine: an
unrolled 21 x 21 solve costs 7 us against LAPACK's 2.4 us per system, but two devices make
everything 1.8x faster.)
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` whose derivative at 0 is 0 instead of inf (no NaN tangents or
    cotangents from a zero that a ``where`` discards later)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


#: :func:`spd_solve` is unrolled up to this many unknowns and a loop above: the unrolled
#: form has ~n^3/3 scalar operations, each compiled on its own, in every copy of the Newton
#: step of a program (24 synergies: most of a search's compile time), the loop's compiled
#: size does not grow with n; up to here the unrolled form runs faster (docs/performance.md)
UNROLL_MAX = 8


def spd_solve(H, g, rel_shift=1e-13):
    """Solve ``(H + rho I) x = g`` for a small symmetric PSD H (n, n) and a vector g (n,).

    ``rho = rel_shift * max(diag H)``; the pivots are floored at rho, so a matrix singular to
    working precision still gives a finite answer. Meant for the Newton system (n = number
    of synergies): unrolled over scalars up to ``UNROLL_MAX`` unknowns, where it vectorises
    across the batch, else the elimination loop of :func:`spd_solve_many_batched`.
    """
    n = H.shape[-1]
    if n == 0:
        return g
    rho = rel_shift * jnp.max(jnp.diag(H)) + 1e-300
    if n > UNROLL_MAX:
        A = H + rho * jnp.eye(n, dtype=H.dtype)
        return spd_solve_many_batched(A[None], g[None, :, None], floor=rho)[0, :, 0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = H[j, j] + rho - sum(L[j][p] * L[j][p] for p in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, rho))
        for i in range(j + 1, n):
            L[i][j] = (H[i, j] - sum(L[i][p] * L[j][p] for p in range(j))) / L[j][j]
    z = [None] * n
    for i in range(n):
        z[i] = (g[i] - sum(L[i][p] * z[p] for p in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (z[i] - sum(L[p][i] * x[p] for p in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def spd_solve_many(A, B):
    """Solve ``A X = B`` for a symmetric positive definite A (n, n) and B (n, m): one system
    of :func:`spd_solve_many_batched`."""
    return spd_solve_many_batched(A[None], B[None])[0]


def spd_solve_many_batched(A, B, floor=None):
    """Solve ``A X = B`` for a batch of symmetric positive definite A (b, n, n), B (b, n, m);
    ``floor``: a least pivot (a scalar), or None.

    Gaussian elimination without pivoting (stable for SPD matrices): one rank-1 update of
    the whole matrix per column, then back substitution, both as ``fori_loop`` s over the
    columns of whole-array operations (compiled once; an unrolled version took twice as long
    to compile and was no faster). The arrays are laid out batch last ((n, n, b)), so that
    every update is a vector operation across the batch instead of across a row of 21
    (faster than the same elimination vmapped batch first, transposes included; measured in
    docs/performance.md).
    """
    n = A.shape[-1]
    A = jnp.moveaxis(A, 0, -1)
    B = jnp.moveaxis(B, 0, -1)
    rows = jnp.arange(n)[:, None]

    def eliminate(j, AB):
        A, B = AB
        piv = lax.dynamic_index_in_dim(A, j, 0, keepdims=False)  # row j: (n, b)
        pj = lax.dynamic_index_in_dim(piv, j, 0, keepdims=False)  # (b,)
        if floor is not None:
            pj = jnp.maximum(pj, floor)
        c = jnp.where(rows > j, lax.dynamic_index_in_dim(A, j, 1, keepdims=False) / pj, 0.0)
        rb = lax.dynamic_index_in_dim(B, j, 0, keepdims=False)  # (m, b)
        return A - c[:, None, :] * piv[None], B - c[:, None, :] * rb[None]

    A, B = lax.fori_loop(0, n, eliminate, (A, B))
    d = jnp.diagonal(A, axis1=0, axis2=1).T  # (n, b)
    if floor is not None:
        d = jnp.maximum(d, floor)

    def substitute(k, X):
        i = n - 1 - k
        row = jnp.where(rows > i, lax.dynamic_index_in_dim(A, i, 0, keepdims=False), 0.0)
        acc = lax.dynamic_index_in_dim(B, i, 0, keepdims=False) - jnp.sum(row[:, None, :] * X, 0)
        di = lax.dynamic_index_in_dim(d, i, 0, keepdims=False)
        return lax.dynamic_update_index_in_dim(X, acc / di, i, 0)

    return jnp.moveaxis(lax.fori_loop(0, n, substitute, jnp.zeros_like(B)), -1, 0)


def thin_qr(A):
    """``A = Q R`` for a tall A (m, n), m >= n: classical Gram-Schmidt, orthogonalised twice.

    Twice is enough (Giraud, Langou, Rozloznik 2005): Q is orthonormal to working precision
    whenever A has full rank numerically. A zero column gives a zero column of Q and a zero
    pivot of R (R is then singular).
    """
    m, n = A.shape
    qs, rs = [], []
    for j in range(n):
        v = A[:, j]
        r = jnp.zeros(n, A.dtype)
        for _ in range(2):
            if qs:
                Qj = jnp.stack(qs, 1)
                h = Qj.T @ v
                v = v - Qj @ h
                r = r.at[:j].add(h)
        nv = safe_sqrt(jnp.sum(v * v))
        ok = nv > 0
        qs.append(jnp.where(ok, v / jnp.where(ok, nv, 1.0), 0.0))
        rs.append(r.at[j].set(nv))
    return jnp.stack(qs, 1), jnp.stack(rs, 1)
