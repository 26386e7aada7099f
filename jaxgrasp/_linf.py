"""The L-infinity Ferrari-Canny epsilon, exactly, by enumerating candidate facet normals.

W = P_1 + ... + P_n (Minkowski sum) with P_i = hull{0, w_i1, ..., w_im}: the wrenches that
contact i applies with normal force <= 1, its m primitive wrenches ordered around its cone.
Each P_i is a pyramid (apex 0, base polygon w_i1..w_im) in the 3-D image of the contact's
force space. The epsilon is the distance from the origin to the boundary of W,
``min over facets of h_W(u)`` for the facet's unit normal u, with the support function
``h_W(u) = sum_i max(0, max_j u . w_ij)``; every unit u gives ``h_W(u) >= epsilon``, so the
minimum over any set of directions that holds every facet normal is epsilon itself.

A facet of W in direction u is the sum of the faces F_i of the P_i in that direction, and its
5-D direction space is spanned by edges of the F_i. Greedily picking a basis of it contact by
contact gives, per contact, one of: one edge of P_i (2m: 0 -> w_ij and w_ij -> w_i,j+1), the
plane of one 2-face (m + 1: the lateral triangles, the base), or all of P_i's 3-D space (when
u is orthogonal to it; any independent subset of P_i's edges of size 2 spans the plane of some
face, since not all face planes of a pyramid hold the same line). So every facet normal is
orthogonal to five vectors chosen that way, from distinct contacts, and it is the unit normal
``*(v_1 ^ ... ^ v_5)`` (Hodge dual of their wedge product). The enumeration builds those
products contact by contact, sharing prefixes, and keeps a candidate only if the last
contact's choice lies on the face of u (or of -u) that it must lie on: a facet's choices all
do, so the test drops no facet normal. Dependent choices give a zero product and are skipped.
The count of candidates is the x^5 coefficient of ``(1 + 2m x + (m + 1) x^2 + x^3)^n``:
about ``C(n, 5) (2m)^5``.
"""

from __future__ import annotations

import itertools

import numpy as np

D = 6  # wrench space
_BASIS = {k: list(itertools.combinations(range(D), k)) for k in range(D + 1)}
_INDEX = {k: {idx: i for i, idx in enumerate(b)} for k, b in _BASIS.items()}


def spans_wrench_space(points) -> bool:
    """Whether the rows of ``points`` (k, 6) span the wrench space, to a rank tolerance of
    1e-9 of their largest entry (the flat-W test of both Ferrari-Canny epsilons: a flat W
    has epsilon 0, not the rounding of a 0)."""
    points = np.asarray(points, float)
    return points.shape[0] >= D and np.linalg.matrix_rank(
        points, tol=1e-9 * np.abs(points).max()) == D


def _permutation_sign(seq) -> int:
    inversions = sum(a > b for i, a in enumerate(seq) for b in seq[i + 1:])
    return -1 if inversions % 2 else 1


def _wedge_tensor(k, l):
    """S with ``(a ^ b)_K = sum_{I, J} a_I b_J S[I, J, K]`` for a k-vector a, an l-vector b."""
    S = np.zeros((len(_BASIS[k]), len(_BASIS[l]), len(_BASIS[k + l])))
    for i, I in enumerate(_BASIS[k]):
        for j, J in enumerate(_BASIS[l]):
            if not set(I) & set(J):
                S[i, j, _INDEX[k + l][tuple(sorted(I + J))]] = _permutation_sign(I + J)
    return S


_WEDGE = {(k, l): _wedge_tensor(k, l) for k in range(1, 5) for l in range(1, 4) if k + l <= 5}
# u . x = det[v_1, ..., v_5, x]: u_r is (-1)^(5 - r) times the coefficient of e_{all but r}
_STAR = np.zeros((len(_BASIS[D - 1]), D))
for _r in range(D):
    _STAR[_INDEX[D - 1][tuple(i for i in range(D) if i != _r)], _r] = (-1.0) ** (D - 1 - _r)


def _wedge(X, k, O, l):
    """Every row of X (B, C(6, k)) wedged with every row of O (P, C(6, l)): (B P, C(6, k+l))."""
    S = _WEDGE[(k, l)]
    T = (X @ S.reshape(S.shape[0], -1)).reshape(X.shape[0], S.shape[1], S.shape[2])
    return np.matmul(O, T).reshape(-1, S.shape[2])


def _unit(x):
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


