"""Harmonic exosystem, its Kalman filter, delay forward-propagation and preview (§III-B).

``w' = S w``, ``d = h' w`` with ``S = blkdiag(0, S_wc, S_2wc, S_wr)`` and
``S_w = [[0, w], [-w, 0]]``. The state-transition ``e^{S t}`` is built
analytically (block rotations), so a frequency estimate can rebuild it every
step (frequency-adaptive preview) at the cost of a few trig evaluations.

The filter runs on the *delayed* sample: its estimate is of the surface at
``t - tau``; ``e^{S tau}`` carries it to now, and ``h' e^{S i Ts}`` previews
the horizon. Pure jax.numpy functions on a :class:`KFState` pytree.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

NW = 7
H_VEC = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0])  # numpy; cast to the state's dtype where used


class KFState(NamedTuple):
    """Estimate ``w`` and a square root ``S`` of its covariance (``P = S S'``)."""

    w: jnp.ndarray  # (7,)
    S: jnp.ndarray  # (7, 7), lower triangular after each prediction


def _rot(theta):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.array([[c, s], [-s, c]])


def transition(omegas, t):
    """``e^{S t}`` for mode frequencies ``omegas = (w_c, 2 w_c, w_r)`` (rad/s)."""
    Phi = jnp.zeros((NW, NW)).at[0, 0].set(1.0)
    for j in range(3):
        i = 1 + 2 * j
        Phi = Phi.at[i : i + 2, i : i + 2].set(_rot(omegas[j] * t))
    return Phi


def omegas_from(f_c, f_r):
    two_pi = 2.0 * jnp.pi
    return jnp.stack([two_pi * f_c, 2.0 * two_pi * f_c, two_pi * f_r])


def _tria(M):
    """Lower-triangular ``L`` with ``L L' = M M'`` (``M``: (7, k)), by unrolled Householder.

    The R factor of ``QR(M')`` without forming Q: plain array ops, so it vectorises
    under ``vmap`` on any backend (no batched LAPACK/cuSOLVER call per tick).
    """
    A = M.T  # (k, 7); A' A = M M'
    for j in range(NW):
        x = A[j:, j]
        nx = jnp.sqrt(jnp.sum(x * x))
        sgn = jnp.where(x[0] >= 0, 1.0, -1.0)
        v = x.at[0].add(sgn * nx)
        vv = jnp.sum(v * v)
        beta = jnp.where(vv > 0, 2.0 / vv, 0.0)  # a zero column needs no reflection
        A = A.at[j:, j:].add(-beta * jnp.outer(v, v @ A[j:, j:]))
    return A[:NW].T


def kf_root_init(p0_std) -> jnp.ndarray:
    """The initial square root ``S = p0 I`` (in ``p0_std``'s dtype)."""
    p0 = jnp.asarray(p0_std)
    return jnp.eye(NW, dtype=p0.dtype) * p0


def kf_mean_init(y0) -> jnp.ndarray:
    """The initial estimate: the bias state at the first reading ``y0``, (7,)."""
    y0 = jnp.asarray(y0)
    return jnp.zeros(NW, y0.dtype).at[0].set(y0)


def kf_init(y0, p0_std) -> KFState:
    return KFState(kf_mean_init(y0), kf_root_init(p0_std))


def kf_gain(S, Phi, new_sample, q_var, r_var):
    """The covariance half of :func:`kf_step`, which reads no measurement: predict
    ``P <- Phi P Phi' + q I`` on the square root (``S <- tria([Phi S, sqrt(q) I])``),
    then, on a fresh sample, Potter's square-root update for the scalar measurement
    ``y = h' w + v``. Returns ``(S, K)``; ``K`` is the gain of this tick's correction
    (zero without a fresh sample).

    A square-root filter rather than ``P - K h' P``: the prior is ~1e4 times the
    posterior along the measured direction in the first ticks, and the covariance
    form's cancellation loses the small directions in float32 (``Params.dtype``); on
    the square root the dynamic range is halved. In float64 the two forms agree to
    rounding. As the covariance depends only on (``Phi``, ``q_var``, ``r_var``, the
    initial ``S``, the sample times), the batched path runs it once per distinct filter
    design, not per episode (:class:`mcengine.control.family.Shared`).
    """
    M = jnp.concatenate([Phi @ S, jnp.sqrt(q_var) * jnp.eye(NW, dtype=S.dtype)], axis=1)
    S = _tria(M)
    h = jnp.asarray(H_VEC, S.dtype)
    phi = S.T @ h
    alpha = 1.0 / (phi @ phi + r_var)
    gamma = 1.0 / (1.0 + jnp.sqrt(alpha * r_var))
    K = alpha * (S @ phi)
    return jnp.where(new_sample, S - gamma * jnp.outer(K, phi), S), jnp.where(new_sample, K, 0.0)


def kf_mean(w, Phi, K, y, new_sample):
    """The estimate half of :func:`kf_step`: predict ``w <- Phi w``; correct with the
    gain ``K`` of :func:`kf_gain` only when a fresh (not held) sample arrived."""
    w = Phi @ w
    h = jnp.asarray(H_VEC, w.dtype)
    return jnp.where(new_sample, w + K * (y - h @ w), w)


def kf_step(kf: KFState, Phi, y, new_sample, q_var, r_var) -> KFState:
    """Predict one step; correct only when a fresh (not held) sample arrived."""
    S, K = kf_gain(kf.S, Phi, new_sample, q_var, r_var)
    return KFState(kf_mean(kf.w, Phi, K, y, new_sample), S)


def preview_rows(omegas, times):
    """Rows ``h' e^{S t}`` and ``h' S e^{S t}`` for each t in ``times``: (len, 7) each.

    Closed form: ``h`` picks the first row of each rotation block, so
    ``h' e^{S t} = [1, cos w1t, sin w1t, ...]`` and
    ``h' S e^{S t} = [0, -w1 sin w1t, w1 cos w1t, ...]``.
    """
    ang = times[:, None] * omegas[None, :]  # (T, 3)
    c, s = jnp.cos(ang), jnp.sin(ang)
    one = jnp.ones_like(times)[:, None]
    zero = jnp.zeros_like(one)
    rows_p = jnp.concatenate([one, jnp.stack([c, s], axis=-1).reshape(len(times), 6)], axis=1)
    wv = omegas[None, :]
    rows_v = jnp.concatenate([zero, jnp.stack([-wv * s, wv * c], axis=-1).reshape(len(times), 6)], axis=1)
    return rows_p, rows_v
