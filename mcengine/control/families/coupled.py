"""3-DOF coupled preview MPC (SPEC §3.4): one QP over ``[U_z, U_x, U_y (, s)]`` with
per-axis exosystem KFs and bias observers, and the lateral shear octagon.

Switch ``rows`` (static): ``none`` (``no_row``: lateral preview + offset-free, no facet
rows), ``hard`` (8 facet rows ``c_j' rdot_lat,i <= v_facet`` on predicted steps 1..N)
or ``soft`` (one shared slack per step, unbounded above, weight ``rho_s``). An unusable
solve holds the last good command on every axis and decays it.

The soft QP embeds the other two (``merged``): an episode's facet rows get an infinite
bound where it has none (``none``), its slack is pinned at 0 where it has none (``hard``),
and the optimum is the one of its own QP. So on a platform that merges structures
(:data:`mcengine.rollout.batched.MERGE_PLATFORMS`) the three share one program.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mcengine.control import mpc
from mcengine.control.families import preview_mpc as pm
from mcengine.control.family import Family, QPSpec, aux, hold_and_decay
from mcengine.control.observers import current_estimate, f64


class Static(NamedTuple):
    base: pm.Static
    qp: mpc.Coupled3


class Consts(NamedTuple):
    mpc: pm.Consts
    v_facet: jnp.ndarray  # facet bound of the lateral shear octagon, m/s
    facets: jnp.ndarray  # () bool: the episode's own rows include the facets (hard, soft)
    soft: jnp.ndarray  # () bool: ... and its slack (soft); the built QP may hold more (merged)


def build(view, switches) -> Static:
    base = pm.build_static(view)
    return Static(base, mpc.build_coupled(base.mats, switches["rows"], view["controller.rho_s"]))


def consts(params, static: Static, switches) -> Consts:
    c = params.controller
    rows = switches["rows"]
    return Consts(
        pm.consts(params, static.base, switches),
        f64(mpc.facet_bound(c.v_shear_mm_s * 1e-3, c.facet_backoff)),
        jnp.asarray(rows != "none"),
        jnp.asarray(rows == "soft"),
    )


def init(static: Static, cc: Consts, ob):
    return pm.init(static.base, cc.mpc, ob)


def pre(static: Static, cc: Consts, st, ob):
    st, x0, a_hat, p_des, d_dot = pm.observe(static.base, cc.mpc, st, ob)
    qp = mpc.coupled_vectors(
        static.qp, x0, a_hat, p_des, d_dot, cc.mpc.u_max, cc.mpc.v_max, cc.v_facet, cc.facets, cc.soft
    )
    return st, qp, None


def post(static: Static, cc: Consts, st, u_direct, x, usable):
    N = static.base.N
    u = jnp.stack([x[0], x[N], x[2 * N]])
    slack = jnp.where(cc.soft, jnp.max(x[3 * N :]), 0.0) if static.qp.rows == "soft" else jnp.zeros((), x.dtype)
    u, u_hold, n_inf, n_fb = hold_and_decay(
        u, usable, st.u_hold, st.n_infeasible, st.n_fallback, cc.mpc.decay, jnp.ones(3, bool)
    )
    st = st._replace(u_prev=u, u_hold=u_hold, n_infeasible=n_inf, n_fallback=n_fb)
    d_now = current_estimate(cc.mpc.exo.rows_p, st.w)
    return st, u, aux(3, u.dtype, slack=jnp.where(usable, slack, 0.0), fallback=jnp.logical_not(usable), d_hat=d_now)


def qp(static: Static) -> QPSpec:
    # merged, the hard QP's slack (one per predicted step) is pinned by its rows
    pinned = static.base.N if static.qp.rows == "soft" else 0
    return QPSpec(static.qp.H, static.qp.A, "fallback", pinned)


FAMILY = Family(
    name="coupled",
    dofs=(3,),
    static_fields=pm.MPC_FIELDS + ("controller.rho_s",),
    build=build,
    consts=consts,
    init=init,
    pre=pre,
    post=post,
    qp=qp,
    shared=pm.kf_shared(lambda cc: cc.mpc),
    merged=(("rows", "soft"),),
)
