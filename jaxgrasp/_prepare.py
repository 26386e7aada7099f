"""A grasp made ready for its configurations: flattening, padding and stand-ins.

The prepare stage of the measures (after the checks of ``_checks``, before the
configurations and the programs; docs/architecture.md): :func:`flatten` gives a batch of
checked arguments one leading axis (a :class:`Flat`), and inside the programs
:func:`prepare` computes what all the configurations of a grasp share.

This module owns padding: :func:`fill_padding` gives padded contacts (mask False) the one
set of harmless stand-in data, for the engine (:func:`flatten`) and the databases alike, and
:func:`prepare` replaces a whole non-finite or invalid grasp by a stand-in. What a padded
contact or a stand-in grasp held never reaches a result or a derivative.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._batching import blocked_map
from jaxgrasp._forces import state_tables
from jaxgrasp._grasp import PAD_NORMAL, Grasp, contact_frames, grasp_matrix
from jaxgrasp._linalg import spd_solve_many_batched
from jaxgrasp._params import QualityParams
from jaxgrasp._states import all_attached, selection_bases
from jaxgrasp._validate import ENGINE_RTOL


def fill_padding(mask, points, normals, J, center, contact_stiffness=None):
    """``(points, normals, J, contact_stiffness)`` with the padded contacts (``mask`` False,
    (..., nc)) replaced: the point at the centre, the normal ``PAD_NORMAL``, zero Jacobian
    rows, unit stiffness (``contact_stiffness`` None: returned None). Arrays of a grasp or of
    a database, (..., nc, 3), (..., 3 nc, nq), (..., 3)."""
    mask = jnp.asarray(mask)
    real = mask[..., None]
    points = jnp.where(real, points, jnp.asarray(center)[..., None, :])
    normals = jnp.where(real, normals, jnp.asarray(PAD_NORMAL))
    J = jnp.where(jnp.repeat(mask, 3, axis=-1)[..., None], J, 0.0)
    if contact_stiffness is not None:
        stiff = jnp.broadcast_to(contact_stiffness, mask.shape + (3,))
        contact_stiffness = jnp.where(real, stiff, 1.0)
    return points, normals, J, contact_stiffness


def stack(grasps, nc: int | None = None) -> tuple[Grasp, jax.Array]:
    """``(grasp, mask)``: unbatched grasps of any contact counts as one batch (leading axis),
    each padded to ``nc`` contacts (default the largest) with :func:`fill_padding`'s
    stand-ins; ``mask`` (n, nc) is False on the padding. Pass it as ``contact_mask`` and each
    grasp's result is that of the grasp alone. All the grasps need the same nq and nz.

    Example:
      >>> import jaxgrasp
      >>> from jaxgrasp import hands
      >>> h = hands.paradigmatic()
      >>> g, mask = jaxgrasp.stack([h.grasp(hands.reference_contacts(nc)) for nc in (3, 4)])
      >>> g.batch_shape, mask.sum(axis=1).tolist()
      ((2,), [3, 4])
    """
    grasps = list(grasps)
    if not grasps:
        raise ValueError("grasps: expected at least one Grasp")
    if not all(isinstance(g, Grasp) for g in grasps):
        raise TypeError("grasps: expected jaxgrasp.Grasp objects")
    nc = max(g.nc for g in grasps) if nc is None else int(nc)
    nq, nz = grasps[0].nq, grasps[0].nz
    for i, g in enumerate(grasps):
        if g.batch_shape or g.nq != nq or g.nz != nz or g.nc > nc:
            raise ValueError(f"grasps[{i}]: expected an unbatched grasp with nq={nq}, nz={nz} "
                             f"and nc <= {nc}, got batch shape {g.batch_shape}, nq={g.nq}, "
                             f"nz={g.nz}, nc={g.nc}")

    def pad(x, rows):  # x padded with zero rows to ``rows`` along its first axis
        return jnp.concatenate([x, jnp.zeros((rows - x.shape[0],) + x.shape[1:], x.dtype)])

    mask = jnp.asarray(np.arange(nc)[None, :] < np.array([g.nc for g in grasps])[:, None])
    many = lambda f: jnp.stack([f(g) for g in grasps])  # noqa: E731
    points, normals, J, stiff = fill_padding(
        mask, many(lambda g: pad(g.points, nc)), many(lambda g: pad(g.normals, nc)),
        many(lambda g: pad(g.J, 3 * nc)), many(lambda g: g.center),
        many(lambda g: pad(jnp.broadcast_to(g.contact_stiffness, (g.nc, 3)), nc)))
    return Grasp(points=points, normals=normals, center=many(lambda g: g.center), J=J,
                 S=many(lambda g: g.S), contact_stiffness=stiff, Kq=many(lambda g: g.Kq),
                 Kz=many(lambda g: g.Kz), w=many(lambda g: g.w)), mask


class Flat(NamedTuple):
    """A batch of checked grasps with one leading axis (n grasps), as the programs take it."""

    grasp: Grasp  # leading axis n; padded contacts hold fill_padding's stand-ins
    params: QualityParams  # mu, fmin, fmax, k per contact, (n, nc) each
    batch: tuple  # the caller's batch shape (``_result.unflatten`` restores it)
    mask: jax.Array  # (n, nc) bool, False on padded contacts
    attached: jax.Array  # (n, nc) the PCR's configuration: real contacts attached


def flatten(grasp: Grasp, params: QualityParams, contact_mask=None) -> Flat:
    """The :class:`Flat` batch of a checked grasp; ``contact_mask``: None (every contact
    real) or booleans of shape ``batch + (nc,)`` (``_checks.check_mask``'s).

    For one grasp this is one compiled program, not a dispatch per reshape and broadcast; a
    batch's is not (a program's outputs are new arrays: 20,000 grasps' copies cost more than
    the dispatches)."""
    if grasp.batch_shape:
        return _flatten(grasp, params, contact_mask)
    return _flatten_one(grasp, params, contact_mask)


def _flatten(grasp: Grasp, params: QualityParams, contact_mask) -> Flat:
    batch = grasp.batch_shape
    nc = grasp.nc
    n = int(np.prod(batch)) if batch else 1
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[len(batch):]), grasp)
    per = lambda x: jnp.broadcast_to(jnp.asarray(x), batch + (nc,)).reshape(n, nc)  # noqa: E731
    fparams = params.replace(mu=per(params.mu), fmin=per(params.fmin), fmax=per(params.fmax),
                             k=per(params.k))
    if contact_mask is None:
        mask = jnp.ones((n, nc), bool)
    else:
        mask = jnp.reshape(contact_mask, (n, nc))
        points, normals, J, stiff = fill_padding(mask, flat.points, flat.normals, flat.J,
                                                 flat.center, flat.contact_stiffness)
        flat = flat.replace(points=points, normals=normals, J=J, contact_stiffness=stiff)
    return Flat(flat, fparams, batch, mask, all_attached(mask))


@jax.jit
def _flatten_one(grasp, params, contact_mask):
    return _flatten(grasp, params, contact_mask)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Prepared:
    """Everything of a grasp that all its configurations share."""

    G_blocks: jax.Array  # (6, nc, 3)
    J_blocks: jax.Array  # (nc, 3, nq)
    Kq: jax.Array
    KqS: jax.Array
    # Kq^-1 where configurations are solved in contact space (H2's sub-problems of a batch,
    # see CONTACT_SPACE_FRACTION), else None
    Kinv: jax.Array | None
    S: jax.Array
    w: jax.Array
    B: jax.Array  # (nc, 3, 3, 3)
    kc: jax.Array  # (nc, 3, 3)
    nu: jax.Array  # (nc, 3, 3)
    mask: jax.Array  # (nc, 3, 3)
    tables: jax.Array | None  # (nc, 2, width): state_tables
    mu: jax.Array  # (nc,)
    fmin: jax.Array
    fmax: jax.Array
    k: jax.Array
    normals: jax.Array  # (nc, 3), for the dual bound
    standin: jax.Array  # bool: non-finite or invalid input, computed as a stand-in
    invalid: jax.Array  # bool: finite but invalid input (status INVALID)


def prepare(grasp: Grasp, params: QualityParams, convention,
            tables: bool = True) -> Prepared:
    """What all configurations of a grasp share; ``convention``: a name or its
    ``_states.convention_code`` (the compiled programs pass the code, traced);
    ``tables``: the per-state product tables (worth it for a search over many
    configurations, not for one configuration)."""
    nc, nq = grasp.nc, grasp.nq
    per = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float64), (nc,))  # noqa: E731
    leaves = [grasp.points, grasp.normals, grasp.center, grasp.J, grasp.S,
              grasp.contact_stiffness, grasp.Kq, grasp.Kz, grasp.w]
    nonfinite = ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    # values that make the model meaningless, gross violations only (ENGINE_RTOL; the strict
    # checks, positive definiteness included, are jaxgrasp.validate's, on the host)
    norms = jnp.sqrt(jnp.sum(grasp.normals**2, -1))
    Kq_scale = jnp.max(jnp.abs(grasp.Kq))
    invalid = (jnp.any(jnp.abs(norms - 1.0) > ENGINE_RTOL)
               | jnp.any(grasp.contact_stiffness < 0)
               | (jnp.max(jnp.abs(grasp.Kq - grasp.Kq.T)) > ENGINE_RTOL * Kq_scale)
               | jnp.any(jnp.diagonal(grasp.Kq) <= 0))
    invalid = invalid & ~nonfinite
    standin = nonfinite | invalid
    # a non-finite grasp is computed as a harmless stand-in (its result is NaN, status
    # NONFINITE), so that no NaN reaches the derivatives of anything it shares with others
    grasp = jax.tree_util.tree_map(
        lambda x, d: jnp.where(standin, d, x), grasp,
        Grasp(points=jnp.zeros_like(grasp.points),
              normals=jnp.zeros_like(grasp.normals).at[:, 2].set(1.0),
              center=jnp.zeros_like(grasp.center), J=jnp.zeros_like(grasp.J),
              S=jnp.zeros_like(grasp.S), contact_stiffness=jnp.ones_like(grasp.contact_stiffness),
              Kq=jnp.eye(nq), Kz=jnp.eye(grasp.Kz.shape[-1]), w=jnp.zeros_like(grasp.w)))
    G = grasp_matrix(grasp.points, grasp.center)
    B, kc, nu, mask = selection_bases(
        grasp.normals, contact_frames(grasp.normals), grasp.contact_stiffness, convention
    )
    return Prepared(
        G_blocks=G.reshape(6, nc, 3), J_blocks=grasp.J.reshape(nc, 3, nq), Kq=grasp.Kq,
        KqS=grasp.Kq @ grasp.S, Kinv=None, S=grasp.S,
        w=grasp.w, B=B, kc=kc, nu=nu, mask=mask,
        tables=(state_tables(G.reshape(6, nc, 3), grasp.J.reshape(nc, 3, nq), B, kc, mask)
                if tables else None),
        mu=per(params.mu), fmin=per(params.fmin), fmax=per(params.fmax), k=per(params.k),
        normals=grasp.normals, standin=standin, invalid=invalid,
    )


def with_inverse_stiffness(pre: Prepared) -> Prepared:
    """A batch of prepared grasps (n leading) with ``Kinv``, so that their small
    configurations are solved in contact space; the n systems are eliminated together
    (batch last: computed per grasp under ``vmap`` it cost about as much as it saves)."""
    eye = jnp.eye(pre.Kq.shape[-1], dtype=pre.Kq.dtype)
    Kinv = blocked_map(
        lambda Kq: spd_solve_many_batched(Kq, jnp.broadcast_to(eye, Kq.shape)), pre.Kq)
    return dataclasses.replace(pre, Kinv=Kinv)


def take_restricted(pre: Prepared, g, idx) -> Prepared:
    """Per row r, the prepared grasp ``g[r]`` of a batch (no tables) with its contacts
    ``idx[r]`` (m, h) only: one gather of just those contacts, not of the whole grasp
    and then of its contacts."""
    at = (g[:, None], idx)
    per_contact = {name: getattr(pre, name)[at] for name in (
        "J_blocks", "B", "kc", "nu", "mask", "mu", "fmin", "fmax", "k", "normals")}
    return dataclasses.replace(
        pre, G_blocks=jnp.moveaxis(pre.G_blocks[g[:, None], :, idx], 2, 1), Kq=pre.Kq[g],
        KqS=pre.KqS[g], Kinv=None if pre.Kinv is None else pre.Kinv[g], S=pre.S[g],
        w=pre.w[g], standin=pre.standin[g], invalid=pre.invalid[g], **per_contact)
