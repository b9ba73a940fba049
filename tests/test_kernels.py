"""The shared numerical kernels against independent references (plain numpy/scipy).

The JAX-vs-CPU equivalence tests cannot catch a bug in code both paths call; here
each shared kernel is checked against a reference written from the math (SPEC §2,
§3), never by calling the project's helpers:

- the surface generator ``scenario/surface.py`` (formula, drift ramp continuity and
  instantaneous frequency, broadband RMS and band, ectopic beat, float32 over 600 s);
- the task reference ``scenario/task.py`` (half-cosine blends, derivative);
- the sensor ``scenario/sensor.py`` (latency through the ring buffer, sample-and-hold,
  noise statistics);
- the exosystem ``control/exosystem.py`` (transition and preview rows vs ``expm``,
  ``_tria`` vs numpy QR, the square-root KF vs a covariance-form KF).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mcengine.control import exosystem as exo
from mcengine.params import Params, SensorParams, SurfaceParams, TaskParams
from mcengine.scenario import sensor as sens
from mcengine.scenario import surface as surf
from mcengine.scenario import task as tsk

UM = 1e-6
CONTACT = (3.0, 8.0)  # default contact window (the ectopic beat falls inside it)


# --------------------------------------------------------------------------- surface


def _draw(p: SurfaceParams, seed: int = 0, contact=CONTACT) -> surf.SurfaceTrue:
    k_bb, k_ect = jax.random.split(jax.random.PRNGKey(seed))
    return surf.draw_surface(p, k_bb, k_ect, contact)


# One compile for every SurfaceTrue (same leaf shapes), vmapped over time.
_surface3 = jax.jit(jax.vmap(lambda s, t: surf.surface(s, t, 3), in_axes=(None, 0)))
_phase = jax.jit(jax.vmap(surf.cardiac_phase, in_axes=(None, 0)))


def ref_cardiac_cycles(t, f0, f1, t0, t1):
    """integral_0^t f_c(s) ds, f_c = f0 before t0, f1 after t1, linear in between
    (piecewise closed form, written from the definition)."""
    t = np.asarray(t, float)
    before = f0 * t
    during = f0 * t0 + f0 * (t - t0) + 0.5 * (f1 - f0) / (t1 - t0) * (t - t0) ** 2
    after = f0 * t0 + 0.5 * (f0 + f1) * (t1 - t0) + f1 * (t - t1)
    return np.select([t <= t0, t <= t1], [before, during], after)


def ref_surface(p: SurfaceParams, bb_freq, bb_phase, ect_t, t):
    """SPEC §2's d(t) in numpy, (len(t), 3) in axis order (z, x, y).

    Only the seeded random draws (broadband frequencies/phases, ectopic time) come
    from the project; every amplitude, frequency and phase comes from ``p``."""
    t = np.asarray(t, float)
    f0 = p.f_c_hz * (1.0 + p.detune)
    f1 = p.drift_to_hz if p.drift else f0
    phi = 2 * np.pi * ref_cardiac_cycles(t, f0, f1, *p.drift_window_s)
    z = (
        p.a0_um
        + p.a_c_um * np.sin(phi + p.phase_c)
        + p.a_2c_um * np.sin(2 * phi + p.phase_2c)
        + p.a_r_um * np.sin(2 * np.pi * p.f_r_hz * t + p.phase_r)
    ) * UM
    # Broadband: 24 equal sinusoids whose total RMS is broadband_um (docs/spec.md).
    amp = p.broadband_um * UM * np.sqrt(2.0 / 24)
    z = z + amp * np.sin(2 * np.pi * np.outer(t, bb_freq) + bb_phase).sum(axis=1)
    if p.ectopic:  # raised cosine of full width ectopic_width_s, peak ectopic_um
        x = (t - ect_t) / p.ectopic_width_s
        z = z + np.where(np.abs(x) < 0.5, p.ectopic_um * UM * np.cos(np.pi * x) ** 2, 0.0)
    slip = np.sin(phi + p.slip_phase)
    return np.stack([z, p.slip_x_um * UM * slip, p.slip_y_um * UM * slip], axis=1)


# Non-default phases and offsets so that a swapped or dropped term shows.
ODD = dict(a0_um=12.0, phase_c=0.3, phase_2c=-1.1, phase_r=2.0, slip_phase=0.7, broadband_um=40.0, ectopic=True)
SURFACE_CASES = {
    "nominal": SurfaceParams(),
    "detuned-odd-phases": SurfaceParams(detune=0.05, **ODD),
    "drift-odd-phases": SurfaceParams(drift=True, **ODD),
}
# 1 ms over one episode, then sparse out to the longest allowed episode (600 s).
T_LONG = np.concatenate([np.arange(8000) * 1e-3, np.linspace(8.0, 600.0, 3001)])


@pytest.mark.parametrize("name", list(SURFACE_CASES))
def test_surface_matches_numpy_reference_to_600s(name):
    """Every term of d(t) (z and the lateral slip), to float64 rounding, for t up to
    600 s: this also pins the float64 result of the wrapped cardiac/respiration phase
    to the unwrapped formula (change < 1e-12 m)."""
    p = SURFACE_CASES[name]
    s = _draw(p, seed=3)
    assert s.bb_freq.shape == (24,)
    assert np.all((np.asarray(s.bb_freq) >= 0.5) & (np.asarray(s.bb_freq) <= 6.0))
    assert np.all((np.asarray(s.bb_phase) >= 0) & (np.asarray(s.bb_phase) <= 2 * np.pi))
    got = np.asarray(_surface3(s, jnp.asarray(T_LONG)))
    want = ref_surface(p, np.asarray(s.bb_freq), np.asarray(s.bb_phase), float(s.ect_t), T_LONG)
    assert np.abs(want).max() > 100 * UM  # the comparison is not between zeros
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # The 1-DOF surface is the z axis of the 3-DOF one.
    one = np.asarray(jax.vmap(lambda t: surf.surface(s, t, 1))(jnp.asarray(T_LONG[:500])))
    np.testing.assert_allclose(one[:, 0], got[:500, 0], rtol=0, atol=1e-15)


def test_drift_ramp_is_phase_continuous_with_the_stated_frequency():
    """phi_c(t) and d(t) continuous at t = 2 and 5 s; d phi_c/dt / 2 pi (numerical
    derivative of the project's phase) is 1.2 Hz before, 1.6 Hz after, linear between."""
    p = SurfaceParams(drift=True)
    s = _draw(p)
    h = 1e-4
    t = np.arange(0, 80001) * h  # 0..8 s; the ramp ends lie on the grid
    phi = np.unwrap(np.asarray(_phase(s, jnp.asarray(t))))
    f_inst = np.diff(phi) / (2 * np.pi * h)
    mid = 0.5 * (t[1:] + t[:-1])
    # Central difference of an integral of a piecewise-linear f = f at the midpoint.
    f_want = np.interp(mid, [2.0, 5.0], [1.2, 1.6])
    np.testing.assert_allclose(f_inst, f_want, rtol=0, atol=1e-8)
    for t0, f in ((2.0, 1.2), (5.0, 1.6)):
        e = 1e-7
        ts = jnp.asarray([t0 - e, t0, t0 + e])
        ph = np.unwrap(np.asarray(_phase(s, ts)))
        np.testing.assert_allclose(np.diff(ph), 2 * np.pi * f * e, rtol=1e-6, atol=0)
        d = np.asarray(_surface3(s, ts))
        # |d'| < 5 mm/s: a continuous d moves < 1 nm in 2e-7 s (a phase slip of 1 mrad
        # would move z by ~0.2 um).
        assert np.abs(d[2] - d[0]).max() < 5e-3 * 2 * e
    # Before the ramp the drifting and the fixed surface are the same waveform.
    fixed = np.asarray(_surface3(_draw(SurfaceParams()), jnp.asarray(t[:20000:10])))
    np.testing.assert_allclose(np.asarray(_surface3(s, jnp.asarray(t[:20000:10]))), fixed, rtol=0, atol=1e-15)


BB_ONLY = SurfaceParams(a_c_um=0, a_2c_um=0, a_r_um=0, slip_x_um=0, slip_y_um=0, broadband_um=40.0)


@pytest.mark.parametrize("seed", range(6))
def test_broadband_rms_over_a_long_window_and_its_band(seed):
    """The broadband component alone: RMS over 600 s within 3 % of surface.broadband_um
    (40 um) for each seed (measured: within 1.6 %), mean ~ 0, and its power in 0.5-6 Hz."""
    s = _draw(BB_ONLY, seed=seed)
    fs = 25.0
    t = np.arange(int(600 * fs)) / fs
    z = np.asarray(_surface3(s, jnp.asarray(t)))[:, 0]
    rms = np.sqrt(np.mean(z**2))
    assert rms == pytest.approx(40 * UM, rel=0.03)
    assert abs(z.mean()) < 0.02 * rms
    spec = np.abs(np.fft.rfft(z * np.hanning(len(z)))) ** 2
    f = np.fft.rfftfreq(len(z), 1 / fs)
    in_band = (f >= 0.5 - 0.01) & (f <= 6.0 + 0.01)
    assert spec[in_band].sum() / spec.sum() > 0.999


def test_broadband_mean_square_over_seeds_is_the_configured_rms():
    """Over one 8 s episode the RMS is seed-dependent (beats between close frequencies),
    but with uniform random phases its expectation is exactly broadband_um**2: the mean
    over 64 seeds is within 5 % (about 3 standard errors)."""
    t = jnp.arange(200) / 25.0
    ms = []
    for seed in range(64):
        z = np.asarray(_surface3(_draw(BB_ONLY, seed=seed), t))[:, 0]
        ms.append(np.mean(z**2))
    ms = np.asarray(ms) / UM**2
    se = ms.std(ddof=1) / np.sqrt(len(ms))
    assert abs(ms.mean() - 1600.0) < 3 * se + 1.0
    assert abs(ms.mean() - 1600.0) < 0.05 * 1600.0


def test_ectopic_beat_shape_amplitude_width():
    """The ectopic beat: one raised-cosine pulse of 150 um peak and 0.25 s full width,
    centred at a seeded time inside [contact0 + 0.5, contact1 - 0.5], nothing elsewhere."""
    base = SurfaceParams(ectopic=False)
    with_beat = SurfaceParams(ectopic=True)
    t = np.arange(8001) * 1e-3
    centres = []
    for seed in range(4):
        s1, s0 = _draw(with_beat, seed=seed), _draw(base, seed=seed)
        pulse = np.asarray(_surface3(s1, jnp.asarray(t)) - _surface3(s0, jnp.asarray(t)))
        assert np.all(pulse[:, 1:] == 0)  # axial only
        z = pulse[:, 0]
        te = float(s1.ect_t)
        assert 3.5 <= te <= 7.5
        centres.append(te)
        assert z.max() == pytest.approx(150 * UM, rel=1e-4)  # grid within 0.5 ms of the peak
        assert abs(t[np.argmax(z)] - te) <= 0.5e-3
        support = t[z > 0]
        assert support.min() > te - 0.125 and support.max() < te + 0.125
        assert support.max() - support.min() == pytest.approx(0.25, abs=2.1e-3)
        # Shape: A cos^2(pi x) = A (1 + cos 2 pi x) / 2, x = (t - te) / w; area A w / 2.
        x = (t - te) / 0.25
        want = np.where(np.abs(x) < 0.5, 150 * UM * np.cos(np.pi * x) ** 2, 0.0)
        np.testing.assert_allclose(z, want, rtol=0, atol=1e-15)
        assert z.sum() * 1e-3 == pytest.approx(150 * UM * 0.25 / 2, rel=1e-6)
    assert len(set(np.round(centres, 6))) == len(centres)  # seeded, not fixed


@pytest.mark.parametrize("drift", [False, True], ids=["fixed", "drift"])
def test_float32_surface_over_600s_within_1um_of_float64(drift):
    """float32 inputs under x64 off, t = k * Ts as the float32 rollout computes it,
    against float64 at the exact t (broadband on). Every phase (cardiac, respiration,
    broadband) is wrapped to [0, 2 pi) before the sine. Measured max error over 600 s,
    z / x / y in um: before wrapping 0.28 / 0.11 / 0.08 (drift 0.39 / 0.15 / 0.10), after
    0.20 / 0.06 / 0.04 (drift 0.25 / 0.09 / 0.06). What is left is float32's resolution
    of t and of the cycle count; the cardiac phase itself reached 4.5e3 rad unwrapped."""
    p = SurfaceParams(drift=drift, broadband_um=40.0)
    s64 = _draw(p, seed=1)
    ks = np.arange(0, 600001, 13)
    d64 = np.asarray(_surface3(s64, jnp.asarray(ks * 1e-3)))
    with jax.enable_x64(False):
        s32 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x, np.float32)), s64)
        k32 = jnp.asarray(ks, jnp.int32)
        d32 = jax.jit(jax.vmap(lambda s, k: surf.surface(s, k * 1e-3, 3), in_axes=(None, 0)))(s32, k32)
        ph32 = jax.jit(jax.vmap(lambda s, k: surf.cardiac_phase(s, k * 1e-3), in_axes=(None, 0)))(s32, k32)
        assert d32.dtype == jnp.float32
    err = np.abs(np.asarray(d32, np.float64) - d64).max(axis=0)
    assert np.all(err < 1 * UM), err
    assert float(np.max(ph32)) <= 2 * np.pi + 1e-5 and float(np.min(ph32)) >= 0.0  # wrapped


