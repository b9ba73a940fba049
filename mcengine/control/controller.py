"""Per-tick controllers: lab-frame PD, delayed-feedback impedance, preview MPC (SPEC §3).

One tick is split around the QP solve so that the CPU path (OSQP) and the batched
path (JAX ADMM / closed form) share every equation and differ only in the solver::

    state, qp, u_direct = control_pre(structure, consts, state, obs)
    solution            = <solver>(qp)            # MPC family only
    state, u_cmd        = control_post(structure, consts, state, solution_x, ok)

``Structure`` is static (the controller family and switches, the constant QP
matrices); ``CtrlConsts`` holds the per-episode numbers that may vary across a
batch (latency assumed, observer/KF tuning, bounds, ...). Everything is a pure
function of jax.numpy pytrees. Axis order is (z[, x, y]); ``u`` excludes the
gravity feed-forward, which ``control_post`` adds on z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.control import exosystem as exo
from mcengine.control import mpc
from mcengine.control.registry import ControllerSpec
from mcengine.params import GRAVITY, Params
from mcengine.scenario.task import Task, make_task, reference

UM = 1e-6


@dataclass(frozen=True, eq=False)
class Structure:
    """Static part of a controller: what is traced into the compiled step."""

    spec: ControllerSpec
    dof: int
    N: int
    Ts: float
    m_nom: float
    mats: mpc.MPCMatrices | None
    task: Task
    coupled: mpc.Coupled3 | None = None  # 3-DOF lateral MPC: the one QP over z, x, y
    key: tuple = ()  # the parameters it was built from: equal keys, equal structures

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, Structure) and self.key == other.key

    @property
    def fallback(self) -> bool:
        """3-DOF QP controllers hold-and-decay on an infeasible solve (SPEC §3.4);
        the 1-DOF MPC has no fallback: its episode ends with ``qp_infeasible``."""
        return self.dof == 3 and self.spec.uses_qp

    @property
    def qp_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, A) of the QP this controller solves every tick."""
        if self.coupled is not None:
            return self.coupled.H, self.coupled.A
        return self.mats.H, self.mats.A

    @property
    def n_ax(self) -> int:
        return self.dof

    @property
    def uses_qp(self) -> bool:
        return self.spec.uses_qp


class CtrlConsts(NamedTuple):
    """Per-episode controller numbers (batchable leaves)."""

    phi: jnp.ndarray  # (7, 7) e^{S Ts} at the assumed frequencies
    rows_p: jnp.ndarray  # (N+1, 7) h' e^{S (tau + i Ts)}: delay-compensated preview rows
    rows_v: jnp.ndarray  # (N+1, 7) h' S e^{S (tau + i Ts)}
    kf_q_var: jnp.ndarray  # (n_ax,)
    kf_r_var: jnp.ndarray
    kf_p0: jnp.ndarray
    L: jnp.ndarray  # (3,)
    k_m: jnp.ndarray
    b_m: jnp.ndarray
    vel_alpha: jnp.ndarray
    sample_dt: jnp.ndarray  # seconds between fresh sensor samples
    u_max: jnp.ndarray
    v_max: jnp.ndarray
    d_nom0: jnp.ndarray  # (n_ax,) nominal surface position the lab-frame PD holds
    v_facet: jnp.ndarray  # facet bound of the lateral shear octagon, m/s
    decay: jnp.ndarray  # fallback: per-tick geometric decay of the held command
    preview: jnp.ndarray  # 1.0: horizon-propagated reference; 0.0: zero-order hold
    offset_free: jnp.ndarray  # 1.0: Luenberger a_hat; 0.0: a_hat = 0


class CtrlState(NamedTuple):
    kf: exo.KFState  # leaves with a leading (n_ax,) axis
    zeta: jnp.ndarray  # (n_ax, 3) observer [p, v, a_hat]
    u_prev: jnp.ndarray  # (n_ax,)
    y_prev: jnp.ndarray  # (n_ax,) previous fresh sample (velocity filter)
    v_filt: jnp.ndarray  # (n_ax,)
    u_hold: jnp.ndarray  # (n_ax,) last command of a successful solve (fallback)
    n_infeasible: jnp.ndarray  # consecutive infeasible solves
    n_fallback: jnp.ndarray  # total fallback ticks


class Aux(NamedTuple):
    """Per-tick controller diagnostics for the metrics."""

    slack: jnp.ndarray  # max shear slack of the solve (m/s), 0 without slack
    fallback: jnp.ndarray  # bool: this tick's command came from the fallback


class Obs(NamedTuple):
    """What the controller sees at tick k."""

    k: jnp.ndarray
    p: jnp.ndarray  # (n_ax,) tip position (encoder)
    v: jnp.ndarray  # (n_ax,) tip velocity (encoder)
    y: jnp.ndarray  # (n_ax,) delayed, noisy, held surface sample
    new: jnp.ndarray  # bool: y is a fresh sample


