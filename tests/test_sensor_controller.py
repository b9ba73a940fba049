"""Sensor timing, the observer recursion, and the hold-and-decay fallback (pure functions)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcengine.control import observers, registry
from mcengine.control.family import Obs
from mcengine.params import Params
from mcengine.rollout import tick
from mcengine.scenario import sensor as sens


def _run_sensor(latency, period, T=40):
    sc = sens.SensorConsts(jnp.asarray(latency), jnp.asarray(period), jnp.asarray(0.0))
    truth = 1.0 + jnp.arange(T) * 0.1  # surface at tick k
    st = sens.sensor_init(truth[:1])
    ys, news = [], []
    for k in range(T):
        st, y, new = sens.sensor_step(sc, st, truth[k : k + 1], k, jnp.zeros(1))
        ys.append(float(y[0]))
        news.append(bool(new))
    return np.asarray(truth), np.asarray(ys), np.asarray(news)


@pytest.mark.parametrize("latency", [0, 1, 15, 20])
def test_sensor_reports_the_surface_latency_ticks_ago(latency):
    truth, y, new = _run_sensor(latency, 1)
    assert new.all()
    for k in range(len(y)):
        assert y[k] == pytest.approx(truth[max(k - latency, 0)])  # before that: the initial surface


def test_sensor_sample_and_hold():
    truth, y, new = _run_sensor(15, 40 // 4, T=40)  # 100 Hz sampling at 1 kHz ticks
    assert np.flatnonzero(new).tolist() == [0, 10, 20, 30]
    for k in range(40):
        k0 = (k // 10) * 10
        assert y[k] == pytest.approx(truth[max(k0 - 15, 0)])


def test_noise_depends_on_stream_key_and_tick_only():
    key = jax.random.PRNGKey(3)
    a = sens.noise(key, 17, 3)
    b = jax.vmap(lambda k: sens.noise(key, k, 3))(jnp.arange(20))[17]
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_observer_error_dynamics_are_the_stated_recursion():
    """The implemented observer predicts, then corrects with y = p (paper §V): its error
    dynamics are (I - L C) A_zeta, similar to A_zeta - A_zeta L C; eigenvalues
    {0.408, 0.990 +- 0.024j}, all inside the unit circle. (The paper quotes eig(A - L C)
    = {0.42, 0.99 +- 0.024j}, checked in test_observers.py.)"""
    params = Params()
    Ts, m = params.plant.timestep_s, params.plant.tip_mass_kg
    L = jnp.asarray(params.controller.observer_gain)
    f = lambda z: observers.luenberger(Ts, m, L, z[None, :], jnp.zeros(1), jnp.zeros(1))[0]  # noqa: E731
    J = np.asarray(jax.jacobian(f)(jnp.zeros(3)))
    A = np.array([[1, Ts, 0], [0, 1, Ts], [0, 0, 1]])
    L = np.array(params.controller.observer_gain)
    np.testing.assert_allclose(J, (np.eye(3) - np.outer(L, [1, 0, 0])) @ A, atol=1e-15)
    ev = np.linalg.eigvals(J)
    assert np.all(np.abs(ev) < 1)
    assert sorted(np.round(np.abs(ev.imag), 3)) == [0.0, 0.024, 0.024]
    assert ev[np.abs(ev.imag) < 1e-12].real[0] == pytest.approx(0.408, abs=1e-3)


@pytest.mark.parametrize("controller", ["coupled_hard", "axial_only"])
def test_fallback_holds_and_decays_then_recovers(controller):
    params = Params.model_validate({"plant": {"dof": 3}})
    spec = registry.get(controller)
    fam = spec.family
    st = tick.make_structure(params, spec)
    cc = fam.consts(params, st.static, spec.switches)
    z3 = jnp.zeros(3)
    cs = fam.init(st.static, cc, Obs(0, 0.0, z3, z3, z3, True))
    N, coupled = params.controller.horizon, fam.name == "coupled"
    n = st.qp.P.shape[0]
    x_good = jnp.zeros(n).at[0].set(0.01)
    if coupled:
        x_good = x_good.at[N].set(-0.02).at[2 * N].set(0.03)
    u_lat = jnp.array([0.0, 0.004, -0.005])  # axial_only: the lateral lab-frame PD's command
    cs, good, aux = fam.post(st.static, cc, cs, u_lat, x_good, True)
    assert not bool(aux.fallback)
    good = np.asarray(good)
    decay = params.controller.fallback_decay
    for n_bad in (1, 2, 3):
        cs, u, aux = fam.post(st.static, cc, cs, u_lat, jnp.zeros(n), False)
        u = np.asarray(u)
        assert bool(aux.fallback) and int(cs.n_fallback) == n_bad
        if coupled:
            np.testing.assert_allclose(u, good * decay**n_bad, rtol=1e-12)
        else:  # only the QP's axis is held; the lateral PD keeps commanding
            assert u[0] == pytest.approx(good[0] * decay**n_bad, rel=1e-12)
            np.testing.assert_allclose(u[1:], np.asarray(u_lat[1:]))
    cs, u, aux = fam.post(st.static, cc, cs, u_lat, x_good, True)
    assert int(cs.n_infeasible) == 0 and int(cs.n_fallback) == 3 and not bool(aux.fallback)
