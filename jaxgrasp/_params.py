"""Parameters of the quality measures."""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._setup import FLOAT64_FIX

#: the default friction, force limits and barrier margin (SynGrasp 2.2's): QualityParams,
#: ``jaxgrasp score`` and the command line take them from here
DEFAULTS = dict(mu=0.8, fmin=1.0, fmax=30.0, k=1e-3)

#: what each parameter of the measures must satisfy, in words: the measures
#: (``params.<name>``) and ``jaxgrasp score`` (its options, a database's columns) check these
PARAM_RULES = (
    ("mu", lambda p: p["mu"] > 0, "a friction coefficient > 0"),
    ("fmin", lambda p: p["fmin"] >= 0, "a minimum normal force >= 0"),
    ("fmax", lambda p: p["fmax"] > p["fmin"], "a maximum force > fmin"),
    ("k", lambda p: p["k"] > 0, "a barrier margin > 0"),
)


def check_param_rules(values: dict, *, label="{name}", index: str = "index") -> None:
    """Refuse parameter values that break :data:`PARAM_RULES` or are not finite: the one
    check of the measures' params, ``jaxgrasp score``'s options and a database's columns.

    Args:
      values: ``mu``, ``fmin``, ``fmax``, ``k``: scalars, or arrays that broadcast together
        (per contact, per grasp).
      label: how a message names a parameter, ``{name}`` standing for its name:
        ``"params.{name}"`` (the measures), ``"{name}"`` (an option),
        ``"db.h5: dataset '{name}'"`` (a database's column); or a function of the name.
      index: what one position of an array value is called (``"row"`` for a database).

    Raises:
      ValueError: ``"<label>: expected <rule>, got <value>"``, for ``fmax`` with the ``fmin``
        it was compared with; for an array, the first bad position and how many are bad.

    Example:
      >>> check_param_rules(dict(mu=0.0, fmin=1.0, fmax=30.0, k=1e-3))
      Traceback (most recent call last):
      ValueError: mu: expected a friction coefficient > 0, got 0
    """
    p = {k: np.asarray(v, np.float64) for k, v in values.items()}
    for name, rule, what in PARAM_RULES:
        ok = np.asarray(rule(p) & np.isfinite(p[name]))
        if np.all(ok):
            continue
        bad = np.argwhere(~ok)[0]
        pos = tuple(int(i) for i in bad)
        v = float(np.broadcast_to(p[name], ok.shape)[pos])
        fmin = float(np.broadcast_to(p["fmin"], ok.shape)[pos]) if name == "fmax" else None
        where = label(name) if callable(label) else label.format(name=name)
        if ok.ndim:
            where += f", {index} {pos[0] if ok.ndim == 1 else pos}"
        raise ValueError(
            f"{where}: expected {what}, got {v:g}"
            + ("" if np.isfinite(v) else " (not a finite number)")
            + ("" if fmin is None else f" (fmin = {fmin:g})")
            + (f" ({int(np.sum(~ok))} of {ok.size} bad)" if ok.ndim else ""))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QualityParams:
    """Friction, force limits and barrier margin of PCR / PGR (immutable pytree).

    ``mu``, ``fmin``, ``fmax`` and ``k`` are leaves: scalars, or (nc,) arrays for per-contact
    values (with optional leading batch axes matching the grasp's). The tolerances are static.

    Attributes:
      mu: friction coefficient (> 0). The friction constraint is ``alpha |lam| - lam_n < 0``
        with ``alpha = 1 / sqrt(1 + mu^2)`` (Pozzi et al. 2017, Eq. (9)).
      fmin: minimum normal force (>= 0), constraint ``fmin - lam_n < 0``.
      fmax: maximum force magnitude (> fmin), constraint ``|lam| - fmax < 0``.
      k: barrier margin (> 0): each constraint value sigma costs ``1 / (2 sigma^2)`` for
        ``sigma < -k`` and the C2 quadratic continuation ``a sigma^2 + b sigma + c`` beyond
        (Eq. (10), ``a = 3 / (2 k^4)``, ``b = 4 / k^3``, ``c = 3 / k^2``).
      rank_rtol: relative tolerance for rank decisions (rank 6 of ``K^(1/2) G^T`` and the
        columns of the internal-force basis E), relative to the largest singular value.
      newton_rtol: convergence when the Newton decrement satisfies
        ``delta^2 / 2 <= newton_rtol * V``.
      max_steps: Newton step bound.
    """

    mu: jax.Array = DEFAULTS["mu"]
    fmin: jax.Array = DEFAULTS["fmin"]
    fmax: jax.Array = DEFAULTS["fmax"]
    k: jax.Array = DEFAULTS["k"]
    rank_rtol: float = dataclasses.field(default=1e-9, metadata=dict(static=True))
    newton_rtol: float = dataclasses.field(default=1e-12, metadata=dict(static=True))
    max_steps: int = dataclasses.field(default=100, metadata=dict(static=True))

    def __post_init__(self):
        for name in ("mu", "fmin", "fmax", "k"):
            v = getattr(self, name)
            # only values are converted: JAX rebuilds pytrees with other leaves too (tracers,
            # shape specs, the argument descriptions of ahead-of-time lowering)
            if isinstance(v, (numbers.Number, list, tuple, np.ndarray, np.generic, jax.Array)) \
                    and not isinstance(v, jax.core.Tracer):
                arr = jnp.asarray(v)
                if arr.dtype in (jnp.float32, jnp.float16, jnp.bfloat16):
                    raise TypeError(f"{name}: got dtype {arr.dtype}; {_float64_fix()}")
                object.__setattr__(self, name, arr.astype(jnp.float64))

    def replace(self, **changes) -> "QualityParams":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


def _float64_fix() -> str:
    """What to do about a parameter that arrived in less than float64: a plain number is
    float32 only where float64 is off (``jaxgrasp.setup()`` not called yet), so then that
    is the fix; otherwise the caller passed a lower-precision array."""
    if not jax.config.jax_enable_x64:
        return FLOAT64_FIX
    return "jaxgrasp needs float64: pass float64 arrays or plain numbers"
