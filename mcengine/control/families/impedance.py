"""Delayed-feedback impedance (SPEC §3.2): tracks ``y(t - tau) + r_ref(t)`` with the
filtered velocity of the delayed measurement; ``K_m = 10 N/m``, ``B_m = sqrt(2 m K_m)``."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from mcengine.control import observers as obs
from mcengine.control.families.lab_pd import Static, axis_reference, build  # the same static part
from mcengine.control.family import Family, aux
from mcengine.control.observers import f64


class Consts(NamedTuple):
    k_m: jnp.ndarray
    b_m: jnp.ndarray
    vel_alpha: jnp.ndarray
    sample_dt: jnp.ndarray  # seconds between fresh sensor samples


class State(NamedTuple):
    y_prev: jnp.ndarray  # (n_ax,) previous fresh sample
    v_filt: jnp.ndarray  # (n_ax,)


def consts(params, static, switches) -> Consts:
    c = params.controller
    dt = 1.0 / params.sensor.rate_hz
    return Consts(
        f64(c.k_m),
        f64(math.sqrt(2.0 * params.plant.tip_mass_kg * c.k_m)),
        f64(obs.velocity_alpha(c.vel_filter_hz, dt)),
        f64(dt),
    )


def init(static, cc, ob) -> State:
    return State(ob.y + 0.0, jnp.zeros_like(ob.y))


def pre(static: Static, cc: Consts, st: State, ob):
    y_prev, v_filt = obs.velocity_filter(st.y_prev, st.v_filt, ob.y, ob.new, cc.vel_alpha, cc.sample_dt)
    ref, rdot = axis_reference(static, ob.t)
    u = cc.k_m * (ob.y + ref - ob.p) + cc.b_m * (v_filt + rdot - ob.v)
    return State(y_prev, v_filt), None, u


def post(static: Static, cc: Consts, st: State, u_direct, x, usable):
    return st, u_direct, aux(static.dof, u_direct.dtype, d_hat=st.y_prev)


FAMILY = Family(
    name="impedance",
    dofs=(1,),
    static_fields=("plant.dof", "task"),
    build=build,
    consts=consts,
    init=init,
    pre=pre,
    post=post,
)
