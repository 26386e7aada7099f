"""Newton convergence where the start would sit at the apex of every friction cone.

The grasp of ``tests/data/example_db_20000_row14640.npz`` has no external wrench, so the
particular force f0 is zero and y = 0 puts every contact at ``f_i = 0``, where V has a kink.
Its configuration [3, 3, 1, 3, 1, 1] (paper convention) is hopeless (V* ~ 2.6e11, every
contact at its barrier) and y = 0 has the lowest V of the start candidates (1.504e12; the
least-squares point and its multiples give 1e21 ... 4e23). Started there, the Newton step
went along the directions whose only curvature is the one the apex drops, every trial
length increased V and the solve STALLED after 4 steps, so the H2 PGR of the grasp was
UNCONVERGED_CANDIDATES.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrasp
from jaxgrasp import Status, _newton
from jaxgrasp._problem import Problem

DATA = pathlib.Path(__file__).resolve().parent / "data" / "example_db_20000_row14640.npz"
STATES = [3, 3, 1, 3, 1, 1]
#: V* of STATES, independent of jaxgrasp: the internal forces of the three attached contacts
#: span the null space of their grasp matrix (rank 3 = nz), computed in exact rational
#: arithmetic from the stored points, then V minimised over it by repeated Nelder-Mead from
#: 30 random starts (tests/reference_impl.py's barrier; float64)
V_REF = 256905559980.86386
#: the grasp's H2 PGR (h = 3), configuration [1, 3, 3, 1, 3, 1]; tests/reference_impl.py
#: gives 29.27123401532498
PGR_REF = 29.2712340151


@pytest.fixture(scope="module")
def grasp():
    z = np.load(DATA)
    assert z["mask"].all()
    return jaxgrasp.make_grasp(z["points"], z["normals"], z["J"], z["S"], center=z["center"])


def _problem(grasp, params):
    """The Newton problem of STATES (paper convention: reduced coordinates (n, t, o), so the
    normal of an attached contact is the first component)."""
    f0, E, rank, feasible = jaxgrasp.internal_force_basis(grasp, STATES)
    assert feasible and rank == 3
    st = np.asarray(STATES)
    nc = len(st)
    nu = np.zeros((nc, 3))
    nu[st == 1, 0] = 1.0
    per = lambda x: jnp.full(nc, x, jnp.float64)  # noqa: E731
    return Problem(
        f0=f0, E=E, ycols=jnp.ones(rank, bool), nu=jnp.asarray(nu),
        active=jnp.asarray(st != 3), attached=jnp.asarray(st == 1), mu=per(params.mu),
        fmin=per(params.fmin), fmax=per(params.fmax), k=per(params.k))


def test_start_is_off_the_apex_and_newton_converges(grasp):
    params = jaxgrasp.QualityParams()
    pb = _problem(grasp, params)
    assert float(jnp.max(jnp.abs(pb.f0))) == 0.0  # zero wrench: y = 0 is the apex
    y0, res = jax.jit(lambda p: (
        _newton.init_state(p, params.newton_rtol).y,
        _newton.minimize(p, rtol=params.newton_rtol, max_steps=params.max_steps)))(pb)
    assert bool(pb.off_apex(y0))
    f = np.asarray(pb.f0 + pb.E @ y0).reshape(-1, 3)[np.asarray(STATES) != 3]
    assert np.all(np.linalg.norm(f, axis=1) > 0)
    assert not bool(pb.off_apex(jnp.zeros_like(y0)))
    assert int(res.status) == Status.CONVERGED
    assert int(res.n_steps) <= 10
    assert float(res.decrement) <= params.newton_rtol * float(res.value)
    assert float(res.value) == pytest.approx(V_REF, rel=1e-9)


@pytest.mark.slow
def test_h2_pgr_converges(grasp):
    """Every feasible H2 configuration (STATES among them) converges: none left in doubt."""
    p = jaxgrasp.pgr(grasp, method="h2", h=3)
    assert int(p.status) == Status.CONVERGED
    assert int(p.n_unconverged) == 0
    assert int(p.n_feasible) == 20
    assert p.states.tolist() == [1, 3, 3, 1, 3, 1]
    assert float(p.value) == pytest.approx(PGR_REF, rel=1e-9)


def test_axis_start_puts_reachable_forces_on_the_cone_axes():
    """Where every force can be reached (E spans the active contacts' components), the axis
    start gives each active contact the force ``(fmin + fmax) / 2`` along its normal, and the
    detached contact's rows have no say in the fit."""
    rng = np.random.default_rng(3)
    nc = 3
    nu = rng.normal(size=(nc, 3))
    nu /= np.linalg.norm(nu, axis=1, keepdims=True)
    active = np.array([True, True, False])
    E = np.zeros((3 * nc, 6))
    E[:6] = np.linalg.qr(rng.normal(size=(6, 6)))[0]  # the two active contacts' components
    E[6:] = rng.normal(size=(3, 6))  # the detached contact's rows: ignored by the fit
    f0 = rng.normal(size=3 * nc)
    fmin, fmax = np.array([1.0, 2.0, 3.0]), np.array([30.0, 10.0, 50.0])
    pb = Problem(f0=jnp.asarray(f0), E=jnp.asarray(E), ycols=jnp.ones(6, bool),
                 nu=jnp.asarray(nu), active=jnp.asarray(active), attached=jnp.asarray(active),
                 mu=jnp.full(nc, 0.8), fmin=jnp.asarray(fmin), fmax=jnp.asarray(fmax),
                 k=jnp.full(nc, 1e-3))
    y = pb.axis_point()
    f = (f0 + E @ np.asarray(y)).reshape(nc, 3)
    want = (0.5 * (fmin + fmax))[:, None] * nu
    np.testing.assert_allclose(f[active], want[active], rtol=0, atol=1e-7)
    # the normal-force start fits the normal components only: its tangential forces differ
    y_ls = pb.start_point()
    f_ls = (f0 + E @ np.asarray(y_ls)).reshape(nc, 3)
    np.testing.assert_allclose(np.sum(f_ls * nu, 1)[active], 0.5 * (fmin + fmax)[active],
                               atol=1e-7)
    assert np.max(np.abs(f_ls[active] - want[active])) > 1e-3