def make_structure(params: Params, spec: ControllerSpec) -> Structure:
    c = params.controller
    Ts = params.plant.timestep_s
    m_nom = params.plant.tip_mass_kg
    mats = mpc.build(c.horizon, Ts, m_nom, c.q_p, c.q_v, c.r) if spec.uses_qp else None
    coupled = None
    if spec.uses_qp and spec.lateral == "mpc":
        coupled = mpc.build_coupled(mats, spec.shear_rows, c.rho_s)
    task = make_task(params.task)
    key = structure_key(params, spec)
    return Structure(spec, params.plant.dof, c.horizon, Ts, m_nom, mats, task, coupled, key)


def structure_key(params: Params, spec: ControllerSpec) -> tuple:
    """Everything :func:`make_structure` reads: controllers with equal keys share
    one compiled tick / rollout (the ablation switches are data, not structure)."""
    c = params.controller
    return (spec.structure, params.plant.dof, c.horizon, c.q_p, c.q_v, c.r,
            c.rho_s if spec.shear_rows == "soft" else None, params.plant.tip_mass_kg,
            params.plant.timestep_s, make_task(params.task))


def make_consts(params: Params, spec: ControllerSpec) -> CtrlConsts:
    """Per-episode numbers (float64; a float32 batch casts them, ``batched.cast_args``).
    The 2x2 ablation switches are data, not structure, so the four variants share one
    compiled rollout (and one batched call)."""
    c, s, sen = params.controller, params.surface, params.sensor
    n_ax = params.plant.dof
    m_nom = params.plant.tip_mass_kg
    kf_r = (c.kf_r_um if c.kf_r_um is not None else max(sen.noise_um, 0.1)) * UM
    q_ax = [c.kf_q_um * UM] + [c.kf_q_lat_um * UM] * (n_ax - 1)
    sample_dt = 1.0 / sen.rate_hz
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    Ts = params.plant.timestep_s
    omegas = f(exo.omegas_from(s.f_c_hz, s.f_r_hz))
    tau = c.latency_ms * 1e-3
    rows_p, rows_v = exo.preview_rows(omegas, tau + Ts * jnp.arange(c.horizon + 1))
    return CtrlConsts(
        phi=f(exo.transition(omegas, Ts)),
        rows_p=f(rows_p),
        rows_v=f(rows_v),
        kf_q_var=f(np.square(q_ax)),
        kf_r_var=f(kf_r**2),
        kf_p0=f(c.kf_p0_um * UM),
        L=f(c.observer_gain),
        k_m=f(c.k_m),
        b_m=f(math.sqrt(2.0 * m_nom * c.k_m)),
        vel_alpha=f(1.0 - math.exp(-2.0 * math.pi * c.vel_filter_hz * sample_dt)),
        sample_dt=f(sample_dt),
        u_max=f(c.u_max_N),
        v_max=f(c.v_max_mm_s * 1e-3),
        d_nom0=f([s.a0_um * UM] + [0.0] * (n_ax - 1)),
        v_facet=f(mpc.facet_bound(c.v_shear_mm_s * 1e-3, c.facet_backoff)),
        decay=f(c.fallback_decay),
        preview=f(1.0 if spec.preview else 0.0),
        offset_free=f(1.0 if spec.offset_free else 0.0),
    )


def control_init(st: Structure, cc: CtrlConsts, p0, v0, y0) -> CtrlState:
    n = st.n_ax
    kf = jax.vmap(exo.kf_init, in_axes=(0, None))(y0, cc.kf_p0)
    zeta = jnp.stack([p0, v0, jnp.zeros_like(p0)], axis=1)
    z = jnp.zeros(n, dtype=p0.dtype)
    zero = jnp.zeros((), jnp.int32)
    return CtrlState(kf, zeta, z, y0 + 0.0, z, z, zero, zero)


def _observer(st: Structure, cc: CtrlConsts, zeta, u_prev, p_meas):
    """Luenberger offset-free observer (§V): predict with u, correct with y = p."""
    Ts = st.Ts
    A = jnp.array([[1.0, Ts, 0.0], [0.0, 1.0, Ts], [0.0, 0.0, 1.0]])
    B = jnp.array([0.0, Ts / st.m_nom, 0.0])
    pred = zeta @ A.T + u_prev[:, None] * B[None, :]
    return pred + (p_meas - pred[:, 0])[:, None] * cc.L[None, :]


