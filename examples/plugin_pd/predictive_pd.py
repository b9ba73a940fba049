"""A user's controller family, outside mcengine: a relative PD with a predictor for the
sensing delay (the "Smith predictor" idea applied to the delayed surface measurement).

The surface reading arrives ``tau`` late; this controller extrapolates it over the
delay with the filtered velocity of the readings, ``s_hat = y + tau * v_y``, and tracks
``s_hat + r_ref`` with the impedance gains. It needs no QP.

Run it with mcengine's harness, seeds and metrics, on either backend::

    PYTHONPATH=examples/plugin_pd mcengine sweep examples/plugin_pd/table1_plugin.yaml

(``controllers: [predictive_pd:FAMILY]`` names it by import path.)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from mcengine.control.family import Family, aux
from mcengine.scenario.task import make_task, reference


class Static(NamedTuple):
    task: object


class Consts(NamedTuple):
    k_m: jnp.ndarray
    b_m: jnp.ndarray
    tau: jnp.ndarray  # latency the controller assumes, s
    alpha: jnp.ndarray  # velocity filter coefficient per fresh sample
    sample_dt: jnp.ndarray


class State(NamedTuple):
    y_prev: jnp.ndarray
    v_filt: jnp.ndarray


def build(view, switches) -> Static:
    return Static(make_task(view["task"]))


def consts(params, static, switches) -> Consts:
    c = params.controller
    dt = 1.0 / params.sensor.rate_hz
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return Consts(
        f(c.k_m),
        f(math.sqrt(2.0 * params.plant.tip_mass_kg * c.k_m)),
        f(c.latency_ms * 1e-3),
        f(1.0 - math.exp(-2.0 * math.pi * c.vel_filter_hz * dt)),
        f(dt),
    )


def init(static, cc, ob) -> State:
    return State(ob.y + 0.0, jnp.zeros_like(ob.y))


def pre(static, cc: Consts, st: State, ob):
    raw_v = (ob.y - st.y_prev) / cc.sample_dt
    v = jnp.where(ob.new, st.v_filt + cc.alpha * (raw_v - st.v_filt), st.v_filt)
    y_prev = jnp.where(ob.new, ob.y, st.y_prev)
    s_hat = ob.y + cc.tau * v  # the reading carried over the delay
    r_ref, rdot_ref = reference(static.task, ob.t)
    u = cc.k_m * (s_hat + r_ref - ob.p) + cc.b_m * (v + rdot_ref - ob.v)
    return State(y_prev, v), None, u


def post(static, cc, st: State, u_direct, x, usable):
    return st, u_direct, aux(1, u_direct.dtype, d_hat=st.y_prev + cc.tau * st.v_filt)


FAMILY = Family(
    name="predictive_pd", dofs=(1,), static_fields=("task",), build=build, consts=consts, init=init, pre=pre, post=post
)
