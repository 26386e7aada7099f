"""Contact-state configurations as fixed-shape arrays.

Each contact is attached (1: the whole force, three components), sliding (2: the normal
force only) or detached (3: no force). A configuration is an (nc,) integer array of states;
the force components each state transmits are given by a selection basis per contact, so
every configuration of a grasp has the same array shapes.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax.numpy as jnp
import numpy as np

ATTACHED, SLIDING, DETACHED = 1, 2, 3
CONVENTIONS = ("paper", "syngrasp")


def convention_code(convention: str) -> np.int32:
    """``convention`` as program data (0 paper, 1 syngrasp): the compiled programs take it as
    an argument, so both conventions share one program."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    return np.int32(CONVENTIONS.index(convention))


def selection_bases(normals, frames, stiffness, convention):
    """Per contact and state: force basis, stiffness and normal in that basis.

    The reduced force of contact i in state s is ``f_i`` (3,), its world force
    ``B[i, s] @ f_i`` and its normal component ``nu[i, s] @ f_i``; unused components have a
    zero column in ``B`` and ``mask`` False.

    ``convention="paper"``: attached keeps the contact-frame components ``(n, t, o)`` with
    stiffness ``(k_n, k_t, k_t')``; sliding keeps the component along the true normal n.
    ``convention="syngrasp"`` (SynGrasp 2.2): attached keeps the world components (x, y, z)
    with stiffness ``(k_t, k_t', k_n)`` along the world axes; sliding keeps the world z
    component, which the cost then reads as the normal force.

    Args:
      normals: (nc, 3) unit normals. frames: (nc, 3, 3) contact frames [n, t, o].
      stiffness: (nc, 3) contact stiffness (tangential, tangential, normal).
      convention: "paper" or "syngrasp", or its :func:`convention_code` (traced or not):
        both sets of bases are built and the convention's is selected, element by element.

    Returns:
      B: (nc, 3, 3, 3) [contact, state-1, world axis, component]; k: (nc, 3, 3) stiffness of
      each component; nu: (nc, 3, 3) normal direction in component coordinates;
      mask: (nc, 3, 3) bool, component used.
    """
    if isinstance(convention, str):
        convention = convention_code(convention)
    world = jnp.asarray(convention) == CONVENTIONS.index("syngrasp")
    nc = normals.shape[0]
    kt, ko, kn = stiffness[:, 0], stiffness[:, 1], stiffness[:, 2]
    zeros3 = jnp.zeros((nc, 3, 3))
    e0 = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0]), (nc, 3))
    B_att = jnp.where(world, jnp.broadcast_to(jnp.eye(3), (nc, 3, 3)), frames)
    k_att = jnp.where(world, jnp.stack([kt, ko, kn], -1), jnp.stack([kn, kt, ko], -1))
    nu_att = jnp.where(world, normals, e0)
    B_sl = jnp.where(world,
                     jnp.broadcast_to(jnp.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0]]), (nc, 3, 3)),
                     frames * jnp.array([1.0, 0.0, 0.0]))
    k_sl = jnp.stack([kn, jnp.zeros(nc), jnp.zeros(nc)], -1)
    B = jnp.stack([B_att, B_sl, zeros3], 1)
    k = jnp.stack([k_att, k_sl, jnp.zeros((nc, 3))], 1)
    nu = jnp.stack([nu_att, e0, jnp.zeros((nc, 3))], 1)
    mask = jnp.array([[True, True, True], [True, False, False], [False, False, False]])
    mask = jnp.broadcast_to(mask, (nc, 3, 3))
    return B, k, nu, mask


def decode_free(index, free, fixed_states):
    """Return the states (nc,) of candidate ``index`` among 3^m configurations.

    The m contacts with ``free`` True run over {1, 2, 3} in lexicographic order, the first free
    contact the most significant digit (MATLAB ``permn([1 2 3], m)`` order); the others keep
    ``fixed_states``. With every contact free this enumerates all 3^nc configurations.

    Args:
      index: integer scalar in [0, 3^m).
      free: (nc,) bool. fixed_states: (nc,) int.
    """
    free = free.astype(jnp.int64)
    m = jnp.sum(free)
    rank = jnp.cumsum(free) - 1
    power = jnp.where(free > 0, 3 ** jnp.clip(m - 1 - rank, 0, None), 1)
    digit = (index // power) % 3
    return jnp.where(free > 0, digit + 1, fixed_states).astype(jnp.int32)


@functools.lru_cache(maxsize=64)
def h2_configurations(nc: int, h: int) -> np.ndarray:
    """(C(nc, h), nc) configurations with h attached contacts and the rest detached.

    Subsets in lexicographic order (MATLAB ``nchoosek`` order), as SynGrasp's H2. Built once
    per (nc, h) and shared: the array is read-only.
    """
    rows = np.full((math.comb(nc, h), nc), DETACHED, dtype=np.int32)
    for r, subset in enumerate(itertools.combinations(range(nc), h)):
        rows[r, list(subset)] = ATTACHED
    rows.setflags(write=False)
    return rows


def h1_free_contacts(lam, normals, mu, convention: str, eta_deg: float):
    """Contacts that H1 leaves free; the others are fixed sliding (Pozzi et al. 2017, III-C).

    A contact is fixed sliding when its PCR force ``lam_i`` makes an angle beta with the
    normal such that ``phi - beta < eta`` (phi = atan mu: within eta of the friction-cone
    boundary); SynGrasp 2.2 also fixes ``beta < eta``. A zero force leaves the contact free.

    Args:
      lam: (..., nc, 3) PCR forces. normals: (..., nc, 3). mu: broadcastable to (..., nc).
    """
    norm = jnp.linalg.norm(lam, axis=-1)
    cosb = jnp.sum(lam * normals, -1) / jnp.where(norm > 0, norm, 1.0)
    beta = jnp.degrees(jnp.arccos(jnp.clip(cosb, -1.0, 1.0)))
    phi = jnp.degrees(jnp.arctan(mu))
    sliding = (phi - beta < eta_deg) & (norm > 0)
    if convention == "syngrasp":
        sliding = sliding | ((beta < eta_deg) & (norm > 0))
    return ~sliding


def all_attached(mask):
    """Every real contact attached, padded ones detached."""
    return jnp.where(mask, ATTACHED, DETACHED).astype(jnp.int32)


def active_first(states, h):
    """(m, h) the first h contacts of each configuration (m, nc) with its non-detached
    contacts first, both groups in index order: ``argsort(states == DETACHED, stable)[:, :h]``
    without the sort, which costs several times more per configuration."""
    active = states != DETACHED
    n_act = jnp.sum(active, axis=1, keepdims=True)
    c_act, c_det = jnp.cumsum(active, axis=1), jnp.cumsum(~active, axis=1)
    cols = []
    for j in range(h):
        nth_active = jnp.argmax(active & (c_act == j + 1), axis=1)
        nth_detached = jnp.argmax(~active & (c_det == j + 1 - n_act), axis=1)
        cols.append(jnp.where(j < n_act[:, 0], nth_active, nth_detached))
    return jnp.stack(cols, axis=1)