# --------------------------------------------------------------------------- task


def ref_task(t, p: TaskParams):
    """SPEC §2 r_ref(t) and its derivative in numpy: half-cosine blends in mm -> m."""

    def blend(t, a, b, y0, y1):
        x = np.clip((t - a) / (b - a), 0, 1)
        val = y0 + (y1 - y0) * (1 - np.cos(np.pi * x)) / 2
        der = np.where((t > a) & (t < b), (y1 - y0) * np.pi / (2 * (b - a)) * np.sin(np.pi * x), 0.0)
        return val, der

    g2 = p.hover_gap_mm if p.hover_only else p.depth_mm
    v1, d1 = blend(t, *p.approach_s, p.start_gap_mm, p.hover_gap_mm)
    v2, d2 = blend(t, *p.ramp_s, 0.0, g2 - p.hover_gap_mm)
    return (v1 + v2) * 1e-3, (d1 + d2) * 1e-3


TASKS = {
    "default": TaskParams(),
    "hover_only": TaskParams(hover_only=True),
    "odd": TaskParams(start_gap_mm=3.0, hover_gap_mm=0.2, depth_mm=-0.5, approach_s=(0.2, 1.4), ramp_s=(1.4, 3.1)),
}


@pytest.mark.parametrize("name", list(TASKS))
def test_task_reference_and_derivative(name):
    p = TASKS[name]
    task = tsk.make_task(p)
    ref = jax.jit(lambda t: tsk.reference(task, t))
    t = np.arange(8001) * 1e-3
    r, rd = (np.asarray(a) for a in ref(jnp.asarray(t)))
    r_want, rd_want = ref_task(t, p)
    np.testing.assert_allclose(r, r_want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rd, rd_want, rtol=0, atol=1e-15)
    # Landmarks: start gap, hover gap, final gap.
    g2 = p.hover_gap_mm if p.hover_only else p.depth_mm
    assert r[0] == pytest.approx(p.start_gap_mm * 1e-3, abs=1e-15)
    hover = (t >= p.approach_s[1]) & (t <= p.ramp_s[0])
    np.testing.assert_allclose(r[hover], p.hover_gap_mm * 1e-3, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r[t >= p.ramp_s[1]], g2 * 1e-3, rtol=0, atol=1e-15)
    # rdot is the time derivative of r (central difference of the project's r). At the
    # blend ends r is C1, not C2: there rdot = 0 and the difference is O(h r'').
    h = 1e-6
    fd = (np.asarray(ref(jnp.asarray(t + h))[0]) - np.asarray(ref(jnp.asarray(t - h))[0])) / (2 * h)
    rd_max = np.abs(rd).max()
    assert rd_max > 0 and np.all(np.isfinite(r))
    ends = np.array([*p.approach_s, *p.ramp_s])
    at_end = np.isclose(t[:, None], ends[None, :], rtol=0, atol=1e-9).any(axis=1)
    np.testing.assert_allclose(rd[~at_end], fd[~at_end], rtol=0, atol=1e-8 * rd_max)
    assert np.all(np.abs(rd[at_end]) < 1e-12 * rd_max) and np.all(np.abs(fd[at_end]) < 1e-4 * rd_max)


