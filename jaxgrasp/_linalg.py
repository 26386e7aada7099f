"""Small dense kernels written as unrolled array operations.

Under ``vmap`` over many problems, a LAPACK call on a tiny matrix runs one small factorisation
after another; the Newton system (n = number of synergies) is solved here with scalar
operations instead, which XLA vectorises across the batch. (Measured: for the 21 x 21 joint
system, LAPACK's batched Cholesky is faster than any unrolled version we tried, so it stays.)
"""

from __future__ import annotations

import jax.numpy as jnp


def spd_solve(H, g, rel_shift=1e-13):
    """Solve ``(H + rho I) x = g`` for a small symmetric PSD H (n, n) and a vector g (n,).

    ``rho = rel_shift * max(diag H)``; the pivots are floored at rho, so a matrix singular to
    working precision still gives a finite answer. Unrolled over scalars: meant for the
    Newton system (n = number of synergies), where it vectorises across the batch.
    """
    n = H.shape[-1]
    if n == 0:
        return g
    rho = rel_shift * jnp.max(jnp.diag(H)) + 1e-300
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
