"""The argument checks the measures share; each error names the argument and what was
expected. The check stage of the measures, the first (docs/architecture.md): everything a
call gets is checked here before anything is flattened or traced."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._grasp import Grasp
from jaxgrasp._params import QualityParams, check_param_rules
from jaxgrasp._setup import require_float64
from jaxgrasp._states import ATTACHED, CONVENTIONS, DETACHED, SLIDING


def checked_params(grasp, params, convention) -> QualityParams:
    """float64 on, ``grasp`` a Grasp, ``params`` (default ``QualityParams()``) with possible
    values, ``convention`` known; returns the params."""
    require_float64()
    if not isinstance(grasp, Grasp):
        raise TypeError(f"grasp: expected a jaxgrasp.Grasp, got {type(grasp).__name__}")
    if params is None:
        params = QualityParams()
    if not isinstance(params, QualityParams):
        raise TypeError(f"params: expected a jaxgrasp.QualityParams, got {type(params).__name__}")
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    check_param_values(params)
    return params


def check_param_values(params: QualityParams) -> None:
    """Refuse impossible parameters (only where the values are concrete, not traced)."""
    leaves = (params.mu, params.fmin, params.fmax, params.k)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    check_param_rules(dict(zip(("mu", "fmin", "fmax", "k"), leaves)), label="params.{name}")


#: the configuration sets of :func:`jaxgrasp.pgr` (re-exported as ``quality.METHODS``)
METHODS = ("exact", "h1", "h2")
#: above this many contacts the exact PGR (3^nc configurations) needs ``allow_large=True``
#: (re-exported as ``jaxgrasp.EXACT_NC_LIMIT``)
EXACT_NC_LIMIT = 16


def check_method(method, nc: int | None = None, *, allow_large: bool | None = False,
                 others: tuple = ()) -> str:
    """``method`` one of :data:`METHODS` (or of ``others``, a caller's further names), and an
    exact search of at most :data:`EXACT_NC_LIMIT` contacts unless ``allow_large``.

    Args:
      method: the name to check. nc: the contacts of the grasp (None: not known yet, only
        the name is checked).
      allow_large: permit the exact search above the limit; None where the caller has no
        such switch (its message then offers only the heuristics).
      others: names the caller accepts besides :data:`METHODS` (``"pcr"`` for scoring).

    Returns:
      ``method``.
    """
    names = tuple(others) + METHODS
    if method not in names:
        raise ValueError(f"method: expected one of {names}, got {method!r}")
    if method == "exact" and nc is not None and nc > EXACT_NC_LIMIT and not allow_large:
        switch = "pass allow_large=True, or " if allow_large is not None else ""
        raise ValueError(
            f"method: exact with nc={nc} contacts means 3^{nc} = {3**nc:.3g} configurations; "
            f"above nc={EXACT_NC_LIMIT} {switch}use 'h1' or 'h2'")
    return method


def check_eta(eta_deg) -> float:
    """H1's angular margin: a positive angle in degrees."""
    if not eta_deg > 0:
        raise ValueError(f"eta_deg: expected a positive angle in degrees, got {eta_deg!r}")
    return float(eta_deg)


def check_chunk(chunk) -> int:
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    return int(chunk)


def check_h(h, nc: int) -> int:
    if int(h) != h or not 1 <= h <= nc:
        raise ValueError(f"h: expected an integer in [1, nc={nc}], got {h!r}")
    return int(h)


def n_devices(devices) -> int:
    """The local devices to use: all of them by default."""
    available = len(jax.local_devices())
    if devices is None:
        return available
    if int(devices) != devices or not 1 <= devices <= available:
        raise ValueError(f"devices: expected an integer in [1, {available}] (the local "
                         f"devices), got {devices!r}")
    return int(devices)


def check_mask(contact_mask, batch, nc):
    """``contact_mask`` as a boolean array of shape ``batch + (nc,)`` (broadcast), or a
    TypeError / ValueError naming it; None stays None (every contact real)."""
    if contact_mask is None:
        return None
    m = jnp.asarray(contact_mask)
    if m.dtype != jnp.bool_:
        raise TypeError(f"contact_mask: expected booleans (True = a real contact), got dtype "
                        f"{m.dtype}")
    try:
        return jnp.broadcast_to(m, batch + (nc,))
    except ValueError:
        raise ValueError(f"contact_mask: expected a shape that broadcasts to {batch + (nc,)}, "
                         f"got {m.shape}") from None


def check_states(states, grasp: Grasp):
    """``states`` as int32 contact states of shape ``batch + (nc,)`` (an (nc,) row is
    broadcast)."""
    st = np.asarray(states)
    shape = grasp.batch_shape + (grasp.nc,)
    if st.shape not in (shape, (grasp.nc,)):
        raise ValueError(f"states: expected shape {shape} (or ({grasp.nc},)), got {st.shape}")
    if not np.all(np.isin(st, (ATTACHED, SLIDING, DETACHED))):
        raise ValueError("states: every entry must be 1 (attached), 2 (sliding) or 3 (detached)")
    return jnp.broadcast_to(jnp.asarray(st, jnp.int32), shape)
