"""The paradigmatic anthropomorphic hand of SynGrasp, with the Santello synergies."""

from __future__ import annotations

import functools

import numpy as np

from jaxgrasp.hands import _paradigmatic_data as data
import jax.numpy as jnp

from jaxgrasp.hands._serial import Finger, Hand

# columns of the Santello synergy matrix: the most synergies paradigmatic() offers
N_SYNERGIES = int(np.shape(data.SANTELLO_SYNERGIES)[1])


@functools.lru_cache(maxsize=None)
def paradigmatic() -> Hand:
    """Return the 21-joint paradigmatic hand (virtual wrist + 5 fingers x 4 DH joints).

    Lengths in mm. Joint order ``[wrist, thumb(4), index(4), middle(4), ring(4), little(4)]``;
    the default posture is ``[0, Santello mean posture]`` and the synergy matrix has a zero
    wrist row. Data: SynGrasp 2.2 ``SGparadigmatic``; synergies: Santello et al. 1998.

    Example:
      >>> from jaxgrasp import hands
      >>> hands.paradigmatic().nq
      21
    """
    wrist = Finger.from_axes(np.eye(4)[None], [[0.0, 0.0, 1.0]], np.zeros(3), name="wrist")
    fingers = [Finger.from_dh(np.array(d, dtype=np.float64), base=np.array(b, dtype=np.float64),
                              name=n)
               for n, b, d in zip(data.FINGER_NAMES, data.FINGER_BASES, data.FINGER_DH)]
    S = np.array(data.SANTELLO_SYNERGIES, dtype=np.float64)
    return Hand.make(
        fingers, wrist=wrist, name="paradigmatic",
        synergies=jnp.asarray(np.vstack([np.zeros((1, S.shape[1])), S])),
        q0=jnp.asarray(np.concatenate([[0.0], data.SANTELLO_MEAN_POSTURE])),
        driven=np.arange(1 + S.shape[0]) > 0,  # every finger joint, not the virtual wrist
    )


# The reference grasps of SynGrasp's PGR study (Pozzi et al. 2017, Sec. IV): (finger, link, t).
_TIP = [(f, 4, 0.5) for f in range(1, 6)]
REFERENCE_CONTACTS = {
    3: _TIP[:3],
    4: _TIP[:4],
    5: _TIP[:5],
    6: [(f, 3, 0.5) for f in (1, 2, 3)] + [(f, 4, 0.5) for f in (1, 2, 3)],
    8: [(f, 2, 0.0) for f in (1, 2, 3, 4)] + [(f, 4, 0.7) for f in (1, 2, 3, 4)],
    9: [(f, l, 0.5) for l in (2, 3, 4) for f in (1, 2, 3)],
    10: [(f, 2, 0.0) for f in range(1, 6)] + [(f, 4, 0.7) for f in range(1, 6)],
    12: [(f, l, 0.5) for l in (2, 3, 4) for f in (1, 2, 3, 4)],
    15: [(f, l, 0.5) for l in (2, 3, 4) for f in range(1, 6)],
}


def reference_contacts(nc: int) -> list[tuple[int, int, float]]:
    """Return the (finger, link, t) list of the paradigmatic reference grasp with nc contacts.

    Available nc: 3, 4, 5, 6 (fingertip / two-phalanx grasps) and 8, 9, 10, 12, 15 (power
    grasps), as in SynGrasp's PGR scripts.
    """
    if nc not in REFERENCE_CONTACTS:
        raise ValueError(f"nc: expected one of {sorted(REFERENCE_CONTACTS)}, got {nc!r}")
    return list(REFERENCE_CONTACTS[nc])
