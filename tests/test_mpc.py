"""Condensed QP: the paper's first-move gain, prediction correctness, OSQP KKT."""

import jax.numpy as jnp
import numpy as np
import pytest

from mcengine.control import mpc
from mcengine.params import ControllerParams, PlantParams
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.qp.types import QPStatus


@pytest.fixture(scope="module")
def mats():
    c, p = ControllerParams(), PlantParams()
    return mpc.build(c.horizon, p.timestep_s, p.tip_mass_kg, c.q_p, c.q_v, c.r)


def test_first_move_gain_matches_paper(mats):
    np.testing.assert_allclose(mpc.first_move_gain(mats), [64.29137017, 1.03213632], rtol=1e-6)


def test_hessian_symmetric_positive_definite(mats):
    np.testing.assert_allclose(mats.H, mats.H.T, rtol=0, atol=0)
    assert np.linalg.eigvalsh(mats.H).min() > 0


def test_prediction_matches_simulated_double_integrator(mats):
    rng = np.random.default_rng(0)
    Ts, m, N = 1e-3, 1e-3, mats.H.shape[0]
    x0 = np.array([1e-4, -2e-3])
    a = 0.37
    U = rng.normal(0, 0.01, N)
    x = x0.copy()
    pos, vel = [], []
    for j in range(N):
        acc = U[j] / m + a
        x = np.array([x[0] + Ts * x[1] + 0.5 * Ts**2 * acc, x[1] + Ts * acc])
        pos.append(x[0])
        vel.append(x[1])
    np.testing.assert_allclose(mats.Sx_p @ x0 + mats.Su_p @ U + mats.Sa_p * a, pos, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(mats.Sx_v @ x0 + mats.Su_v @ U + mats.Sa_v * a, vel, rtol=1e-12, atol=1e-15)


def test_qp_gradient_is_cost_gradient(mats):
    """q from qp_vectors equals the gradient of the stated cost at U = 0."""
    rng = np.random.default_rng(1)
    N = mats.H.shape[0]
    x0 = np.array([2e-4, 1e-3])
    a = -0.5
    pdes = rng.normal(0, 1e-4, N)
    vdes = rng.normal(0, 1e-3, N)
    qp = mpc.qp_vectors(mats, jnp.asarray(x0), a, jnp.asarray(pdes), jnp.asarray(vdes), 0.05, 2e-3)

    def cost(U):
        p = mats.Sx_p @ x0 + mats.Su_p @ U + mats.Sa_p * a
        v = mats.Sx_v @ x0 + mats.Su_v @ U + mats.Sa_v * a
        return mats.q_p * np.sum((p - pdes) ** 2) + mats.q_v * np.sum((v - vdes) ** 2) + np.sum(U**2)

    U = rng.normal(0, 1e-3, N)
    lin = 0.5 * U @ mats.H @ U + np.asarray(qp.q) @ U
    assert cost(U) - cost(np.zeros(N)) == pytest.approx(lin, rel=1e-9)


@pytest.mark.parametrize("err_um, verr_mm_s", [(20.0, 0.1), (400.0, 1.5), (-900.0, -1.8)])
def test_osqp_solution_satisfies_kkt(mats, err_um, verr_mm_s):
    N = mats.H.shape[0]
    x0 = jnp.array([err_um * 1e-6, verr_mm_s * 1e-3])
    qp = mpc.qp_vectors(mats, x0, 0.0, jnp.zeros(N), jnp.zeros(N), 0.05, 2e-3)
    solver = OSQPSolver(mats.H, mats.A, eps=1e-9)
    (x, _, status, *_), _ = solver.solve(qp.q, qp.l, qp.u)
    assert status == QPStatus.SOLVED
    q, l, u = (np.asarray(v) for v in qp)
    Ax = mats.A @ x
    assert np.all(Ax >= l - 1e-8) and np.all(Ax <= u + 1e-8)
    # Stationarity with multipliers recovered on the active set (NNLS-free: least squares).
    grad = mats.H @ x + q
    act_lo = Ax <= l + 1e-9
    act_hi = Ax >= u - 1e-9
    active = act_lo | act_hi
    if active.any():
        y, *_ = np.linalg.lstsq(mats.A[active].T, -grad, rcond=None)
        assert np.all(y[act_hi[active]] >= -1e-6) and np.all(y[act_lo[active]] <= 1e-6)
        grad = grad + mats.A[active].T @ y
    assert np.abs(grad).max() <= 1e-6 * max(1.0, np.abs(q).max())
    if err_um == -900.0:
        assert active.any(), "large error should activate a bound"
