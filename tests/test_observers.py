"""Offset-free observer and harmonic exosystem preview / Kalman filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcengine.control import exosystem as exo
from mcengine.params import Params


def _observer_map(params: Params):
    """``(zeta, u, p) -> zeta'`` for one axis: the project's observer
    (:func:`mcengine.control.observers.luenberger`) at ``params``."""
    from mcengine.control.observers import luenberger

    Ts, m, L = params.plant.timestep_s, params.plant.tip_mass_kg, jnp.asarray(params.controller.observer_gain)
    step = jax.jit(lambda zeta, u, p: luenberger(Ts, m, L, zeta[None, :], u[None], p[None])[0])

    def f(zeta, u, p):
        return np.asarray(step(jnp.asarray(zeta, float), jnp.asarray(u, float), jnp.asarray(p, float)))

    f.step = step  # the jnp map, for use inside a scan
    return f


@pytest.fixture(scope="module")
def observer():
    return _observer_map(Params())


def test_luenberger_correction_eigenvalues(observer):
    """The error dynamics of the project's observer, extracted by calling it on basis
    vectors (it is affine: zeta' = F zeta + G u + L p).

    It predicts with the model, then corrects with y = p: F = (I - L C) A, G = (I - L C) B.
    From F and L the model A = (I - L C)^-1 F is recovered and checked, and the SPEC's
    statement "eig(A_zeta - L C) = {0.42, 0.99 +- 0.024j}" is checked on that A and L.
    The implemented (predict-then-correct) error matrix F has eigenvalues
    {0.408, 0.990 +- 0.024j}: the same slow pair, a slightly faster real pole; all of
    them inside the unit circle."""
    params, f = Params(), observer
    Ts, m = params.plant.timestep_s, params.plant.tip_mass_kg
    F = np.stack([f(e, 0.0, 0.0) for e in np.eye(3)], axis=1)
    L = f(np.zeros(3), 0.0, 1.0)
    G = f(np.zeros(3), 1.0, 0.0)
    # Affine: an arbitrary input is the sum of its parts.
    z, u, p = np.array([1e-3, -2e-2, 0.3]), 0.01, 2e-3
    np.testing.assert_allclose(f(z, u, p), F @ z + G * u + L * p, rtol=1e-12, atol=1e-15)

    np.testing.assert_allclose(L, params.controller.observer_gain, rtol=1e-15)
    C = np.array([1.0, 0.0, 0.0])
    I_LC = np.eye(3) - np.outer(L, C)
    A = np.linalg.solve(I_LC, F)
    np.testing.assert_allclose(A, [[1, Ts, 0], [0, 1, Ts], [0, 0, 1]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.solve(I_LC, G), [0, Ts / m, 0], rtol=1e-12)

    def split(ev):
        real = ev[np.abs(ev.imag) < 1e-12].real
        cplx = ev[ev.imag > 1e-12]
        assert real.size == 1 and cplx.size == 1
        return real[0], cplx[0]

    # The SPEC's (paper's) eigenvalues: A_zeta - L C.
    r, c = split(np.linalg.eigvals(A - np.outer(L, C)))
    assert r == pytest.approx(0.42, abs=5e-3)
    assert c.real == pytest.approx(0.99, abs=5e-3) and c.imag == pytest.approx(0.024, abs=5e-4)
    # What runs: e' = F e.
    ev = np.linalg.eigvals(F)
    r, c = split(ev)
    assert r == pytest.approx(0.408, abs=1e-3)
    assert c.real == pytest.approx(0.990, abs=1e-3) and c.imag == pytest.approx(0.024, abs=5e-4)
    assert np.all(np.abs(ev) < 1)


def test_observer_is_offset_free_on_a_constant_disturbance(observer):
    """A plant with an unmodelled constant acceleration a: the project's observer, fed the
    true position, converges to the true (p, v) and a_hat -> a (what makes it offset-free)."""
    params, f = Params(), observer
    Ts, m = params.plant.timestep_s, params.plant.tip_mass_kg
    a = 0.7  # m/s^2

    def tick(carry, k):
        x, zeta = carry
        u = 1e-4 * jnp.sin(2 * jnp.pi * 1.3 * k * Ts)  # some excitation
        x = jnp.stack([x[0] + Ts * x[1], x[1] + Ts * (u / m + a)])
        return (x, f.step(zeta, u, x[0])), None

    (x, zeta), _ = jax.lax.scan(tick, (jnp.array([1e-3, 0.0]), jnp.zeros(3)), jnp.arange(3000))
    x, zeta = np.asarray(x), np.asarray(zeta)
    np.testing.assert_allclose(zeta[:2], x, rtol=1e-6, atol=1e-12)
    assert zeta[2] == pytest.approx(a, rel=1e-6)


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
