"""Force-constrained preview MPC, 1-DOF (SPEC §3.6, the paper's "Complete Contact-Force
Trade-off" and "Hardware-Realism Ablation").

The preview MPC (:mod:`.preview_mpc`: same observers, references and matrices) plus the
contact-force row on every predicted step i = 1..N, with the controller's quasi-static
contact model ``F = K_env (s - p)``::

    p_{k+i} (+ s_i) >= s_hat_{k+i} - F_max / K_env

``K_env`` is the nominal stiffness of the plant's contact preset
(``plant.k_env_nominal``: 11.4 N/m default, 16 N/m ``stiff_contact``); ``k_env_ratio``
is a plant mismatch the controller does not know. ``F_max = inf`` gives a row with a
``-inf`` bound (no cap).

Switch ``soft`` (static): hard rows (an unusable solve holds the last good command and
decays it, :func:`hold_and_decay`) or a per-step slack ``s >= 0`` (unbounded above,
weight ``controller.rho_f``), feasible by construction with respect to the row.

``controller.force_sensor`` (per-episode data): the bound is corrected by the sensed-minus-
predicted force gap ``g = f_meas - K_env max(0, d_hat_now - p)``, held over the horizon:
``F_max -> F_max - g`` (``f_meas``: the tip's constraint force of the previous step plus
N(0, ``sensor.force_noise_mN``), :attr:`Obs.f`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mcengine.control import mpc
from mcengine.control.families import preview_mpc as pm
from mcengine.control.family import Family, QPSpec, aux, hold_and_decay
from mcengine.control.observers import current_estimate, f64
from mcengine.scenario.task import reference


class Static(NamedTuple):
    base: pm.Static
    qp: mpc.ForceQP


class Consts(NamedTuple):
    mpc: pm.Consts
    f_max: jnp.ndarray  # N (inf: no cap)
    k_env: jnp.ndarray  # the controller's contact stiffness, N/m
    sensed: jnp.ndarray  # 1.0: bound corrected by the sensed force gap


def build(view, switches) -> Static:
    base = pm.build_static(view)
    return Static(base, mpc.build_force(base.mats, bool(switches["soft"]), view["controller.rho_f"]))


def consts(params, static: Static, switches) -> Consts:
    c = params.controller
    return Consts(
        pm.consts(params, static.base, switches),
        f64(c.f_max_mN * 1e-3),
        f64(params.plant.k_env_nominal),
        f64(1.0 if c.force_sensor else 0.0),
    )


def init(static: Static, cc: Consts, ob):
    return pm.init(static.base, cc.mpc, ob)


def force_gap(cc: Consts, d_now, p, f_meas):
    """Sensed minus predicted (quasi-static) contact force, N."""
    return f_meas - cc.k_env * jnp.maximum(d_now - p, 0.0)


def pre(static: Static, cc: Consts, st, ob):
    b = static.base
    st, x0, a_hat, p_des, d_dot = pm.observe(b, cc.mpc, st, ob)
    r_fut, _ = reference(b.task, ob.t + b.Ts * jnp.arange(1, b.N + 1))
    s_hat = p_des[0] - r_fut  # the previewed surface over the horizon
    gap = force_gap(cc, current_estimate(cc.mpc.exo.rows_p, st.w)[0], ob.p[0], ob.f[0])
    cap = cc.f_max - cc.sensed * gap
    qp = mpc.force_vectors(
        static.qp, x0[0], a_hat[0], p_des[0], d_dot[0], cc.mpc.u_max, cc.mpc.v_max, s_hat - cap / cc.k_env
    )
    return st, qp, None


def post(static: Static, cc: Consts, st, u_direct, x, usable):
    N = static.base.N
    u = x[:1]
    slack = jnp.max(x[N:]) if static.qp.soft else jnp.zeros((), x.dtype)
    u, u_hold, n_inf, n_fb = hold_and_decay(
        u, usable, st.u_hold, st.n_infeasible, st.n_fallback, cc.mpc.decay, jnp.ones(1, bool)
    )
    st = st._replace(u_prev=u, u_hold=u_hold, n_infeasible=n_inf, n_fallback=n_fb)
    d_now = current_estimate(cc.mpc.exo.rows_p, st.w)
    return st, u, aux(1, u.dtype, slack=jnp.where(usable, slack, 0.0), fallback=jnp.logical_not(usable), d_hat=d_now)


def qp(static: Static) -> QPSpec:
    return QPSpec(static.qp.H, static.qp.A, "fallback")


FAMILY = Family(
    name="force_mpc",
    dofs=(1,),
    static_fields=pm.MPC_FIELDS + ("controller.rho_f",),
    build=build,
    consts=consts,
    init=init,
    pre=pre,
    post=post,
    qp=qp,
    shared=pm.kf_shared(lambda cc: cc.mpc),
)
