"""The PGR of a batch of grasps: its configurations, the two compiled search programs
(candidates, sweeps over the bound bands, devices) and the re-solve of the best.

``quality.pgr`` runs these stages in order, each once (docs/architecture.md):

1. check (``_checks``): the arguments, the contact mask included;
2. prepare (``_prepare.flatten``): one leading batch axis, the padding filled (a ``Flat``);
3. configurations (:func:`configuration_set`): the method's candidates, a
   :class:`ConfigurationSet` (H1's come from the forces of the PCR, run here);
4. program (:func:`best_configuration`): a search program returns each grasp's best
   configuration and its counts (:class:`Searched`), the program of one configuration per
   grasp (``_configuration.quality_batched``, the PCR's program for the same batch)
   re-solves the best ones differentiably, and :func:`searched_result` joins the two;
5. result (``_result.unflatten``): the caller's batch shape restored.

Two programs instead of one: the search program does not contain a second Newton solver (a
third of its compile time), and the re-solve is shared with the PCR (and with H1, which
starts from the PCR)."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxgrasp._batching import BLOCK
from jaxgrasp._cache import stored_program
from jaxgrasp._configuration import run_batched
from jaxgrasp._params import QualityParams
from jaxgrasp._prepare import Flat, Prepared, prepare, with_inverse_stiffness
from jaxgrasp._result import QualityResult, doubted
from jaxgrasp._search import (
    BAND_MIN, FIRST_ROUND, N_BANDS, SOLVE_CHUNK, SUB_SOLVE_CHUNK, Band, Bounds, Candidates,
    Found, SearchOptions, bands, least_bounds, merge, search,
)
from jaxgrasp._sharding import per_device, placed
from jaxgrasp._states import (
    DETACHED, SLIDING, convention_code, decode_free, h1_free_contacts, h2_configurations,
)


#: a single grasp's search over at most this many chunks of candidates is short (see
#: :func:`single_solve_chunk`; measured in docs/performance.md)
SHORT_SEARCH = 16


class Searched(NamedTuple):
    """Each grasp's search (every field (n, ...) for n grasps): its best configuration
    ``states`` (nc,) (the first candidate when none was solved), the counts of
    :class:`QualityResult`, and ``in_doubt``: whether an unconverged candidate could still
    reach the best value."""

    states: jax.Array
    n_configurations: jax.Array
    n_solved: jax.Array
    n_feasible: jax.Array
    n_unconverged: jax.Array
    in_doubt: jax.Array


@jax.jit
def searched_result(res: QualityResult, found: Searched) -> QualityResult:
    """The PGR result: ``res``, the re-solve of the best configurations (one per grasp),
    with the search's counts; CONVERGED becomes UNCONVERGED_CANDIDATES where in doubt."""
    return dataclasses.replace(res, status=doubted(res.status, found.in_doubt),
                               n_configurations=found.n_configurations,
                               n_solved=found.n_solved, n_feasible=found.n_feasible,
                               n_unconverged=found.n_unconverged)


def candidates(nc, table, free, mask) -> Candidates:
    """The candidates of the grasps of a batch: ``table`` rows, or 3^m over each grasp's
    ``free`` contacts (the others sliding).

    Padded contacts (``mask`` False) are detached in every candidate: a table row that
    attaches or slides one is replaced by the all-detached configuration (infeasible, never
    solved) and not counted, so a padded grasp has the candidates of the unpadded one.
    """
    n = mask.shape[0]
    if table is not None:
        valid = jnp.all(mask[:, None, :] | (table[None] == DETACHED), axis=2)  # (n, rows)
        idle = jnp.full((nc,), DETACHED, jnp.int32)
        span = jnp.full((n,), table.shape[0], jnp.int64)
        return Candidates(gen=lambda g, i: jnp.where(valid[g, i], table[i], idle), span=span,
                          count=jnp.sum(valid, axis=1).astype(jnp.int64))
    fixed = jnp.where(mask, SLIDING, DETACHED).astype(jnp.int32)
    free = free & mask
    count = jnp.int64(3) ** jnp.sum(free, axis=1).astype(jnp.int64)
    return Candidates(gen=lambda g, i: decode_free(i, free[g], fixed[g]), span=count,
                      count=count)