def n_candidates(n: int, m: int) -> int:
    """Candidate facet normals that :func:`linf_epsilon` builds for n contacts, m edges."""
    poly = np.zeros(6, dtype=object)
    poly[0] = 1
    for _ in range(n):
        nxt = poly.copy()
        for k, a in ((1, 2 * m), (2, m + 1), (3, 1)):
            nxt[k:] += a * poly[:6 - k]
        poly = nxt
    return int(poly[5])


def _choices(w):
    """Per contact, the unit k-vectors of its choices (k = 1: edges, 2: face planes, 3: its
    space) and, for each, the index among the vertices (0, w_1, ..., w_m) of one vertex of
    that edge or face."""
    n, m, _ = w.shape
    base = np.roll(w, -1, axis=1) - w  # base edge j: w_j -> w_j+1
    vertex = {1: np.r_[np.zeros(m, int), 1 + np.arange(m)], 2: np.r_[np.zeros(m, int), 1],
              3: np.zeros(1, int)}
    out = []
    for i in range(n):
        one = _unit(np.concatenate([w[i], base[i]]))
        apex = _unit(w[i])
        planes = [_wedge(apex[j][None], 1, apex[(j + 1) % m][None], 1) for j in range(m)]
        planes.append(_wedge(_unit(base[i, :1]), 1, _unit(base[i, 1:2]), 1))
        space = _wedge(_wedge(apex[:1], 1, apex[1:2], 1), 2, apex[2:3], 1)
        out.append({1: (one, vertex[1]), 2: (_unit(np.concatenate(planes)), vertex[2]),
                    3: (_unit(space), vertex[3])})
    return out


def linf_epsilon(w, *, rtol: float = 1e-10, block: int = 1 << 15) -> float:
    """``max(0, min_u h_W(u))`` over the candidate facet normals u of W: the L-infinity
    Ferrari-Canny epsilon of the primitive wrenches ``w`` (n, m, 6), m >= 3, ordered around
    each cone; 0 when W is not full-dimensional or the origin is on its boundary (up to the
    rounding of the supports, ``16 eps n max|w|``)."""
    w = np.asarray(w, float)
    n, m, _ = w.shape
    if n < 2 or not spans_wrench_space(w.reshape(-1, D)):
        return 0.0
    choices = _choices(w)
    verts = np.concatenate([np.zeros((n, 1, D)), w], axis=1)  # (n, m + 1, 6)
    by_edge = [np.ascontiguousarray(w[:, j].T) for j in range(m)]  # (6, n) each
    tol = rtol * max(np.abs(w).max(), 1e-300)
    best = np.inf

    def evaluate(Y, last, k):
        nonlocal best
        U = Y @ _STAR
        norm = np.sqrt(np.einsum("ij,ij->i", U, U))
        _, vertex = choices[last][k]
        s = U @ verts[last].T  # (rows, m + 1)
        on = s[np.arange(len(s)), np.tile(vertex, len(s) // len(vertex))]
        live = norm > rtol
        up = live & (s.max(axis=1) <= on + tol * norm)  # the choice is on u's face
        down = live & (s.min(axis=1) >= on - tol * norm)  # ... or on -u's
        keep = up | down
        if not keep.any():
            return
        U, norm, up, down = U[keep], norm[keep], up[keep], down[keep]
        hi = U @ by_edge[0]
        lo = hi.copy()
        for j in range(1, m):
            p = U @ by_edge[j]
            np.maximum(hi, p, out=hi)
            np.minimum(lo, p, out=lo)
        ones = np.ones(n)
        h_up = np.where(up, np.maximum(hi, 0.0) @ ones, np.inf)
        h_down = np.where(down, np.maximum(-lo, 0.0) @ ones, np.inf)
        best = min(best, float((np.minimum(h_up, h_down) / norm).min()))

    # partial products by (degree, last contact); each extends with a later contact
    partial: dict = {}
    for c in range(n):
        for k in (1, 2, 3):
            partial.setdefault((k, c), []).append(choices[c][k][0])
    for deg in (1, 2, 3, 4):
        for c in range(n):
            parts = partial.pop((deg, c), None)
            if not parts:
                continue
            X = np.concatenate(parts)
            for nxt in range(c + 1, n):
                for k in range(1, min(3, 5 - deg) + 1):
                    for lo in range(0, X.shape[0], block):
                        Y = _wedge(X[lo:lo + block], deg, choices[nxt][k][0], k)
                        if deg + k == 5:
                            evaluate(Y, nxt, k)
                        else:
                            partial.setdefault((deg + k, nxt), []).append(Y)
    # below the rounding of the supports (|u . w| <= max |w|): the origin is on the boundary
    return 0.0 if not best > 16 * np.finfo(float).eps * np.abs(w).max() * n else float(best)
