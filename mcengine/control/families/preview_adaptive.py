"""Frequency-adaptive preview MPC (SPEC §3.5, paper §VIII-F "Cardiac-Rate Drift").

The preview MPC of :mod:`~mcengine.control.families.preview_mpc` whose exosystem
frequency follows an estimate ``f_hat`` of the cardiac rate instead of the assumed
``surface.f_c_hz``: every tick the KF transition ``e^{S Ts}`` and the delay-compensated
preview rows ``h' e^{S (tau + i Ts)}`` are rebuilt analytically from
``omegas = (2 pi f_hat, 4 pi f_hat, 2 pi f_r)`` (:func:`exo_at`); the KF, the bias
observer and the QP are preview_mpc's own.

The estimator is the paper's stand-in, a band-pass plus zero-crossing period tracker on
the (delayed, sample-and-held) surface reading, updated on fresh samples only:

* band-pass: two cascaded RBJ biquads centred on the assumed rate ``f_c_hz``, Q = 1,
  discretised at the sensor's sample period (respiration at 0.25 Hz attenuated ~22x,
  the 2nd harmonic ~3x, 1.2-1.6 Hz passed);
* an upward zero crossing of the filtered signal, armed by a dip below ``-HYST_M``
  (hysteresis against noise), is timed by linear interpolation between samples; the
  interval since the previous crossing is one period measurement ``T``;
* ``f_hat <- f_hat + GAIN (1/T - f_hat)`` when ``1/T`` lies in [``F_LO``, ``F_HI``];
  ``f_hat`` starts at the assumed rate (``controller.tracker_f0_hz`` sets another start;
  the band-pass stays centred on the assumed rate).

A constant phase lag of the band-pass does not bias a period, so the filter needs no
compensation. 1-DOF only.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mcengine.control import exosystem as exo
from mcengine.control import observers as obs
from mcengine.control.families import preview_mpc as pm
from mcengine.control.family import Family
from mcengine.control.observers import f64

BP_Q = 1.0  # band-pass quality factor (per section)
HYST_M = 20e-6  # arm a crossing below -20 µm (4 sigma of the nominal 5 µm sensor noise)
GAIN = 0.5  # weight of a new period measurement
F_LO, F_HI = 0.5, 3.0  # plausible cardiac rates, Hz (others are rejected; also the clamp)


class Consts(NamedTuple):
    base: pm.Consts
    times: jnp.ndarray  # (N+1,) tau + i Ts: the preview rows' times
    Ts: jnp.ndarray
    f_c0: jnp.ndarray  # initial estimate, Hz: controller.tracker_f0_hz, else the assumed rate
    f_r: jnp.ndarray  # assumed respiratory rate, Hz
    b: jnp.ndarray  # (3,) band-pass numerator
    a: jnp.ndarray  # (2,) band-pass denominator a1, a2 (a0 = 1)


class Tracker(NamedTuple):
    z: jnp.ndarray  # (2, 2) transposed-direct-form-II states of the two sections
    x_prev: jnp.ndarray  # band-passed value at the previous fresh sample
    t_prev: jnp.ndarray  # time of the previous fresh sample
    armed: jnp.ndarray  # bool: the signal dipped below -HYST_M since the last crossing
    t_cross: jnp.ndarray  # time of the last upward crossing (NaN: none yet)
    f_hat: jnp.ndarray  # estimated cardiac rate, Hz


class State(NamedTuple):
    base: pm.State
    S: jnp.ndarray  # (n_ax, 7, 7) the KF's square roots: its own, as its transition follows f_hat
    tr: Tracker


def bandpass(f0_hz: float, fs_hz: float, q: float = BP_Q):
    """RBJ band-pass biquad (0 dB peak) at centre ``f0_hz``, sample rate ``fs_hz``: (b, a1 a2)."""
    w0 = 2.0 * math.pi * f0_hz / fs_hz
    alpha = math.sin(w0) / (2.0 * q)
    a0 = 1.0 + alpha
    return [alpha / a0, 0.0, -alpha / a0], [-2.0 * math.cos(w0) / a0, (1.0 - alpha) / a0]


def exo_at(e: obs.ExoConsts, f_c, f_r, Ts, times) -> obs.ExoConsts:
    """The KF bank's constants with the transition and preview rows rebuilt at ``f_c`` (Hz)."""
    omegas = exo.omegas_from(f_c, f_r)
    rows_p, rows_v = exo.preview_rows(omegas, times)
    return e._replace(
        phi=exo.transition(omegas, Ts).astype(e.phi.dtype),
        rows_p=rows_p.astype(e.rows_p.dtype),
        rows_v=rows_v.astype(e.rows_v.dtype),
    )