def control_pre(st: Structure, cc: CtrlConsts, cs: CtrlState, ob: Obs):
    """Observers, references and either a direct command or the QP vectors."""
    spec = st.spec
    t = ob.k * st.Ts
    r_ref, rdot_ref = reference(st.task, t)
    # Exosystem KF on the delayed sample (every family keeps it; cheap, and it
    # makes every controller's state the same pytree).
    kf = jax.vmap(exo.kf_step, in_axes=(0, None, 0, None, 0, None))(
        cs.kf, cc.phi, ob.y, ob.new, cc.kf_q_var, cc.kf_r_var)
    zeta = _observer(st, cc, cs.zeta, cs.u_prev, ob.p)
    # Filtered velocity of the delayed measurement (impedance baseline).
    raw_v = (ob.y - cs.y_prev) / cc.sample_dt
    v_filt = jnp.where(ob.new, cs.v_filt + cc.vel_alpha * (raw_v - cs.v_filt), cs.v_filt)
    y_prev = jnp.where(ob.new, ob.y, cs.y_prev)
    cs = cs._replace(kf=kf, zeta=zeta, y_prev=y_prev, v_filt=v_filt)
    ref_ax = jnp.zeros(st.n_ax).at[0].set(r_ref)
    rdot_ax = jnp.zeros(st.n_ax).at[0].set(rdot_ref)

    if spec.family == "lab_pd":  # fixed lab-frame setpoint on every axis
        u = cc.k_m * (cc.d_nom0 + ref_ax - ob.p) + cc.b_m * (rdot_ax - ob.v)
        return cs, None, u
    if spec.family == "impedance":
        u = cc.k_m * (ob.y + ref_ax - ob.p) + cc.b_m * (v_filt + rdot_ax - ob.v)
        return cs, None, u

    # Preview MPC. Preview: h' e^{S(tau + i Ts)} w over the horizon; otherwise a
    # zero-order hold of the current (delay-compensated) estimate, zero ride velocity.
    N = st.N
    rows_p, rows_v = cc.rows_p, cc.rows_v
    w = kf.w  # (n_ax, 7)
    d_hat = jnp.where(cc.preview > 0, w @ rows_p[1:].T, (w @ rows_p[0])[:, None] + jnp.zeros(N))
    d_dot = jnp.where(cc.preview > 0, w @ rows_v[1:].T, 0.0)
    r_fut, _ = reference(st.task, t + st.Ts * jnp.arange(1, N + 1))
    # Ride the estimated surface (the KF's bias state already carries the surface
    # offset a0) at the task's gap on the insertion axis.
    p_des = d_hat.at[0].add(r_fut)  # (n_ax, N)
    a_hat = jnp.where(cc.offset_free > 0, zeta[:, 2], 0.0)
    x0 = jnp.stack([ob.p, ob.v], axis=1)  # (n_ax, 2)
    if st.coupled is not None:
        qp = mpc.coupled_vectors(st.coupled, x0, a_hat, p_des, d_dot, cc.u_max, cc.v_max, cc.v_facet)
        return cs, qp, None
    qp = mpc.qp_vectors(st.mats, x0[0], a_hat[0], p_des[0], d_dot[0], cc.u_max, cc.v_max)
    u_lat = None
    if st.dof == 3:  # axial-only: lab-frame PD on the lateral axes
        u_lat = cc.k_m * (cc.d_nom0 - ob.p) - cc.b_m * ob.v
    return cs, qp, u_lat


def control_post(st: Structure, cc: CtrlConsts, cs: CtrlState, u_direct, sol_x, qp_ok):
    """Turn the solver output (or the direct command) into the actuator command.

    Returns ``(state, u_cmd, aux)``; ``u_cmd`` includes the gravity feed-forward on z.
    For 3-DOF QP controllers an unusable solve (``qp_ok`` false) holds the last good
    command and decays it geometrically while infeasibility persists.
    """
    zero = jnp.zeros(())
    qp_ok = jnp.asarray(qp_ok, bool)
    if not st.spec.uses_qp:
        u = u_direct
        aux = Aux(zero, jnp.asarray(False))
    else:
        N = st.N
        if st.coupled is not None:
            u = jnp.stack([sol_x[0], sol_x[N], sol_x[2 * N]])
            slack = jnp.max(sol_x[3 * N:]) if st.coupled.rows == "soft" else zero
        elif st.dof == 3:
            u = jnp.concatenate([sol_x[:1], u_direct[1:]])
            slack = zero
        else:
            u = sol_x[:1]
            slack = zero
        if st.fallback:
            # Hold-and-decay applies to the axes the QP commands (axial-only: z; its
            # lateral lab-frame PD keeps running).
            from_qp = jnp.ones(st.n_ax, bool) if st.coupled is not None else jnp.arange(st.n_ax) == 0
            n_inf = jnp.where(qp_ok, 0, cs.n_infeasible + 1)
            held = cs.u_hold * cc.decay ** n_inf
            u = jnp.where(qp_ok | ~from_qp, u, held)
            cs = cs._replace(u_hold=jnp.where(qp_ok, u, cs.u_hold), n_infeasible=n_inf,
                             n_fallback=cs.n_fallback + (~qp_ok))
            slack = jnp.where(qp_ok, slack, 0.0)
        aux = Aux(slack, ~qp_ok)
    cs = cs._replace(u_prev=u)
    u_cmd = u.at[0].add(st.m_nom * GRAVITY)
    return cs, u_cmd, aux