# --------------------------------------------------------------------------- sensor


@jax.jit
def _run_sensor(sc, truth, z):
    """Feed ``truth`` (T, n_ax) through the sensor with standard-normal draws ``z``."""
    st0 = sens.sensor_init(truth[0])

    def step(st, x):
        k, s, n = x
        st, y, new = sens.sensor_step(sc, st, s, k, n)
        return st, (y, new)

    _, (y, new) = jax.lax.scan(step, st0, (jnp.arange(truth.shape[0]), truth, z))
    return y, new


def _consts(latency, period, std=0.0):
    return sens.SensorConsts(jnp.asarray(latency), jnp.asarray(period), jnp.asarray(std))


@pytest.mark.parametrize("latency,period", [(0, 1), (15, 1), (100, 1), (sens.BUFFER - 1, 1), (15, 40), (7, 3)])
def test_sensor_latency_and_hold_through_the_ring_buffer(latency, period):
    """Reading at tick k = true surface of tick k0 - latency, k0 the last sample tick
    (k0 = k - k mod period), the initial surface before that; over 4 buffer lengths so
    the ring buffer wraps several times."""
    T = 4 * sens.BUFFER + 9
    truth = np.cumsum(np.random.default_rng(1).normal(size=(T, 3)), axis=0)
    y, new = (np.asarray(a) for a in _run_sensor(_consts(latency, period), jnp.asarray(truth), jnp.zeros((T, 3))))
    k = np.arange(T)
    k0 = k - k % period
    np.testing.assert_array_equal(new, k % period == 0)
    np.testing.assert_array_equal(y, truth[np.maximum(k0 - latency, 0)])


