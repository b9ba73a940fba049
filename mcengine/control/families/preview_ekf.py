"""Frequency-adaptive preview MPC with an extended Kalman filter on the cardiac rate.

The paper (§VIII-F) calls its zero-crossing tracker a stand-in and names an EKF or a
frequency-locked loop as the estimator needed; this is the EKF. The exosystem state is
augmented with the cardiac angular rate, ``x = [w (7), w_c]``::

    w_{k+1} = e^{S(w_c) Ts} w_k,    w_c,{k+1} = w_c,k + n_k,    y_k = h' w_k + v_k

(``S(w_c) = blkdiag(0, S_wc, S_2wc, S_wr)``, the respiratory rate stays the assumed
one). Prediction every tick with the Jacobian of the transition (``jax.jacfwd`` of the
analytic block rotations), a Joseph-form update on fresh samples only, the same sensor
and process noise on ``w`` as the fixed-frequency KF, and a random walk on ``w_c``.
The preview rows are rebuilt from ``w_c`` every tick
(:func:`~mcengine.control.families.preview_adaptive.exo_at`); the bias observer and the QP
are preview_mpc's own.

Why an EKF rather than a SOGI-FLL: the EKF estimates the rate *jointly* with the
harmonic state the preview already uses, so the fundamental, its 2nd harmonic (whose
phase runs at twice the rate, doubling the information on ``w_c``) and the respiratory
line all inform ``w_c``, and between sparse (25 Hz) samples it propagates the model
rather than a filter's held input; a SOGI-FLL on the raw reading would need its own
band-pass against respiration and would add a second, unsynchronised phase estimate.

Tuning (a design choice, not fitted to the paper): ``W_RW`` = 1e-3 rad/s per tick
random walk, about the rate change per tick of a 1.2 -> 1.6 Hz ramp over 3 s
(0.84 rad/s^2 x 1 ms); initial rate sigma ``W0_STD`` = 2 pi x 0.2 rad/s; the estimate
is clamped to [0.5, 3] Hz. Float64 is its design arithmetic (a covariance-form filter
on an 8-state with entries of 1e-8 m^2 beside 1 (rad/s)^2).
1-DOF only.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcengine.control import exosystem as exo
from mcengine.control import mpc
from mcengine.control import observers as obs
from mcengine.control.families import preview_mpc as pm
from mcengine.control.families.preview_adaptive import F_HI, F_LO, exo_at, preview_times
from mcengine.control.family import Family, aux
from mcengine.control.observers import f64

W_RW = 1e-3  # rad/s per tick, random walk of the cardiac rate
W0_STD = 2.0 * math.pi * 0.2  # rad/s, initial rate uncertainty
TWO_PI = 2.0 * math.pi


class Consts(NamedTuple):
    base: pm.Consts
    times: jnp.ndarray  # (N+1,) tau + i Ts
    Ts: jnp.ndarray
    w_c0: jnp.ndarray  # assumed cardiac rate, rad/s (initial estimate)
    f_r: jnp.ndarray  # assumed respiratory rate, Hz
    q_diag: jnp.ndarray  # (8,) process noise variance per tick
    p0_diag: jnp.ndarray  # (8,) initial variance


class EKF(NamedTuple):
    x: jnp.ndarray  # (8,) [w, w_c]
    P: jnp.ndarray  # (8, 8)


class State(NamedTuple):
    ekf: EKF
    zeta: jnp.ndarray  # (1, 3) bias observer [p, v, a_hat]
    u_prev: jnp.ndarray  # (1,)


def consts(params, static, switches) -> Consts:
    base = pm.consts(params, static, switches)
    q, p0 = float(base.exo.q_var[0]), float(base.exo.p0) ** 2
    return Consts(
        base,
        preview_times(params),
        f64(params.plant.timestep_s),
        f64(TWO_PI * params.surface.f_c_hz),
        f64(params.surface.f_r_hz),
        f64([q] * exo.NW + [W_RW**2]),
        f64([p0] * exo.NW + [W0_STD**2]),
    )


def init(static, cc: Consts, ob) -> State:
    dt = ob.y.dtype
    x = jnp.zeros(exo.NW + 1, dt).at[0].set(ob.y[0]).at[exo.NW].set(cc.w_c0)
    return State(
        EKF(x, jnp.diag(cc.p0_diag).astype(dt)),
        jnp.stack([ob.p, ob.v, jnp.zeros_like(ob.p)], axis=1),
        jnp.zeros_like(ob.p),
    )


def _f(x, Ts, f_r):
    omegas = exo.omegas_from(x[exo.NW] / TWO_PI, f_r)
    return jnp.concatenate([exo.transition(omegas, Ts).astype(x.dtype) @ x[: exo.NW], x[exo.NW :]])


def ekf_step(cc: Consts, kf: EKF, y, new) -> EKF:
    """Predict one tick; correct (Joseph form) on a fresh sample; clamp the rate."""
    F = jax.jacfwd(_f)(kf.x, cc.Ts, cc.f_r)
    x = _f(kf.x, cc.Ts, cc.f_r)
    P = F @ kf.P @ F.T + jnp.diag(cc.q_diag)
    h = jnp.concatenate([jnp.asarray(exo.H_VEC, x.dtype), jnp.zeros(1, x.dtype)])
    r = cc.base.exo.r_var
    Ph = P @ h
    K = Ph / (h @ Ph + r)
    x_u = x + K * (y - h @ x)
    IKh = jnp.eye(exo.NW + 1, dtype=x.dtype) - jnp.outer(K, h)
    P_u = IKh @ P @ IKh.T + r * jnp.outer(K, K)
    x, P = jnp.where(new, x_u, x), jnp.where(new, P_u, P)
    x = x.at[exo.NW].set(jnp.clip(x[exo.NW], TWO_PI * F_LO, TWO_PI * F_HI))
    return EKF(x, 0.5 * (P + P.T))


def _base_consts(cc: Consts, w_c) -> pm.Consts:
    return cc.base._replace(exo=exo_at(cc.base.exo, w_c / TWO_PI, cc.f_r, cc.Ts, cc.times))


def pre(static, cc: Consts, st: State, ob):
    ekf = ekf_step(cc, st.ekf, ob.y[0], ob.new)
    base = _base_consts(cc, ekf.x[exo.NW])
    zeta, x0, a_hat, p_des, d_dot = pm.track(static, base, st.zeta, st.u_prev, ekf.x[None, : exo.NW], ob)
    qp = mpc.qp_vectors(static.mats, x0[0], a_hat[0], p_des[0], d_dot[0], base.u_max, base.v_max)
    return State(ekf, zeta, st.u_prev), qp, None


def post(static, cc: Consts, st: State, u_direct, x, usable):
    w_c = st.ekf.x[exo.NW]
    d_now = obs.current_estimate(_base_consts(cc, w_c).exo.rows_p, st.ekf.x[None, : exo.NW])
    u = x[:1]
    return st._replace(u_prev=u), u, aux(1, u.dtype, d_hat=d_now, f_hat=w_c / TWO_PI)


FAMILY = Family(
    name="preview_ekf",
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
