"""Prescribed surface motion d(t) (SPEC §2): pure functions of (params, time, key).

``d_a(t) = a0 + A_c sin(phi_c(t) + psi1) + A_2c sin(2 phi_c(t) + psi2)
           + A_r sin(2 pi f_r t + psi3) [+ broadband + ectopic]``
with ``phi_c(t) = 2 pi * integral of f_c`` so that a frequency ramp stays phase
continuous. Lateral axes (3-DOF) carry the cardiac line only, in phase with each
other (``slip_phase``). Everything is SI (m, s) here.

The per-episode random parts (broadband sinusoid phases/frequencies, ectopic
beat time) are drawn once from the episode key by :func:`draw_surface`; the
resulting :class:`SurfaceTrue` pytree plus ``t`` fully determine d(t), so the
CPU path can evaluate the same waveform on a whole time grid and the batched
path one step at a time.

``surface.kind: recorded`` replaces the cardiac, second-harmonic, respiratory and
lateral-slip lines by a recorded trace (:mod:`mcengine.scenario.recorded`),
resampled once to a fixed table carried in :class:`SurfaceTrue` (``rec``, (3, N) in m)
and interpolated linearly at ``t mod rec_period`` inside jit; ``a0`` and the
broadband and ectopic components still add on top. A harmonic surface carries an
empty (3, 0) table: the branch is on that static shape, so the harmonic code path is
unchanged. Episodes batch together when their tables have the same length.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.params import SurfaceParams
from mcengine.scenario import recorded

N_BROADBAND = 24  # sinusoids in the band-limited component
UM = 1e-6


class SurfaceTrue(NamedTuple):
    """The true surface of one episode (all scalars, or (n_bb,) arrays)."""

    a0: jnp.ndarray
    f_c0: jnp.ndarray  # true cardiac frequency before/without drift
    f_c1: jnp.ndarray  # true cardiac frequency after the drift ramp
    t_drift0: jnp.ndarray
    t_drift1: jnp.ndarray
    a_c: jnp.ndarray
    a_2c: jnp.ndarray
    f_r: jnp.ndarray
    a_r: jnp.ndarray
    psi_c: jnp.ndarray
    psi_2c: jnp.ndarray
    psi_r: jnp.ndarray
    slip_x: jnp.ndarray
    slip_y: jnp.ndarray
    slip_phase: jnp.ndarray
    bb_amp: jnp.ndarray  # (N_BROADBAND,)
    bb_freq: jnp.ndarray  # (N_BROADBAND,)
    bb_phase: jnp.ndarray  # (N_BROADBAND,)
    ect_amp: jnp.ndarray
    ect_t: jnp.ndarray
    ect_width: jnp.ndarray
    rec: jnp.ndarray  # (3, N) recorded (z, x, y) in m on its periodic grid; (3, 0) if harmonic
    rec_period: jnp.ndarray  # period of the recorded table, s (1 if harmonic, unused)


class SurfacePoint(NamedTuple):
    """The deterministic part of a surface (NumPy leaves, built without JAX dispatch) and
    the bounds of its random draws: :class:`SurfaceTrue` less ``bb_freq``, ``bb_phase``
    and ``ect_t``. Stacks along a batch axis like any pytree."""

    a0: np.ndarray
    f_c0: np.ndarray
    f_c1: np.ndarray
    t_drift0: np.ndarray
    t_drift1: np.ndarray
    a_c: np.ndarray
    a_2c: np.ndarray
    f_r: np.ndarray
    a_r: np.ndarray
    psi_c: np.ndarray
    psi_2c: np.ndarray
    psi_r: np.ndarray
    slip_x: np.ndarray
    slip_y: np.ndarray
    slip_phase: np.ndarray
    bb_amp: np.ndarray  # (N_BROADBAND,)
    ect_amp: np.ndarray
    ect_width: np.ndarray
    rec: np.ndarray  # (3, N)
    rec_period: np.ndarray
    bb_lo: np.ndarray  # broadband frequencies are uniform on [bb_lo, bb_hi), Hz
    bb_hi: np.ndarray
    ect_lo: np.ndarray  # the ectopic beat's time is uniform on [ect_lo, ect_hi), s
    ect_hi: np.ndarray


def surface_point(p: SurfaceParams, contact_window: tuple[float, float], Ts: float = 1e-3) -> SurfacePoint:
    """Everything of the surface that does not depend on the episode key (pure NumPy)."""
    f0 = p.f_c_hz * (1.0 + p.detune)
    f1 = p.drift_to_hz if p.drift else f0
    lo, hi = p.broadband_band_hz
    c0, c1 = contact_window
    if p.kind == "recorded":
        table, period = recorded.resampled(p.trace, Ts)
    else:
        table, period = np.zeros((3, 0)), 1.0
    f = np.asarray
    # Each sinusoid has RMS amp/sqrt(2): equal amplitudes give the requested total RMS.
    bb_amp = np.full((N_BROADBAND,), p.broadband_um * UM * np.sqrt(2.0 / N_BROADBAND))
    return SurfacePoint(
        a0=f(p.a0_um * UM),
        f_c0=f(f0),
        f_c1=f(f1),
        t_drift0=f(p.drift_window_s[0]),
        t_drift1=f(p.drift_window_s[1]),
        a_c=f(p.a_c_um * UM),
        a_2c=f(p.a_2c_um * UM),
        f_r=f(p.f_r_hz),
        a_r=f(p.a_r_um * UM),
        psi_c=f(p.phase_c),
        psi_2c=f(p.phase_2c),
        psi_r=f(p.phase_r),
        slip_x=f(p.slip_x_um * UM),
        slip_y=f(p.slip_y_um * UM),
        slip_phase=f(p.slip_phase),
        bb_amp=bb_amp,
        ect_amp=f(p.ectopic_um * UM if p.ectopic else 0.0),
        ect_width=f(p.ectopic_width_s),
        rec=f(table, dtype=float),
        rec_period=f(period),
        bb_lo=f(lo),
        bb_hi=f(hi),
        ect_lo=f(c0 + 0.5),
        ect_hi=f(max(c0 + 0.5, c1 - 0.5)),
    )


def draw_from(sp: SurfacePoint, key_bb: jax.Array, key_ect: jax.Array) -> SurfaceTrue:
    """The episode's surface: ``sp`` plus its random draws (traceable; ``sp`` may be traced)."""
    kf, kp = jax.random.split(key_bb)
    bb_freq = jax.random.uniform(kf, (N_BROADBAND,), minval=sp.bb_lo, maxval=sp.bb_hi)
    bb_phase = jax.random.uniform(kp, (N_BROADBAND,), maxval=2 * jnp.pi)
    ect_t = jax.random.uniform(key_ect, (), minval=sp.ect_lo, maxval=sp.ect_hi)
    fixed = {k: jnp.asarray(getattr(sp, k)) for k in SurfaceTrue._fields if k in SurfacePoint._fields}
    return SurfaceTrue(bb_freq=bb_freq, bb_phase=bb_phase, ect_t=ect_t, **fixed)