def test_sensor_noise_statistics_and_hold():
    """Readings of a still surface: per-axis std = noise_std (3 %; the standard error
    is 0.5 %), zero mean, white in time, independent across axes; held between samples."""
    T, std = 20000, 5 * UM
    key = jax.random.PRNGKey(7)
    z = jax.vmap(lambda k: sens.noise(key, k, 3))(jnp.arange(T))
    truth = jnp.zeros((T, 3))
    y, _ = _run_sensor(_consts(15, 1, std), truth, z)
    y = np.asarray(y)
    n_lim = 4 / np.sqrt(T)  # 4 standard errors of a correlation / of a mean in std units
    np.testing.assert_allclose(y.std(axis=0), std, rtol=0.03)
    assert np.all(np.abs(y.mean(axis=0)) < n_lim * std)
    for a in range(3):
        assert abs(np.corrcoef(y[1:, a], y[:-1, a])[0, 1]) < n_lim
    c = np.corrcoef(y.T)
    assert np.all(np.abs(c[np.triu_indices(3, 1)]) < n_lim)
    # 25 Hz sampling: the noisy value is held for 40 ticks; fresh samples keep their std.
    yh, new = (np.asarray(a) for a in _run_sensor(_consts(15, 40, std), truth, z))
    k = np.arange(T)
    np.testing.assert_array_equal(yh, yh[k - k % 40])
    np.testing.assert_array_equal(yh[new], y[new])  # the same draw of the same tick
    np.testing.assert_allclose(yh[new].std(axis=0), std, rtol=0.15)  # 500 samples, SE 3 %


