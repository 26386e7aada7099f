"""Value checks of grasps on the host: what makes a grasp's quality undefined.

The measures flag the same problems per grasp inside a batch (status NONFINITE for
non-finite values, INVALID for the others, value NaN), so one bad grasp never poisons the
others; :func:`jaxgrasp.make_grasp` refuses an unbatched grasp that fails them and warns
about the failing members of a batch.
"""

from __future__ import annotations

import numpy as np

#: tolerance on |n| - 1 of a contact normal (make_grasp, validate)
NORMAL_TOL = 1e-6
#: relative tolerance on the asymmetry of a stiffness matrix (make_grasp, validate)
SYMMETRY_RTOL = 1e-9
#: the measures flag only gross violations (INVALID): normals off unit length, or Kq off
#: symmetry, by more than this relative amount. Smaller deviations pass through, so that the
#: quality stays defined in a neighbourhood of every valid grasp (finite differences and
#: derivatives in every direction, e.g. of an unnormalised normal).
ENGINE_RTOL = 1e-2


def batch_reasons(leaves: dict, batch: tuple) -> np.ndarray:
    """Per grasp of ``batch``, the first problem found ("" if none); ``leaves`` are the
    grasp's arrays before broadcasting (their own batch axes broadcast to ``batch``)."""
    reasons = np.full(batch, "", dtype=object)

    def flag(bad, message):
        bad = np.broadcast_to(bad, batch)
        fresh = bad & (reasons == "")
        reasons[fresh] = message

    core = dict(points=2, normals=2, center=1, J=2, S=2, contact_stiffness=2, Kq=2, Kz=2, w=1)
    for name, x in leaves.items():
        a = np.asarray(x)
        axes = tuple(range(a.ndim - core[name], a.ndim))
        flag(~np.all(np.isfinite(a), axis=axes), f"{name}: non-finite values")
    n = np.linalg.norm(np.asarray(leaves["normals"]), axis=-1)
    flag(np.any(n < NORMAL_TOL, axis=-1), "normals: a zero normal (expected unit vectors)")
    off = np.abs(n - 1) > NORMAL_TOL
    if np.any(off):
        worst = n[off]
        flag(np.any(off, axis=-1),
             f"normals: expected unit vectors (|n| = 1 within {NORMAL_TOL:g}), got norms from "
             f"{worst.min():.6g} to {worst.max():.6g}; pass n / |n|")
    ks = np.asarray(leaves["contact_stiffness"])
    flag(np.any(ks < 0, axis=(-2, -1)), "contact_stiffness: negative values")
    for name in ("Kq", "Kz"):
        K = np.asarray(leaves[name])
        if K.shape[-1] == 0:
            continue
        scale = np.max(np.abs(K), axis=(-2, -1))
        asym = np.max(np.abs(K - np.swapaxes(K, -1, -2)), axis=(-2, -1))
        flag(asym > SYMMETRY_RTOL * scale, f"{name}: not symmetric")
        finite = np.all(np.isfinite(K), axis=(-2, -1))
        Kf = np.where(finite[..., None, None], K, np.eye(K.shape[-1]))
        eig = np.linalg.eigvalsh(0.5 * (Kf + np.swapaxes(Kf, -1, -2)))
        pd = eig[..., 0] > 0
        flag(~pd, f"{name}: not positive definite")
    return reasons


def validate(grasp) -> str | np.ndarray:
    """The first value problem found, "" if none: a ``str`` for an unbatched grasp, an
    object array of ``str`` (the grasp's batch shape) for a batch.

    Checks: finite values; unit normals (|n| = 1 within ``NORMAL_TOL``); contact stiffness
    >= 0; Kq and Kz symmetric and positive definite. Shapes are checked by
    :func:`jaxgrasp.make_grasp`, parameters by the measures.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> g = hands.paradigmatic().grasp(hands.reference_contacts(3))
      >>> jaxgrasp.validate(g)
      ''
      >>> jaxgrasp.validate(g.replace(normals=2 * g.normals))[:24]
      'normals: expected unit v'
    """
    leaves = {k: getattr(grasp, k) for k in ("points", "normals", "center", "J", "S",
                                             "contact_stiffness", "Kq", "Kz", "w")}
    batch = tuple(grasp.batch_shape)
    reasons = batch_reasons(leaves, batch)
    return str(reasons.item()) if not batch else reasons
