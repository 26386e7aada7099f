"""Close a hand on an object: the posture that puts chosen contacts on the object's surface."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp

from jaxgrasp.hands._serial import Hand


@dataclasses.dataclass(frozen=True)
class Closure:
    """Result of :func:`close_on`.

    Attributes:
      q: (nq,) posture found (within the joint limits).
      z: (nz,) synergy coordinates (``q = q_start + S z``) when closing along synergies, else
        ``None``.
      distances: (nc,) signed distance of each contact to the surface at q (negative inside).
      converged: max |distance| <= ``tol``.
      steps: iterations used.
    """

    q: jax.Array
    z: jax.Array | None
    distances: jax.Array
    converged: bool
    steps: int


def close_on(hand: Hand, obj, contacts: Sequence, *, q_start=None, synergies=None,
             tol: float = 1e-9, max_steps: int = 100, damping: float = 1e-3) -> Closure:
    """Move the hand until every contact lies on the object's surface.

    Solves ``min sum_i sdf(p_i(q))^2`` by Levenberg-Marquardt from ``q_start`` (default
    ``hand.q0``), keeping q within the joint limits (each step is clipped to them). With
    ``synergies`` (a count or an (nq, nz) matrix) the hand closes along its synergies,
    ``q = q_start + S z``, as an underactuated hand does; otherwise every joint is free.
    Several postures may put the contacts on the surface: the one found is the one reached
    from ``q_start``.

    Args:
      hand: the hand. obj: an object of ``jaxgrasp.objects``.
      contacts: the contacts that must touch, as for ``hand.grasp``.
      q_start: (nq,) start posture. synergies: closing directions (see above).
      tol: distance tolerance of convergence (same unit as the hand).
      max_steps: iteration bound. damping: initial Levenberg-Marquardt damping (relative).

    Returns:
      A :class:`Closure`; ``hand.grasp(contacts, q=c.q, obj=obj)`` is then the grasp.

    Example:
      >>> import numpy as np
      >>> from jaxgrasp import hands
      >>> arm = hands.fig1_arm()
      >>> c = hands.close_on(arm, hands.fig1_object(), [(1, l, 0.5) for l in (1, 2, 3, 4)],
      ...                    q_start=np.radians([0.0, 70.0, 70.0, 70.0]))
      >>> bool(c.converged), np.degrees(np.asarray(c.q)).round(3).tolist()
      (True, [0.0, 80.0, 80.0, 80.0])
    """
    if len(contacts) == 0:
        raise ValueError("contacts: expected at least one contact")
    q_start = jnp.asarray(hand.q0 if q_start is None else q_start, jnp.float64)
    if q_start.shape != (hand.nq,):
        raise ValueError(f"q_start: expected shape ({hand.nq},), got {q_start.shape}")
    hand.check_limits(q_start, "q_start")
    S = None if synergies is None else hand.synergies_from(synergies)
    checked = [hand.parse_contact(c) for c in contacts]
    lo, hi = hand.lower, hand.upper

    def posture(x):
        return jnp.clip(q_start + S @ x if S is not None else x, lo, hi)

    def residual(x):
        return obj.distance(hand.contact_points(posture(x), checked))

    x0 = jnp.zeros(S.shape[1]) if S is not None else q_start

    @jax.jit
    def step(x, lam):
        r = residual(x)
        Jr = jax.jacfwd(residual)(x)
        A = Jr.T @ Jr
        g = Jr.T @ r
        scale = jnp.maximum(jnp.max(jnp.diag(A)), 1e-30)
        dx = -jnp.linalg.solve(A + lam * scale * jnp.eye(A.shape[0]), g)
        x_new = x + dx
        if S is None:
            x_new = jnp.clip(x_new, lo, hi)
        r_new = residual(x_new)
        better = jnp.sum(r_new**2) < jnp.sum(r**2)
        return (jnp.where(better, x_new, x), jnp.where(better, lam * 0.3, lam * 10.0),
                jnp.max(jnp.abs(jnp.where(better, r_new, r))))

    x, lam = x0, jnp.asarray(damping)
    worst = float(jnp.max(jnp.abs(residual(x))))
    n = 0
    while worst > tol and n < max_steps:
        x, lam, w = step(x, lam)
        worst = float(w)
        n += 1
    q = posture(x)
    return Closure(q=q, z=x if S is not None else None,
                   distances=residual(x), converged=bool(worst <= tol), steps=n)