def test_sensor_params_become_whole_tick_consts():
    """SensorParams -> the sensor's ticks: 20 ms latency = 20 ticks, 25 Hz = every 40."""
    from mcengine.rollout import tick

    p = Params(sensor=SensorParams(latency_ms=20.0, rate_hz=25.0, noise_um=7.5))
    sc = tick.episode_consts(p, 0).sensor
    assert (int(sc.latency_steps), int(sc.period_steps)) == (20, 40)
    assert float(sc.noise_std) == pytest.approx(7.5e-6, rel=1e-15)


# --------------------------------------------------------------------------- exosystem


def _S(omegas):
    """blkdiag(0, S_w1, S_w2, S_w3), S_w = [[0, w], [-w, 0]] (SPEC §3)."""
    blocks = [np.zeros((1, 1))] + [np.array([[0.0, w], [-w, 0.0]]) for w in omegas]
    return scipy.linalg.block_diag(*blocks)


H = np.array([1.0, 1, 0, 1, 0, 1, 0])  # d = h' w picks the first row of each block


def test_omegas_transition_and_preview_rows_match_expm():
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(
        np.asarray(exo.omegas_from(1.2, 0.25)), [2 * np.pi * 1.2, 4 * np.pi * 1.2, 2 * np.pi * 0.25], rtol=1e-15
    )
    np.testing.assert_array_equal(np.asarray(exo.H_VEC), H)
    for _ in range(5):
        om = rng.uniform(0.5, 40.0, size=3)
        for t in (1e-3, 0.015, rng.uniform(0, 3)):
            want = scipy.linalg.expm(_S(om) * t)
            np.testing.assert_allclose(np.asarray(_transition(jnp.asarray(om), t)), want, rtol=0, atol=1e-13)
        times = 0.015 + 1e-3 * np.arange(26)
        rp, rv = (np.asarray(a) for a in _preview_rows(jnp.asarray(om), jnp.asarray(times)))
        want_p = np.stack([H @ scipy.linalg.expm(_S(om) * t) for t in times])
        want_v = np.stack([H @ _S(om) @ scipy.linalg.expm(_S(om) * t) for t in times])
        np.testing.assert_allclose(rp, want_p, rtol=0, atol=1e-13)
        np.testing.assert_allclose(rv, want_v, rtol=0, atol=1e-13 * om.max())


