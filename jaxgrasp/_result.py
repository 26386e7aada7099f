"""What the stages hand on: statuses, one configuration's :class:`Solution`, and the public
results (:class:`QualityResult`, :class:`SmoothResult`). The result stage of the measures,
the last (docs/architecture.md), is :func:`unflatten`: the caller's batch shape restored."""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Status(enum.IntEnum):
    """Per-problem outcome of a quality computation."""

    CONVERGED = 0  #: Newton converged; the value is the optimum of the model
    MAX_STEPS = 1  #: step bound reached before convergence
    NONFINITE = 2  #: a non-finite cost, gradient or input (bad grasp values)
    INFEASIBLE = 3  #: K^(1/2) G^T has rank < 6: quality 0 by definition, nothing solved
    STALLED = 4  #: the line search found no decrease before the convergence test passed
    UNCONVERGED_CANDIDATES = 5  #: PGR: some feasible candidate did not converge
    INVALID = 6  #: a zero or clearly non-unit normal, negative contact stiffness, or a Kq
    #: clearly not symmetric or with a non-positive diagonal (see ``jaxgrasp.validate``)
    INEXACT = 7  #: squeeze: the command reproduces the forces only to more than 1e-9


class Solution(NamedTuple):
    """One solved configuration (leaves batched like the configurations).

    ``value`` is ``1 / V*`` (0 when infeasible, NaN for a non-finite grasp), ``lam`` the
    (3 nc,) world-frame contact forces, ``decrement`` relative to ``|V*|``; ``feasible``:
    ``K^(1/2) G_C^T`` has rank 6 and the grasp is not a stand-in; ``good``: feasible and
    CONVERGED.
    """

    value: jax.Array
    lam: jax.Array
    y: jax.Array
    cost: jax.Array
    status: jax.Array
    n_steps: jax.Array
    decrement: jax.Array
    grad_norm: jax.Array
    feasible: jax.Array
    good: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QualityResult:
    """Result of :func:`pcr` or :func:`pgr` (leaves carry the grasp's batch axes).

    Attributes:
      value: PCR or PGR, ``1 / V*`` (0 for an infeasible configuration).
      states: (nc,) int contact states of the optimum, 1 attached, 2 sliding, 3 detached.
      lam: (3 nc,) world-frame contact forces at the optimum (zero on detached contacts);
        ``G lam = -w``.
      y: (nz,) optimal internal-force coordinates (in the orthonormal basis E).
      cost: V at the optimum.
      status: int, a :class:`Status` (0 = converged).
      n_steps: Newton steps of the returned optimum.
      decrement: ``delta^2 / (2 V)`` at the optimum, the relative optimality gap estimate.
      grad_norm: |dV/dy| at the optimum.
      n_configurations: configurations searched (1 for PCR).
      n_solved: of which solved; the others have fewer than six force components
        (infeasible) or a lower bound on V above the best V found (they cannot be better).
      n_feasible: solved and feasible (rank 6).
      n_unconverged: feasible configurations whose solve did not converge. The PGR keeps
        status CONVERGED only if none of them could reach the best value (see
        ``GAP_SAFETY``); otherwise it is UNCONVERGED_CANDIDATES.
    """

    value: jax.Array
    states: jax.Array
    lam: jax.Array
    y: jax.Array
    cost: jax.Array
    status: jax.Array
    n_steps: jax.Array
    decrement: jax.Array
    grad_norm: jax.Array
    n_configurations: jax.Array
    n_solved: jax.Array
    n_feasible: jax.Array
    n_unconverged: jax.Array

    @property
    def converged(self) -> jax.Array:
        """Whether the result is a certified optimum (status CONVERGED)."""
        return self.status == Status.CONVERGED


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SmoothResult:
    """Result of :func:`pgr_smooth` (leaves carry the grasp's batch axes).

    Attributes:
      value: ``T log sum_c exp(Q_c / T)`` over the feasible, converged configurations c
        (0 when there is none); ``max_c Q_c <= value <= max_c Q_c + T log n_used``.
      max_value: ``max_c Q_c`` over the same configurations: the PGR of the method.
      n_used: configurations in the sum (feasible and converged).
      n_unconverged: feasible configurations left out because their solve did not converge
        (the value is then not the model's; 0 in every test grasp).
    """

    value: jax.Array
    max_value: jax.Array
    n_used: jax.Array
    n_unconverged: jax.Array


@functools.partial(jax.jit, static_argnums=1)
def unflatten(res, batch: tuple):
    """A result with one leading axis (``_prepare.flatten``'s) with the batch shape
    ``batch`` restored, one compiled program."""
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), res)


def doubted(status, in_doubt):
    """``status`` with CONVERGED turned into UNCONVERGED_CANDIDATES where ``in_doubt`` (an
    unconverged candidate could still beat the best)."""
    return jnp.where((status == Status.CONVERGED) & in_doubt,
                     Status.UNCONVERGED_CANDIDATES, status).astype(jnp.int32)


def quality_result(sol: Solution, states, n_conf, n_solved, n_feas,
                   n_unconv) -> QualityResult:
    """The result of configurations ``states`` solved to ``sol``; CONVERGED becomes
    UNCONVERGED_CANDIDATES if any candidate did not converge (:func:`doubted`)."""
    return QualityResult(
        value=sol.value, states=states, lam=sol.lam, y=sol.y, cost=sol.cost,
        status=doubted(sol.status, n_unconv > 0), n_steps=sol.n_steps, decrement=sol.decrement,
        grad_norm=sol.grad_norm, n_configurations=n_conf, n_solved=n_solved,
        n_feasible=n_feas, n_unconverged=n_unconv,
    )


def single_result(sol: Solution, states) -> QualityResult:
    """The result of one solved configuration (PCR, ``configuration_quality``)."""
    feasible = sol.feasible.astype(jnp.int64)
    return quality_result(sol, states, jnp.int64(1), jnp.int64(1), feasible,
                          (sol.feasible & ~sol.good).astype(jnp.int64))


#: an unconverged candidate is taken as possibly better than the best when its value, raised
#: by this many times its relative decrement (the Newton estimate of its optimality gap),
#: reaches the best value
GAP_SAFETY = 10.0


def upper_estimate(sol: Solution):
    """Value a candidate could still reach: ``value / (1 - GAP_SAFETY * decrement)``."""
    room = 1.0 - GAP_SAFETY * sol.decrement
    ok = (room > 0) & jnp.isfinite(room)
    return jnp.where(ok, sol.value / jnp.where(ok, room, 1.0), jnp.inf)
