"""Preview relative-motion MPC (SPEC §3.3): exosystem KF preview through the sensing delay,
offset-free bias observer, condensed QP on the insertion axis (§VI-B).

Switches: ``preview`` (horizon-propagated reference vs zero-order hold) and
``offset_free`` (Luenberger ``a_hat`` vs ``a_hat = 0``) are per-episode data, so the
2x2 ablation variants share one compiled rollout; ``lateral`` (3-DOF ``axial_only``:
the lab-frame PD on x, y) is static. The MPC's initial state is the tip's measured
position and velocity; the observer supplies ``a_hat``.

An unusable solve ends a 1-DOF episode (``qp_infeasible``); in 3-DOF (axial-only) the
QP's axis holds its last good command and decays it (:func:`hold_and_decay`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from mcengine.control import mpc
from mcengine.control import observers as obs
from mcengine.control.families.lab_pd import pd_command
from mcengine.control.family import Family, QPSpec, Shared, aux, hold_and_decay
from mcengine.control.observers import f64
from mcengine.scenario.task import make_task, reference

UM = 1e-6
MPC_FIELDS = (
    "plant.dof",
    "plant.timestep_s",
    "plant.tip_mass_kg",
    "controller.horizon",
    "controller.q_p",
    "controller.q_v",
    "controller.r",
    "task",
)


class Static(NamedTuple):
    dof: int
    N: int
    Ts: float
    m_nom: float
    mats: mpc.MPCMatrices
    task: object


class Consts(NamedTuple):
    exo: obs.ExoConsts
    L: jnp.ndarray  # (3,) observer gain
    u_max: jnp.ndarray
    v_max: jnp.ndarray
    preview: jnp.ndarray  # 1.0: horizon-propagated reference; 0.0: zero-order hold
    offset_free: jnp.ndarray  # 1.0: Luenberger a_hat; 0.0: a_hat = 0
    k_m: jnp.ndarray  # lateral lab-frame PD (3-DOF axial-only)
    b_m: jnp.ndarray
    d_nom0: jnp.ndarray  # (n_ax,)
    decay: jnp.ndarray  # fallback: per-tick geometric decay of the held command


class State(NamedTuple):
    w: jnp.ndarray  # (n_ax, 7) exosystem KF estimate per axis (its covariance: KF_SHARED)
    zeta: jnp.ndarray  # (n_ax, 3) observer [p, v, a_hat]
    u_prev: jnp.ndarray  # (n_ax,)
    u_hold: jnp.ndarray  # (n_ax,) last command of a usable solve (fallback)
    n_infeasible: jnp.ndarray  # consecutive unusable solves
    n_fallback: jnp.ndarray  # total fallback ticks


def build_static(view) -> Static:
    N, Ts, m = view["controller.horizon"], view["plant.timestep_s"], view["plant.tip_mass_kg"]
    mats = mpc.build(N, Ts, m, view["controller.q_p"], view["controller.q_v"], view["controller.r"])
    return Static(view["plant.dof"], N, Ts, m, mats, make_task(view["task"]))


def consts(params, static, switches) -> Consts:
    c = params.controller
    m_nom = params.plant.tip_mass_kg
    return Consts(
        exo=obs.exo_consts(params, c.horizon),
        L=f64(c.observer_gain),
        u_max=f64(c.u_max_N),
        v_max=f64(c.v_max_mm_s * 1e-3),
        preview=f64(1.0 if switches.get("preview", True) else 0.0),
        offset_free=f64(1.0 if switches.get("offset_free", True) else 0.0),
        k_m=f64(c.k_m),
        b_m=f64(math.sqrt(2.0 * m_nom * c.k_m)),
        d_nom0=f64([params.surface.a0_um * UM] + [0.0] * (static.dof - 1)),
        decay=f64(c.fallback_decay),
    )


def init(static, cc: Consts, ob) -> State:
    z = jnp.zeros_like(ob.p)
    zero = jnp.zeros((), jnp.int32)
    zeta = jnp.stack([ob.p, ob.v, z], axis=1)
    return State(obs.kf_bank_init(ob.y), zeta, z, z, zero, zero)


def kf_shared(mpc_consts) -> Shared:
    """The exosystem KF bank's covariance as the family's :class:`Shared` recursion
    (output: the gains ``K``, (n_ax, 7)); ``mpc_consts(consts)`` is the family's
    :class:`Consts` (the coupled and force families hold it as ``consts.mpc``)."""
    return Shared(
        consts=lambda cc: obs.kf_design(mpc_consts(cc).exo),
        init=lambda static, d: obs.kf_bank_root_init(d),
        step=lambda static, d, S, new: obs.kf_bank_gain(d, S, new),
    )


KF_SHARED = kf_shared(lambda cc: cc)


def observe(static, cc: Consts, st: State, ob):
    """Both observers one step (the KF's estimate with this tick's gains ``ob.shared``);
    the MPC's references over the horizon.

    Returns ``(state, x0 (n_ax, 2), a_hat (n_ax,), p_des (n_ax, N), d_dot (n_ax, N))``:
    ride the estimated surface (the KF's bias state carries the offset a0) at the task's
    gap on the insertion axis.
    """
    w = obs.kf_bank_mean(st.w, cc.exo.phi, ob.shared, ob.y, ob.new)
    zeta, x0, a_hat, p_des, d_dot = track(static, cc, st.zeta, st.u_prev, w, ob)
    return st._replace(w=w, zeta=zeta), x0, a_hat, p_des, d_dot


def track(static, cc: Consts, zeta, u_prev, w, ob):
    """The bias observer one step and the MPC's references from an exosystem estimate
    ``w`` (n_ax, 7) previewed by ``cc.exo.rows_p/rows_v`` (shared with the
    frequency-adaptive families, which pass their own rows).

    Returns ``(zeta, x0, a_hat, p_des, d_dot)`` as :func:`observe`.
    """
    zeta = obs.luenberger(static.Ts, static.m_nom, cc.L, zeta, u_prev, ob.p)
    d_hat, d_dot = obs.preview(cc.exo.rows_p, cc.exo.rows_v, w, cc.preview)
    r_fut, _ = reference(static.task, ob.t + static.Ts * jnp.arange(1, static.N + 1))
    p_des = d_hat.at[0].add(r_fut)
    a_hat = jnp.where(cc.offset_free > 0, zeta[:, 2], 0.0)
    x0 = jnp.stack([ob.p, ob.v], axis=1)
    return zeta, x0, a_hat, p_des, d_dot


def pre(static: Static, cc: Consts, st: State, ob):
    st, x0, a_hat, p_des, d_dot = observe(static, cc, st, ob)
    qp = mpc.qp_vectors(static.mats, x0[0], a_hat[0], p_des[0], d_dot[0], cc.u_max, cc.v_max)
    u_lat = None
    if static.dof == 3:  # axial-only: lab-frame PD on the lateral axes
        u_lat = pd_command(cc.k_m, cc.b_m, cc.d_nom0, 0.0, 0.0, ob.p, ob.v)
    return st, qp, u_lat


def post(static: Static, cc: Consts, st: State, u_direct, x, usable):
    d_now = obs.current_estimate(cc.exo.rows_p, st.w)
    if static.dof == 1:
        u = x[:1]
        return st._replace(u_prev=u), u, aux(1, u.dtype, d_hat=d_now)
    u = jnp.concatenate([x[:1], u_direct[1:]])
    u, u_hold, n_inf, n_fb = hold_and_decay(
        u, usable, st.u_hold, st.n_infeasible, st.n_fallback, cc.decay, jnp.arange(static.dof) == 0
    )
    st = st._replace(u_prev=u, u_hold=u_hold, n_infeasible=n_inf, n_fallback=n_fb)
    return st, u, aux(static.dof, u.dtype, fallback=jnp.logical_not(usable), d_hat=d_now)


def qp(static: Static) -> QPSpec:
    return QPSpec(static.mats.H, static.mats.A, "end" if static.dof == 1 else "fallback")


FAMILY = Family(
    name="preview_mpc",
    dofs=(1, 3),
    static_fields=MPC_FIELDS,
    build=lambda view, switches: build_static(view),
    consts=consts,
    init=init,
    pre=pre,
    post=post,
    qp=qp,
    data_switches=("preview", "offset_free"),
    shared=KF_SHARED,
)