_tria = jax.jit(exo._tria)
_transition = jax.jit(exo.transition)
_preview_rows = jax.jit(exo.preview_rows)


def _sign_fix(L):
    """L with each column's sign chosen so that its diagonal is >= 0 (unique factor)."""
    d = np.sign(np.diag(L))
    return L * np.where(d == 0, 1.0, d)[None, :]


@pytest.mark.parametrize("k", [7, 14])
def test_tria_is_the_triangular_factor_of_numpy_qr(k):
    """_tria(M): lower triangular L with L L' = M M' (M: (7, k)), = R' of numpy's QR of
    M' up to column signs; rank-deficient M (zero rows, repeated columns) included."""
    rng = np.random.default_rng(k)
    cases = [rng.normal(size=(7, k)) * np.logspace(-6, 0, 7)[:, None]]
    M = rng.normal(size=(7, k))
    M[3] = 0.0  # a zero row: L has a zero column there
    cases.append(M)
    cases.append(np.repeat(rng.normal(size=(7, 1)), k, axis=1))  # rank 1
    for M in cases:
        L = np.asarray(_tria(jnp.asarray(M)))
        scale = np.abs(M @ M.T).max()
        assert np.abs(np.triu(L, 1)).max() <= 1e-14 * np.sqrt(scale)
        np.testing.assert_allclose(L @ L.T, M @ M.T, rtol=0, atol=1e-14 * scale)
        R = np.linalg.qr(M.T, mode="r")
        if np.linalg.matrix_rank(M) == 7:  # the factor is unique up to signs
            np.testing.assert_allclose(_sign_fix(L), _sign_fix(R[:7].T), rtol=0, atol=1e-14 * np.sqrt(scale))