def draw_surface(
    p: SurfaceParams, key_bb: jax.Array, key_ect: jax.Array, contact_window: tuple[float, float], Ts: float = 1e-3
) -> SurfaceTrue:
    """:func:`draw_from` of :func:`surface_point`."""
    return draw_from(surface_point(p, contact_window, Ts), key_bb, key_ect)


def table_key(p: SurfaceParams, Ts: float) -> int:
    """The recorded table's length (0 if harmonic): episodes batch only with equal ones."""
    return recorded.table_len(p.trace, Ts) if p.kind == "recorded" else 0


def _wrap(cycles):
    """2 pi times the fractional part of a cycle count: a phase in [0, 2 pi).

    Wrapping in cycles (before the multiplication by 2 pi) keeps the sine's argument
    below 2 pi however long the episode: in float32 the rounding of a ~5e3 rad phase no
    longer adds to that of t and of the cycle count (max surface error over 600 s
    0.39 -> 0.25 um, tests/test_kernels.py); in float64 the change is ~3e-16 m."""
    return 2.0 * jnp.pi * (cycles - jnp.floor(cycles))


def cardiac_cycles(s: SurfaceTrue, t):
    """integral_0^t f_c, f_c ramping linearly f_c0 -> f_c1 on [t0, t1] (cycles, unwrapped)."""
    t0, t1 = s.t_drift0, s.t_drift1
    tc = jnp.clip(t, t0, t1)
    slope = (s.f_c1 - s.f_c0) / (t1 - t0)
    return s.f_c0 * t + 0.5 * slope * (tc - t0) ** 2 + (s.f_c1 - s.f_c0) * jnp.maximum(t - t1, 0.0)


def cardiac_phase(s: SurfaceTrue, t):
    """phi_c(t) = 2 pi * integral_0^t f_c, wrapped to [0, 2 pi) (see :func:`_wrap`)."""
    return _wrap(cardiac_cycles(s, t))


def recorded_at(s: SurfaceTrue, t):
    """The recorded table (z, x, y) linearly interpolated at ``t mod rec_period``, (3,)."""
    n = s.rec.shape[-1]
    u = (t / s.rec_period - jnp.floor(t / s.rec_period)) * n  # in [0, n]
    i0 = jnp.floor(u)
    w = u - i0
    i = jnp.mod(i0.astype(jnp.int32), n)
    return s.rec[:, i] * (1.0 - w) + s.rec[:, jnp.mod(i + 1, n)] * w


def _extras(s: SurfaceTrue, t):
    """Broadband and ectopic components (axial)."""
    z = jnp.sum(s.bb_amp * jnp.sin(_wrap(s.bb_freq * t) + s.bb_phase))
    x = (t - s.ect_t) / s.ect_width
    return z + s.ect_amp * jnp.where(jnp.abs(x) < 0.5, 0.5 * (1.0 + jnp.cos(2.0 * jnp.pi * x)), 0.0)


def surface(s: SurfaceTrue, t, dof: int):
    """True prescribed surface position, shape (dof,) in axis order (z[, x, y])."""
    if s.rec.shape[-1] > 0:  # recorded (a static shape: the harmonic path below is untouched)
        r = recorded_at(s, t)
        z = s.a0 + r[0] + _extras(s, t)
        return z[None] if dof == 1 else jnp.stack([z, r[1], r[2]])
    phi = cardiac_phase(s, t)
    z = (
        s.a0
        + s.a_c * jnp.sin(phi + s.psi_c)
        + s.a_2c * jnp.sin(2.0 * phi + s.psi_2c)
        + s.a_r * jnp.sin(_wrap(s.f_r * t) + s.psi_r)
    )
    z = z + jnp.sum(s.bb_amp * jnp.sin(_wrap(s.bb_freq * t) + s.bb_phase))
    # Ectopic beat: one extra raised-cosine pulse of the given width.
    x = (t - s.ect_t) / s.ect_width
    z = z + s.ect_amp * jnp.where(jnp.abs(x) < 0.5, 0.5 * (1.0 + jnp.cos(2.0 * jnp.pi * x)), 0.0)
    if dof == 1:
        return z[None]
    slip = jnp.sin(phi + s.slip_phase)
    return jnp.stack([z, s.slip_x * slip, s.slip_y * slip])