def single_solve_chunk(nc: int, table, chunk: int) -> int:
    """Configurations per Newton batch of a single grasp's search (``SearchOptions``).

    A short search (at most ``SHORT_SEARCH`` chunks of candidates: ``table``'s rows, or
    3^nc) spends most of its rounds in the small first ones (``FIRST_ROUND``, doubling), so
    it solves them in batches of ``BLOCK``; a long one solves each round's buffer whole
    (one Newton pool per round: its tail of slow problems paid once per chunk).
    """
    n_candidates = table.shape[0] if table is not None else 3**nc
    return min(BLOCK, chunk) if n_candidates <= SHORT_SEARCH * chunk else chunk


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SearchInputs:
    """What every sweep of a batch's search reads (each device a whole copy): the prepared
    grasps (leading axis n) and their :class:`jaxgrasp._search.Bounds`, the params, and
    what :func:`candidates` makes the candidates of (``table`` None: 3^m over ``free``)."""

    pre: Prepared
    bounds: Bounds
    params: QualityParams
    free: jax.Array  # (n, nc)
    mask: jax.Array  # (n, nc)
    table: jax.Array | None  # (rows, nc)


def pgr_batch(grasp, params, convention, chunk, table, free, mask, prune, n_dev,
              n_active=None) -> Searched:
    """Best configuration of each grasp of a batch, the candidates split over n_dev devices.

    The sweeps (bands of the V bound) run one after the other; in each, every device
    searches its share of the candidates from the best found so far, and the devices'
    results are merged between sweeps.
    """
    nc = grasp.points.shape[-2]
    n = grasp.points.shape[0]
    found = Found.nothing(n)
    inputs = search_inputs(grasp, params, convention, table, free, mask, n_active)
    opts = SearchOptions(
        chunk=chunk, prune=prune,
        solve_chunk=(single_solve_chunk(nc, table, chunk) if n == 1 else
                     min(n * chunk, SOLVE_CHUNK if n_active is None else SUB_SOLVE_CHUNK)),
        n_active=n_active,
        # H2's dual bound needs a best value first: worth it only past the first round
        dual_bound=(prune and n_active is not None and table is not None
                    and table.shape[0] > FIRST_ROUND))
    found = lax.fori_loop(0, N_BANDS, _band_step(inputs, opts, n_dev), found)

    cands = candidates(mask.shape[-1], table, free, mask)
    best = jax.vmap(cands.gen)(jnp.arange(n), jnp.where(found.n_solved > 0, found.best_i, 0))
    return Searched(states=best, n_configurations=cands.count, n_solved=found.n_solved,
                    n_feasible=found.n_feas, n_unconverged=found.n_unconv,
                    in_doubt=found.unconv_ub >= found.best_v)


def search_inputs(grasp, params, convention, table, free, mask, n_active) -> SearchInputs:
    """The :class:`SearchInputs` of a batch of grasps, prepared once for all the sweeps."""
    n = grasp.points.shape[0]
    # the search is not differentiated (the gradient of PGR is that of its best
    # configuration, the states held fixed: the re-solve's)
    grasp, params = lax.stop_gradient((grasp, params))
    # per-state tables pay off only when every candidate shares them (one grasp)
    pre = jax.vmap(lambda g, p: prepare(g, p, convention, tables=n == 1))(grasp, params)
    if n_active is not None and n > 1:
        pre = with_inverse_stiffness(pre)
    return SearchInputs(pre=pre, bounds=jax.vmap(least_bounds)(pre), params=params,
                        free=free, mask=mask, table=table)


def sweep_band(inputs: SearchInputs, opts: SearchOptions, b, found: Found, part,
               n_parts: int) -> Found:
    """``found`` after the sweep of band ``b`` over part ``part`` of ``n_parts`` of the
    candidates (:func:`jaxgrasp._search.search`)."""
    cands = candidates(inputs.mask.shape[-1], inputs.table, inputs.free, inputs.mask)
    edges = jax.vmap(lambda bd, c: bands(bd, c, BAND_MIN))(inputs.bounds, cands.count)
    return search(inputs.pre, inputs.bounds, inputs.params, cands,
                  Band(edges[:, b], edges[:, b + 1]), found, opts, part, n_parts)


def _band_step(inputs: SearchInputs, opts: SearchOptions, n_dev: int):
    """The loop body over the bands, ``(b, found) -> found``: band b's sweep on ``n_dev``
    devices, each searching its share and the devices' results merged (counts add up)."""
    if n_dev == 1:
        return lambda b, found: sweep_band(inputs, opts, b, found, 0, 1)
    # everything the devices use is an argument (``per_device``)
    sharded = per_device(lambda d, fd, b, sh: sweep_band(sh, opts, b, fd, d, n_dev), n_dev,
                         (True, False, False, False))

    def step(b, found):
        zero = jnp.zeros_like(found.n_solved)
        fresh = found._replace(n_solved=zero, n_feas=zero, n_unconv=zero)
        merged = jax.vmap(merge, in_axes=1)(sharded(jnp.arange(n_dev), fresh, b, inputs))
        return merged._replace(n_solved=found.n_solved + merged.n_solved,
                               n_feas=found.n_feas + merged.n_feas,
                               n_unconv=found.n_unconv + merged.n_unconv)

    return step