def ref_kf(ys, new, Phi, q, r, y0, p0):
    """Covariance-form Kalman filter (Joseph update), numpy, written from the math."""
    w = np.zeros(7)
    w[0] = y0
    P = np.eye(7) * p0**2
    W, Ps = [], []
    for y, nw in zip(ys, new):
        w, P = Phi @ w, Phi @ P @ Phi.T + q * np.eye(7)
        if nw:
            K = P @ H / (H @ P @ H + r)
            w = w + K * (y - H @ w)
            I_KH = np.eye(7) - np.outer(K, H)
            P = I_KH @ P @ I_KH.T + r * np.outer(K, K)
        W.append(w)
        Ps.append(P)
    return np.asarray(W), np.asarray(Ps)


def test_square_root_kf_equals_covariance_form():
    """6000 ticks of a noisy 3-mode exosystem (with process noise), 1 kHz samples then
    a stretch held at 25 Hz: the square-root filter (Potter update, Householder
    re-triangularisation) vs a covariance-form KF.

    Measured |dw| max 8.4e-15 m. Asserted: 1e-12 m, i.e. about
    3e-9 of the state (~3e-4 m) and 5e-7 of the posterior sigma (~2 um): 100 x the
    rounding seen, while a real difference (a wrong Potter gamma, a missed predict on
    a held tick) moves w by ~1e-7 m. S S' = P to 1e-9 of max|P| at every tick (worst
    5.5e-11, in the first updates, where P drops by 1e4 along h in the covariance
    form's own cancellation) and 1e-11 at the end."""
    rng = np.random.default_rng(0)
    n, Ts, q, r, p0 = 6000, 1e-3, (0.1 * UM) ** 2, (5 * UM) ** 2, 300 * UM
    om = 2 * np.pi * np.array([1.2, 2.4, 0.25])
    Phi = scipy.linalg.expm(_S(om) * Ts)
    w = np.array([5e-5, 2e-4, -1e-4, 6e-5, 1e-5, 3e-4, -2e-4])
    ys = np.empty(n)
    for k in range(n):
        ys[k] = H @ w + 5 * UM * rng.standard_normal()
        w = Phi @ w + 0.1 * UM * rng.standard_normal(7)
    new = np.ones(n, bool)
    new[2000:4000] = np.arange(2000, 4000) % 40 == 0

    def step(kf, x):
        kf = exo.kf_step(kf, jnp.asarray(Phi), x[0], x[1], q, r)
        return kf, (kf.w, kf.S)

    kf0 = exo.kf_init(jnp.asarray(ys[0]), p0)
    _, (W, S) = jax.jit(lambda kf, x: jax.lax.scan(step, kf, x))(kf0, (jnp.asarray(ys), jnp.asarray(new)))
    W, S = np.asarray(W), np.asarray(S)
    W_ref, P_ref = ref_kf(ys, new, Phi, q, r, ys[0], p0)
    dw = np.abs(W - W_ref).max()
    assert dw < 1e-12, dw
    SS = np.einsum("kij,klj->kil", S, S)
    rel = np.abs(SS - P_ref).max(axis=(1, 2)) / np.abs(P_ref).max(axis=(1, 2))
    assert rel.max() < 1e-9 and rel[-1] < 1e-11, (rel.max(), rel[-1])
    # The filter does something: the estimate of the measured output tracks the data.
    assert np.sqrt(np.mean((W[-1000:] @ H - ys[-1000:]) ** 2)) < 6 * UM
    assert np.sqrt(P_ref[-1][0, 0]) < 10 * UM < p0
