"""Observers shared by the controller families (pure jax.numpy on per-axis arrays).

* :func:`luenberger`: the offset-free bias observer of §V, ``zeta = [p, v, a_hat]``.
* :class:`ExoConsts`, :func:`exo_consts`: one harmonic-exosystem Kalman filter per axis
  on the delayed sample (§III-B), split into its covariance (:func:`kf_bank_gain`, the
  same for every episode of one :class:`KFDesign`) and its estimate
  (:func:`kf_bank_mean`), with the delay-compensated preview rows (:func:`preview`).
* :func:`velocity_filter`: first-order filter of the delayed sample's finite difference
  (the impedance baseline's surface velocity).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.control import exosystem as exo

UM = 1e-6


def luenberger(Ts: float, m_nom: float, L, zeta, u_prev, p_meas):
    """One step of the offset-free observer: predict with ``u``, correct with ``y = p``.

    ``zeta``: (n_ax, 3) rows ``[p, v, a_hat]``; ``u_prev``, ``p_meas``: (n_ax,).
    Error dynamics ``(I - L C) A_zeta`` (similar to ``A_zeta - A_zeta L C``).
    """
    A = jnp.array([[1.0, Ts, 0.0], [0.0, 1.0, Ts], [0.0, 0.0, 1.0]])
    B = jnp.array([0.0, Ts / m_nom, 0.0])
    pred = zeta @ A.T + u_prev[:, None] * B[None, :]
    return pred + (p_meas - pred[:, 0])[:, None] * L[None, :]


class ExoConsts(NamedTuple):
    """Per-episode numbers of the exosystem KF bank and its preview (batchable)."""

    phi: jnp.ndarray  # (7, 7) e^{S Ts} at the assumed frequencies
    rows_p: jnp.ndarray  # (N+1, 7) h' e^{S (tau + i Ts)}: delay-compensated preview rows
    rows_v: jnp.ndarray  # (N+1, 7) h' S e^{S (tau + i Ts)}
    q_var: jnp.ndarray  # (n_ax,) process noise variance per step
    r_var: jnp.ndarray  # () measurement variance the filter is designed for
    p0: jnp.ndarray  # () initial state std


def exo_consts(params, horizon: int) -> ExoConsts:
    """The KF bank's constants at the controller's *assumed* frequencies and latency."""
    c, s, sen = params.controller, params.surface, params.sensor
    n_ax = params.plant.dof
    Ts = params.plant.timestep_s
    kf_r = (c.kf_r_um if c.kf_r_um is not None else max(sen.noise_um, 0.1)) * UM
    q_ax = [c.kf_q_um * UM] + [c.kf_q_lat_um * UM] * (n_ax - 1)
    tau = c.latency_ms * 1e-3
    where = (str(jax.dtypes.canonicalize_dtype(jnp.float64)), jax.config.jax_default_device, jax.default_backend())
    tables = _exo_tables_host(float(s.f_c_hz), float(s.f_r_hz), tau, Ts, horizon, where)
    f = f64
    return ExoConsts(*tables, f(np.square(q_ax)), f(kf_r**2), f(c.kf_p0_um * UM))


@functools.lru_cache(maxsize=4096)
def _exo_tables_host(f_c, f_r, tau, Ts, horizon, _where):
    """:func:`_exo_tables` as read-only float64 NumPy arrays, kept for points that repeat
    them (a sweep's or a derivative's set-ups of points whose frequencies and latency
    agree: one device call and three transfers each otherwise). ``_where``: the precision
    and device the call ran with, which its numbers depend on."""
    out = tuple(f64(x) for x in _exo_tables(f_c, f_r, tau + Ts * np.arange(horizon + 1), Ts))
    for x in out:
        x.flags.writeable = False
    return out


@jax.jit
def _exo_tables(f_c, f_r, times, Ts):
    """``e^{S Ts}`` and the preview rows at ``times`` (one compiled call per point instead
    of ~50 eager ops; products, sines and cosines only, no multiply-add for XLA to fuse:
    the same numbers as the eager ops). ``times``: NumPy, as ``tau + Ts * arange`` rounds
    in float64 either way."""
    omegas = exo.omegas_from(f_c, f_r)
    rows_p, rows_v = exo.preview_rows(omegas, times)
    return exo.transition(omegas, Ts), rows_p, rows_v


class KFDesign(NamedTuple):
    """What a KF bank's covariance reads (:func:`kf_bank_gain`): the part of
    :class:`ExoConsts` that episodes with one filter design share."""

    phi: jnp.ndarray  # (7, 7)
    q_var: jnp.ndarray  # (n_ax,)
    r_var: jnp.ndarray  # ()
    p0: jnp.ndarray  # ()


def kf_design(e: ExoConsts) -> KFDesign:
    return KFDesign(e.phi, e.q_var, e.r_var, e.p0)


def kf_bank_init(y0) -> jnp.ndarray:
    """One filter estimate per axis, started at the first reading: (n_ax, 7)."""
    return jax.vmap(exo.kf_mean_init)(y0)


def kf_bank_root_init(d: KFDesign) -> jnp.ndarray:
    """The bank's initial square roots, (n_ax, 7, 7)."""
    return jnp.broadcast_to(exo.kf_root_init(d.p0), d.q_var.shape + (exo.NW, exo.NW))


def kf_bank_gain(d: KFDesign, S, new):
    """Covariance step of every axis (:func:`exosystem.kf_gain`): ``(S, K)``, K (n_ax, 7)."""
    return jax.vmap(exo.kf_gain, in_axes=(0, None, None, 0, None))(S, d.phi, new, d.q_var, d.r_var)


def kf_bank_mean(w, phi, K, y, new):
    """Estimate step of every axis (:func:`exosystem.kf_mean`) with the gains ``K``."""
    return jax.vmap(exo.kf_mean, in_axes=(0, None, 0, 0, None))(w, phi, K, y, new)


def preview(rows_p, rows_v, w, use_preview):
    """Surface position and velocity previews on steps 1..N, each (n_ax, N).

    ``use_preview`` > 0: ``h' e^{S(tau + i Ts)} w`` over the horizon; otherwise a
    zero-order hold of the current (delay-compensated) estimate with zero ride velocity.
    """
    N = rows_p.shape[0] - 1
    d_hat = jnp.where(use_preview > 0, w @ rows_p[1:].T, (w @ rows_p[0])[:, None] + jnp.zeros(N))
    d_dot = jnp.where(use_preview > 0, w @ rows_v[1:].T, 0.0)
    return d_hat, d_dot


def current_estimate(rows_p, w):
    """The delay-compensated estimate of the surface now, (n_ax,)."""
    return w @ rows_p[0]


def velocity_alpha(cutoff_hz: float, sample_dt: float) -> float:
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * sample_dt)


def velocity_filter(y_prev, v_filt, y, new, alpha, sample_dt):
    """Filtered velocity of the delayed measurement; updated on fresh samples only.
    Returns ``(y_prev, v_filt)``."""
    raw_v = (y - y_prev) / sample_dt
    v_filt = jnp.where(new, v_filt + alpha * (raw_v - v_filt), v_filt)
    return jnp.where(new, y, y_prev), v_filt


def f64(x):
    """Constants are built in float64 (a float32 batch casts them, ``batched.cast_args``):
    NumPy arrays, as a family's ``consts`` runs on the host once per point (a JAX array
    would cost a device dispatch per constant); jitted code takes them as arguments."""
    return np.asarray(x, dtype=np.float64)