def preview_times(params):
    Ts, c = params.plant.timestep_s, params.controller
    return f64(c.latency_ms * 1e-3 + Ts * np.arange(c.horizon + 1))  # NumPy: the same float64 rounding


def consts(params, static, switches) -> Consts:
    c = params.controller
    b, a = bandpass(params.surface.f_c_hz, params.sensor.rate_hz)
    return Consts(
        pm.consts(params, static, switches),
        preview_times(params),
        f64(params.plant.timestep_s),
        f64(params.surface.f_c_hz if c.tracker_f0_hz is None else c.tracker_f0_hz),
        f64(params.surface.f_r_hz),
        f64(b),
        f64(a),
    )


def init(static, cc: Consts, ob) -> State:
    y = ob.y[0]
    z = jnp.zeros((2, 2), y.dtype)
    tr = Tracker(
        z, jnp.zeros_like(y), jnp.zeros_like(y), jnp.asarray(False), jnp.full_like(y, jnp.nan), cc.f_c0.astype(y.dtype)
    )
    return State(pm.init(static, cc.base, ob), obs.kf_bank_root_init(obs.kf_design(cc.base.exo)), tr)


def _biquad(b, a, z, x):
    """One sample through one transposed-direct-form-II section: (y, z)."""
    y = b[0] * x + z[0]
    return y, jnp.stack([b[1] * x - a[0] * y + z[1], b[2] * x - a[1] * y])


def track(cc: Consts, tr: Tracker, y, t, new) -> Tracker:
    """One tick of the zero-crossing period tracker (changes only on a fresh sample).

    The input is the raw reading: the band-pass has no DC gain, and its start-up
    transient (the filter starts at rest on the first reading's offset) decays within
    about a period.
    """
    x, z0 = _biquad(cc.b, cc.a, tr.z[0], y)
    x, z1 = _biquad(cc.b, cc.a, tr.z[1], x)
    up = tr.armed & (tr.x_prev < 0.0) & (x >= 0.0)
    frac = -tr.x_prev / jnp.where(up, x - tr.x_prev, 1.0)
    t_c = tr.t_prev + frac * (t - tr.t_prev)
    period = t_c - tr.t_cross
    f_meas = 1.0 / jnp.where(up & (period > 0), period, jnp.inf)
    ok = up & jnp.isfinite(tr.t_cross) & (f_meas >= F_LO) & (f_meas <= F_HI)
    f_hat = jnp.clip(jnp.where(ok, tr.f_hat + GAIN * (f_meas - tr.f_hat), tr.f_hat), F_LO, F_HI)
    armed = jnp.where(up, False, tr.armed | (x < -HYST_M))
    nxt = Tracker(jnp.stack([z0, z1]), x, t + 0.0 * x, armed, jnp.where(up, t_c, tr.t_cross), f_hat)
    return Tracker(*(jnp.where(new, n, o) for n, o in zip(nxt, tr)))


def _base_consts(cc: Consts, f_hat) -> pm.Consts:
    return cc.base._replace(exo=exo_at(cc.base.exo, f_hat, cc.f_r, cc.Ts, cc.times))


def pre(static, cc: Consts, st: State, ob):
    tr = track(cc, st.tr, ob.y[0], ob.t, ob.new)
    base_cc = _base_consts(cc, tr.f_hat)
    S, K = obs.kf_bank_gain(obs.kf_design(base_cc.exo), st.S, ob.new)  # per episode (f_hat is)
    base, qp, u_direct = pm.pre(static, base_cc, st.base, ob._replace(shared=K))
    return State(base, S, tr), qp, u_direct


def post(static, cc: Consts, st: State, u_direct, x, usable):
    base, u, aux = pm.post(static, _base_consts(cc, st.tr.f_hat), st.base, u_direct, x, usable)
    return State(base, st.S, st.tr), u, aux._replace(f_hat=st.tr.f_hat)


FAMILY = Family(
    name="preview_adaptive",
    dofs=(1,),
    static_fields=pm.MPC_FIELDS,
    build=lambda view, switches: pm.build_static(view),
    consts=consts,
    init=init,
    pre=pre,
    post=post,
    qp=pm.qp,
    data_switches=("preview", "offset_free"),
)
