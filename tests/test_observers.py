"""Offset-free observer and harmonic exosystem preview / Kalman filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcengine.control import exosystem as exo
from mcengine.params import ControllerParams


def test_luenberger_correction_eigenvalues():
    Ts = 1e-3
    A = np.array([[1, Ts, 0], [0, 1, Ts], [0, 0, 1]])
    L = np.array(ControllerParams().observer_gain)
    ev = np.linalg.eigvals(A - np.outer(L, [1, 0, 0]))
    real = ev[np.abs(ev.imag) < 1e-12].real
    cplx = ev[ev.imag > 1e-12]
    assert real.size == 1 and real[0] == pytest.approx(0.42, abs=5e-3)
    assert cplx.size == 1
    assert cplx[0].real == pytest.approx(0.99, abs=5e-3)
    assert cplx[0].imag == pytest.approx(0.024, abs=5e-4)
    assert np.all(np.abs(ev) < 1)


def _harmonic(t, om, coef):
    rows, rows_v = exo.preview_rows(om, t)
    return rows @ coef, rows_v @ coef


def test_exosystem_preview_of_noiseless_harmonic_is_exact():
    om = exo.omegas_from(1.2, 0.25)
    w = jnp.array([1e-5, 2e-4, -5e-5, 3e-5, 6e-5, -1e-4, 2.9e-4])
    Ts, tau, N = 1e-3, 0.015, 25
    t0 = 1.234
    # The true signal d(t) = h' e^{S t} w.
    d_true, v_true = _harmonic(t0 + tau + Ts * jnp.arange(N + 1), om, w)
    w_t0 = exo.transition(om, t0) @ w  # exosystem state at the delayed sample time
    rows_p, rows_v = exo.preview_rows(om, tau + Ts * jnp.arange(N + 1))
    np.testing.assert_allclose(rows_p @ w_t0, d_true, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rows_v @ w_t0, v_true, rtol=0, atol=1e-13)
    # And the derivative row is the time derivative of the position row.
    eps = 1e-6
    dp, _ = _harmonic(jnp.array([t0 + eps, t0 - eps]), om, w)
    _, v = _harmonic(jnp.array([t0]), om, w)
    assert float((dp[0] - dp[1]) / (2 * eps)) == pytest.approx(float(v[0]), rel=1e-6)


def test_kalman_filter_converges_on_noiseless_harmonic():
    om = exo.omegas_from(1.2, 0.25)
    w_true = jnp.array([5e-5, 2e-4, 0.0, 0.0, 6e-5, 0.0, 3e-4])
    Ts = 1e-3
    Phi = exo.transition(om, Ts)
    kf = exo.kf_init(jnp.asarray(0.0), 300e-6)

    def step(carry, k):
        kf, w = carry
        y = exo.H_VEC @ w
        kf = exo.kf_step(kf, Phi, y, True, (0.1e-6) ** 2, (5e-6) ** 2)
        return (kf, Phi @ w), None

    (kf, w_now), _ = jax.lax.scan(step, (kf, w_true), jnp.arange(3000))
    # The filter's estimate is of the state that produced the last measurement.
    w_meas = jnp.linalg.solve(Phi, w_now)
    np.testing.assert_allclose(kf.w, w_meas, atol=2e-6)
    # Preview of the converged estimate tracks the truth within a micron.
    rows, _ = exo.preview_rows(om, Ts * jnp.arange(26))
    err = rows @ kf.w - rows @ w_meas
    assert float(jnp.abs(err).max()) < 1e-6
