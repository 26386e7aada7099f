"""An independent NumPy/SciPy implementation of the PGR model, for the tests only.

Written straight from the equations (Pozzi et al. 2017; the model of the SynGrasp 2.2 MATLAB
toolbox, Malvezzi et al.), with none of jaxgrasp's code: explicit per-contact loops, SciPy's
SVD-based ``null_space`` / ``orth`` / ``lstsq`` and a derivative-free optimiser.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.optimize as sopt


def grasp_matrix(points, center):
    nc = len(points)
    G = np.zeros((6, 3 * nc))
    for i, p in enumerate(points):
        r = p - center
        G[:3, 3 * i:3 * i + 3] = np.eye(3)
        G[3:, 3 * i:3 * i + 3] = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    return G


def frame(n):
    """Any orthonormal (n, t, o); the model is invariant to the tangential choice."""
    a = np.eye(3)[np.argmin(np.abs(n))]
    t = np.cross(n, a)
    t /= np.linalg.norm(t)
    return np.column_stack([n, t, np.cross(n, t)])


def selection(normals, stiffness, states, convention):
    """Columns of the selection basis, their stiffness and per-contact bookkeeping."""
    cols, ks, info = [], [], []
    for i, (n, s) in enumerate(zip(normals, states)):
        kt, ko, kn = stiffness[i]
        if s == 1:
            if convention == "paper":
                F = frame(n)
                cols += [F[:, 0], F[:, 1], F[:, 2]]
                ks += [kn, kt, ko]
            else:
                cols += list(np.eye(3))
                ks += [kt, ko, kn]
            info.append((i, 1, len(cols) - 3))
        elif s == 2:
            cols.append(n if convention == "paper" else np.array([0.0, 0, 1]))
            ks.append(kn)
            info.append((i, 2, len(cols) - 1))
    return cols, np.array(ks), info


def configuration_problem(points, normals, center, J, S, stiffness, Kq, Kz, w, states,
                          convention="paper", rtol=1e-9):
    """Return (lam_of_y, dim, feasible) of one configuration: world forces as a function of y."""
    nc = len(points)
    G = grasp_matrix(points, center)
    cols, ks, info = selection(normals, stiffness, states, convention)
    m = len(cols)
    if m == 0:
        return None, 0, False
    Bsel = np.zeros((3 * nc, m))  # world forces = Bsel @ f
    for i, s, start in info:
        width = 3 if s == 1 else 1
        Bsel[3 * i:3 * i + 3, start:start + width] = np.column_stack(cols[start:start + width])
    Gc = G @ Bsel
    Jc = Bsel.T @ J
    K = np.diag(ks)
    KG = K @ Gc.T
    sv = np.linalg.svd(KG, compute_uv=False)
    if m < 6 or sv[-1] <= rtol * sv[0]:
        return None, 0, False
    # G_K^R = K Gc^T (Gc K Gc^T)^-1 through a least-squares solve (no explicit inverse)
    GKR = np.linalg.lstsq(Gc @ K @ Gc.T, Gc @ K, rcond=None)[0].T
    Pq = (np.eye(m) - GKR @ Gc) @ K @ Jc
    Uq = Jc.T @ Pq
    X = np.linalg.solve(Uq + Kq, Kq)
    Y = np.linalg.solve(S.T @ Uq @ X @ S + Kz, Kz)
    P = Pq @ X @ S @ Y
    E = sla.orth(P, rcond=rtol) if P.size else np.zeros((m, 0))
    E = E[:, : max(m - 6, 0)]
    f0 = -GKR @ w

    def world(y):
        return Bsel @ (f0 + E @ y)

    def reduced(y):
        return f0 + E @ y

    return (reduced, world, info, E.shape[1]), E.shape[1], True


def force_map(grasp_np: dict, states, convention="paper", rtol=1e-9):
    """``(P_m, lam0)`` of one configuration in world coordinates, dense: the contact-force
    change per synergy change ``P_m = (I - G_K^R G_C) K J_C X S`` (stiff synergies, Y = I)
    and the particular force ``-G_K^R w``; zeros where the configuration is infeasible."""
    a = grasp_np
    nc, nz = len(a["points"]), a["S"].shape[1]
    G = grasp_matrix(a["points"], a["center"])
    cols, ks, info = selection(a["normals"], a["stiffness"], states, convention)
    m = len(cols)
    if m < 6:
        return np.zeros((3 * nc, nz)), np.zeros(3 * nc)
    Bsel = np.zeros((3 * nc, m))
    for i, s, start in info:
        width = 3 if s == 1 else 1
        Bsel[3 * i:3 * i + 3, start:start + width] = np.column_stack(cols[start:start + width])
    Gc, Jc, K = G @ Bsel, Bsel.T @ a["J"], np.diag(ks)
    sv = np.linalg.svd(K @ Gc.T, compute_uv=False)
    if sv[-1] <= rtol * sv[0]:
        return np.zeros((3 * nc, nz)), np.zeros(3 * nc)
    GKR = K @ Gc.T @ np.linalg.inv(Gc @ K @ Gc.T)
    Pq = (np.eye(m) - GKR @ Gc) @ K @ Jc
    X = np.linalg.inv(Jc.T @ Pq + a["Kq"]) @ a["Kq"]
    return Bsel @ Pq @ X @ a["S"], -Bsel @ GKR @ a["w"]


def barrier(s, k):
    if s < -k:
        return 1.0 / (2 * s * s)
    return 1.5 / k**4 * s * s + 4.0 / k**3 * s + 3.0 / k**2


def cost(f, info, normals, convention, mu, fmin, fmax, k):
    alpha = 1.0 / np.sqrt(1.0 + mu**2)
    V = 0.0
    for i, s, start in info:
        n = normals[i]
        if s == 1:
            fi = f[start:start + 3]
            fn = fi[0] if convention == "paper" else fi @ n
            r = np.linalg.norm(fi)
            V += barrier(fmin - fn, k) + barrier(r - fmax, k) + barrier(alpha * r - fn, k)
        else:
            fn = f[start]
            V += barrier(fmin - fn, k) + barrier(abs(fn) - fmax, k)
    return V / len(info)


def configuration_quality(grasp_np: dict, states, convention="paper", mu=0.8, fmin=1.0,
                          fmax=30.0, k=1e-3, starts=4, seed=0):
    """1 / min_y V by multi-start Nelder-Mead on log V, polished; 0 if infeasible."""
    prob, dim, feasible = configuration_problem(
        grasp_np["points"], grasp_np["normals"], grasp_np["center"], grasp_np["J"],
        grasp_np["S"], grasp_np["stiffness"], grasp_np["Kq"], grasp_np["Kz"], grasp_np["w"],
        states, convention,
    )
    if not feasible:
        return 0.0, None
    reduced, world, info, dim = prob
    normals = grasp_np["normals"]

    def obj(y):
        return np.log(cost(reduced(y), info, normals, convention, mu, fmin, fmax, k))

    if dim == 0:
        return 1.0 / np.exp(obj(np.zeros(0))), world(np.zeros(0))
    rng = np.random.default_rng(seed)
    best = None
    for s in range(starts):
        y0 = np.full(dim, 0.5) if s == 0 else rng.normal(scale=20.0, size=dim)
        r = sopt.minimize(obj, y0, method="Nelder-Mead",
                          options=dict(xatol=1e-10, fatol=1e-14, maxiter=20000, maxfev=40000))
        r = sopt.minimize(obj, r.x, method="Nelder-Mead",
                          options=dict(xatol=1e-12, fatol=1e-15, maxiter=20000, maxfev=40000))
        if best is None or r.fun < best.fun:
            best = r
    return float(np.exp(-best.fun)), world(best.x)


def syngrasp_nelder_mead(grasp_np: dict, states, convention="syngrasp", mu=0.8, fmin=1.0,
                         fmax=30.0, k=1e-3):
    """SynGrasp 2.2's algorithm for one configuration: Nelder-Mead on V from y = 0.5.

    fminsearch options as in SG_PGRbruteforce.m: TolX = TolFun = 1e-3, 5000 evaluations.
    Returns the quality 1/V (0 if infeasible).
    """
    prob, dim, feasible = configuration_problem(
        grasp_np["points"], grasp_np["normals"], grasp_np["center"], grasp_np["J"],
        grasp_np["S"], grasp_np["stiffness"], grasp_np["Kq"], grasp_np["Kz"], grasp_np["w"],
        states, convention,
    )
    if not feasible:
        return 0.0
    reduced, _, info, dim = prob
    normals = grasp_np["normals"]

    def V(y):
        return cost(reduced(y), info, normals, convention, mu, fmin, fmax, k)

    if dim == 0:
        return 1.0 / V(np.zeros(0))
    r = sopt.minimize(V, np.full(dim, 0.5), method="Nelder-Mead",
                      options=dict(xatol=1e-3, fatol=1e-3, maxiter=50000, maxfev=5000))
    return 1.0 / r.fun
