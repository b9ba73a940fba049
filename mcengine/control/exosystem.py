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

NW = 7
H_VEC = jnp.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0])


class KFState(NamedTuple):
    w: jnp.ndarray  # (7,)
    P: jnp.ndarray  # (7, 7)


def _rot(theta):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.array([[c, s], [-s, c]])


def transition(omegas, t):
    """``e^{S t}`` for mode frequencies ``omegas = (w_c, 2 w_c, w_r)`` (rad/s)."""
    Phi = jnp.zeros((NW, NW)).at[0, 0].set(1.0)
    for j in range(3):
        i = 1 + 2 * j
        Phi = Phi.at[i:i + 2, i:i + 2].set(_rot(omegas[j] * t))
    return Phi


def omegas_from(f_c, f_r):
    two_pi = 2.0 * jnp.pi
    return jnp.stack([two_pi * f_c, 2.0 * two_pi * f_c, two_pi * f_r])


def kf_init(y0, p0_std) -> KFState:
    w = jnp.zeros(NW).at[0].set(y0)
    return KFState(w, jnp.eye(NW) * p0_std**2)


def kf_predict(kf: KFState, Phi, q_var) -> KFState:
    return KFState(Phi @ kf.w, Phi @ kf.P @ Phi.T + q_var * jnp.eye(NW))


def kf_update(kf: KFState, y, r_var) -> KFState:
    """Scalar measurement ``y = h' w + v``: rank-one covariance update, symmetrised."""
    Ph = kf.P @ H_VEC
    s = H_VEC @ Ph + r_var
    K = Ph / s
    w = kf.w + K * (y - H_VEC @ kf.w)
    P = kf.P - jnp.outer(K, Ph)
    return KFState(w, 0.5 * (P + P.T))


def kf_step(kf: KFState, Phi, y, new_sample, q_var, r_var) -> KFState:
    """Predict one step; correct only when a fresh (not held) sample arrived."""
    pred = kf_predict(kf, Phi, q_var)
    upd = kf_update(pred, y, r_var)
    return KFState(jnp.where(new_sample, upd.w, pred.w), jnp.where(new_sample, upd.P, pred.P))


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