@functools.partial(jax.jit,
                   static_argnames=("chunk", "prune", "n_dev", "n_active"))
def pgr_table(grasp, params, table, mask, convention, chunk, prune, n_dev, n_active=None):
    """The search over the rows of ``table``; ``n_active``: the most non-detached contacts of
    a row (H2: h), or None."""
    free = jnp.zeros(grasp.points.shape[:2], bool)
    return pgr_batch(grasp, params, convention, chunk, table, free, mask, prune, n_dev,
                     n_active)


@functools.partial(jax.jit, static_argnames=("chunk", "prune", "n_dev"))
def pgr_enumerate(grasp, params, free, mask, convention, chunk, prune, n_dev):
    """The search over 3^m configurations of each grasp's ``free`` contacts: exact (all
    free) and H1 (free from the PCR forces) share this compiled program."""
    return pgr_batch(grasp, params, convention, chunk, None, free, mask, prune, n_dev)


@dataclasses.dataclass(frozen=True)
class ConfigurationSet:
    """The candidates of a PGR method for a batch of n grasps, as the search programs take
    them: H2's ``table`` (rows, nc), or the 3^m configurations of each grasp's ``free``
    contacts (n, nc) (exact: all of them; H1: those the PCR's forces leave free)."""

    table: jax.Array | None
    free: jax.Array | None
    n_active: int | None  # H2's h below nc: each candidate is solved on its h contacts


def configuration_set(flat: Flat, method: str, h: int, eta_deg: float, convention: str,
                      n_dev: int) -> ConfigurationSet:
    """The :class:`ConfigurationSet` of ``method`` ("exact", "h1", "h2") for the flattened
    grasps; H1 runs the PCR (the program of one configuration per grasp) for its forces."""
    n, nc = flat.mask.shape
    if method == "h2":
        # each H2 candidate is solved on its h attached contacts (the others are detached)
        return ConfigurationSet(table=jnp.asarray(h2_configurations(nc, h)), free=None,
                                n_active=h if h < nc else None)
    if method == "exact":
        return ConfigurationSet(table=None, free=jnp.ones((n, nc), bool), n_active=None)
    pcr_res = run_batched(flat.grasp, flat.params, flat.attached, convention_code(convention),
                          1024, n_dev)
    lam = pcr_res.lam.reshape(n, nc, 3)
    free = _uncommitted(h1_free_contacts(lam, flat.grasp.normals, flat.params.mu, convention,
                                         float(eta_deg)))
    return ConfigurationSet(table=None, free=free, n_active=None)


def best_configuration(flat: Flat, configs: ConfigurationSet, convention: str, chunk: int,
                       prune: bool, n_dev: int) -> QualityResult:
    """The PGR of the flattened grasps over ``configs``: the stored search program, then the
    best configurations re-solved differentiably (the PCR's program, chunk and all), joined
    by :func:`searched_result`. Committed inputs are put where the programs run."""
    code = convention_code(convention)
    nc = flat.mask.shape[1]
    if configs.table is not None:
        args = (flat.grasp, flat.params, configs.table, flat.mask, code)
        found = stored_program(pgr_table, placed(args, n_dev),
                               chunk=min(chunk, configs.table.shape[0]), prune=prune,
                               n_dev=n_dev, n_active=configs.n_active)
    else:
        args = (flat.grasp, flat.params, configs.free, flat.mask, code)
        found = stored_program(pgr_enumerate, placed(args, n_dev), chunk=min(chunk, 3**nc),
                               prune=prune, n_dev=n_dev)
    found = _uncommitted(found)
    res = run_batched(flat.grasp, flat.params, found.states, code, 1024, n_dev)
    return searched_result(res, found)


def _uncommitted(x):
    """A program's outputs (a pytree) as fresh inputs for the next program: an output may be
    sharded over the devices (or committed to one); uncommitted, like the inputs of a direct
    call, the next program is the one compiled for those (H1 shares the exact search's,
    PGR's re-solve the PCR's). Traced values (under jit, grad, vmap) pass through."""
    def one(a):
        return a if isinstance(a, jax.core.Tracer) else jnp.asarray(jax.device_get(a))
    return jax.tree_util.tree_map(one, x)
