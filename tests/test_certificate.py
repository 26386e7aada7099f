"""What CONVERGED certifies (docs/model.md, Convergence): the optimality gap of the problem
solved, and, through the conditioning of the optimum in the force space, the value's error.

The configurations below (paradigmatic hand, 3 synergies, six contacts) are those where an
independent float64 check, minimising the same cost over a force space it computed itself,
found qualities 1.3e-9 ... 6.1e-9 (relative) above jaxgrasp's CONVERGED ones, whose
decrement is at most 1.4e-14. Both numbers are right about different problems: the
decrement bounds the gap of ``min_y V(f0 + E y)`` for the E that jaxgrasp computed, and there
an extended-precision polish finds nothing better. The check's higher values come from its
force space: at these optima several barrier terms are near their limits (a normal force
0.014 above fmin: ``|dV/df|`` ~ 4e3 ... 2e10), so a basis tilted by eps moves the optimum by
``kappa eps`` relative, ``kappa = |dV/df| |y| / V`` ~ 1.3e3 ... 4.1e3 here: a basis 1e-12 off
the exact one moves the quality by ~1e-9 (docs/model.md, What CONVERGED certifies).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as sopt

import jaxgrasp
from jaxgrasp import Status, _newton
from jaxgrasp._configuration import setup
from jaxgrasp._prepare import prepare
from jaxgrasp._states import convention_code

CONTACTS = [(5, 4, 0.096709), (4, 3, 0.768315), (5, 3, 0.439751), (3, 3, 0.609743),
            (2, 3, 0.521444), (3, 4, 0.132469)]
#: (convention, states, the model's quality, the independent check's quality). The model's:
#: the maps of Eq. (5)-(6) (G_K^R, the projector, X, P = Pq X S, its range by an SVD) and the
#: minimisation over range(P), all in 40-digit arithmetic (mpmath) from the float64 G, J, S,
#: K, Kq, w and selection bases of this grasp
CASES = [
    ("paper", [2, 3, 3, 1, 1, 1], 0.008494755631014318, 0.008494755667347),
    ("syngrasp", [3, 1, 1, 3, 2, 1], 0.0009873490072343175, None),
    ("syngrasp", [3, 3, 1, 1, 2, 1], 3.77747576531031e-09, None),
]
IDS = [f"{c}-{''.join(map(str, s))}" for c, s, _, _ in CASES]
#: the agreement of these CONVERGED values with the model's (measured 3.6e-13 ... 1.7e-11:
#: kappa times the rounding of their force space, 5e-14 ... 5e-13; see the module doc)
MODEL_RTOL = 5e-10


@pytest.fixture(scope="module")
def grasp():
    return jaxgrasp.hands.paradigmatic().grasp(CONTACTS, synergies=3)


@jax.jit
def _solve(grasp, states, convention):
    """The Newton problem of one configuration and its solution (the engine's own maps)."""
    params = jaxgrasp.QualityParams()
    pb = setup(prepare(grasp, params, convention, tables=False), states, params.rank_rtol)[0]
    return pb, _newton.minimize(pb, rtol=params.newton_rtol, max_steps=params.max_steps)


def _problem(grasp, convention, states):
    code = convention_code(convention)
    pb, res = _solve(grasp, jnp.asarray(states, jnp.int32), code)
    cols = np.asarray(pb.ycols)
    return pb, res, cols


def _cost_longdouble(pb, cols):
    """V(y) of ``pb`` evaluated in extended precision (numpy longdouble), independent of
    jaxgrasp's cost code: Eq. (9)-(11) per contact, the mean over the active ones."""
    ld = np.longdouble
    f0 = np.asarray(pb.f0).astype(ld)
    E = np.asarray(pb.E)[:, cols].astype(ld)
    nu = np.asarray(pb.nu).astype(ld)
    mu, fmin, fmax, k = (np.asarray(x).astype(ld) for x in (pb.mu, pb.fmin, pb.fmax, pb.k))
    active, attached = np.asarray(pb.active), np.asarray(pb.attached)

    def phi(s, k):
        inside = s < -k
        s_in = np.where(inside, s, -1)
        return np.where(inside, 1 / (2 * s_in * s_in), ld(1.5) / k**4 * s * s + 4 / k**3 * s
                        + 3 / k**2)

    def V(y):
        f = (f0 + E @ np.asarray(y, ld)).reshape(-1, 3)
        r = np.sqrt(np.sum(f * f, 1))
        fn = np.sum(f * nu, 1)
        alpha = 1 / np.sqrt(1 + mu * mu)
        t = phi(fmin - fn, k) + phi(r - fmax, k) + np.where(attached, phi(alpha * r - fn, k), 0)
        return np.sum(np.where(active, t, 0)) / np.sum(active)

    return V


@pytest.mark.slow
@pytest.mark.parametrize("convention, states, q_model, q_check", CASES, ids=IDS)
def test_no_polish_beats_the_certificate(grasp, convention, states, q_model, q_check):
    """In the force space the engine computed, CONVERGED means what it says: neither a
    Newton step nor Nelder-Mead from the returned y, V evaluated in extended precision,
    lowers V by more than ``newton_rtol V``."""
    rtol = jaxgrasp.QualityParams().newton_rtol
    pb, res, cols = _problem(grasp, convention, states)
    assert int(res.status) == Status.CONVERGED
    assert float(res.decrement) <= rtol * float(res.value)
    V = _cost_longdouble(pb, cols)
    y = np.asarray(res.y)[cols]
    V_y = V(y)
    assert abs(V_y - float(res.value)) <= 1e-13 * V_y  # the same cost, rounding apart
    _, g, H = pb.value_grad_hessian(res.y)
    g, H = np.asarray(g)[cols], np.asarray(H)[np.ix_(cols, cols)]
    polished = [y - np.linalg.solve(H, g)]
    nm = sopt.minimize(lambda z: float(V(z) / V_y), y, method="Nelder-Mead",
                       options=dict(xatol=1e-13, fatol=1e-16, maxfev=4000))
    polished.append(nm.x)
    best = min(V(p) for p in polished)
    assert (V_y - best) / V_y <= rtol


@pytest.mark.parametrize("convention, states, q_model, q_check", CASES, ids=IDS)
def test_value_agrees_with_the_model(grasp, convention, states, q_model, q_check):
    """The public value lies within MODEL_RTOL of the model's 40-digit optimum; the
    independent check's value (from another force space) does not."""
    r = jaxgrasp.configuration_quality(grasp, states, convention=convention)
    assert int(r.status) == Status.CONVERGED
    assert abs(float(r.value) - q_model) <= MODEL_RTOL * q_model
    if q_check is not None:
        assert abs(q_check - q_model) > 4 * MODEL_RTOL * q_model


@pytest.mark.parametrize("convention, states, q_model, q_check", CASES, ids=IDS)
def test_a_tilted_basis_moves_the_optimum_by_kappa_eps(grasp, convention, states, q_model,
                                                        q_check):
    """Tilting E by eps = 1e-12 towards the force gradient lowers V* by ``kappa eps``
    relative, ``kappa = |dV/df| |y| / V`` (first order, the envelope theorem: the optimum's
    gradient in the forces is orthogonal to range(E)); kappa is large here (1e3 ... 1e4),
    which is why a check with a basis of its own can disagree by ~1e-9."""
    params = jaxgrasp.QualityParams()
    pb, res, cols = _problem(grasp, convention, states)
    grad_f = jax.grad(lambda f0: dataclasses.replace(pb, f0=f0).value(res.y))(pb.f0)
    y = res.y
    kappa = float(jnp.linalg.norm(grad_f) * jnp.linalg.norm(y) / res.value)
    assert 1e3 < kappa < 1e4
    eps = 1e-12
    u = grad_f / jnp.linalg.norm(grad_f)
    tilted = dataclasses.replace(pb, E=pb.E - eps * u[:, None] * (y / jnp.linalg.norm(y))[None, :])
    res2 = jax.jit(lambda p: _newton.minimize(p, rtol=params.newton_rtol,
                                              max_steps=params.max_steps))(tilted)
    assert int(res2.status) == Status.CONVERGED
    drop = float((res.value - res2.value) / res.value)
    assert drop == pytest.approx(kappa * eps, rel=0.05)
