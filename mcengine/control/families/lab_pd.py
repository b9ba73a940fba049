"""Lab-frame PD (SPEC §3.1): tracks ``p_des = d_nom0 + r_ref(t)`` on every axis, ignoring d(t).

Gains are the impedance baseline's (``K_m``, ``B_m = sqrt(2 m K_m)``), so the two
baselines differ only in the frame they track.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from mcengine.control.family import Family, aux
from mcengine.control.observers import f64
from mcengine.scenario.task import make_task, reference

UM = 1e-6


class Static(NamedTuple):
    dof: int
    task: object


class Consts(NamedTuple):
    k_m: jnp.ndarray
    b_m: jnp.ndarray
    d_nom0: jnp.ndarray  # (n_ax,) nominal surface position held


def build(view, switches) -> Static:
    return Static(view["plant.dof"], make_task(view["task"]))


def consts(params, static: Static, switches) -> Consts:
    c = params.controller
    return Consts(
        f64(c.k_m),
        f64(math.sqrt(2.0 * params.plant.tip_mass_kg * c.k_m)),
        f64([params.surface.a0_um * UM] + [0.0] * (static.dof - 1)),
    )


def init(static, cc, ob):
    return ()


def axis_reference(static, t):
    """(r_ref, rdot_ref) on the insertion axis, zero on the lateral axes: each (n_ax,)."""
    r_ref, rdot_ref = reference(static.task, t)
    z = jnp.zeros(static.dof)
    return z.at[0].set(r_ref), z.at[0].set(rdot_ref)


def pd_command(k_m, b_m, d_nom0, ref, rdot, p, v):
    """The lab-frame PD law on each axis."""
    return k_m * (d_nom0 + ref - p) + b_m * (rdot - v)


def pre(static: Static, cc: Consts, state, ob):
    ref, rdot = axis_reference(static, ob.t)
    return state, None, pd_command(cc.k_m, cc.b_m, cc.d_nom0, ref, rdot, ob.p, ob.v)


def post(static: Static, cc: Consts, state, u_direct, x, usable):
    return state, u_direct, aux(static.dof, u_direct.dtype)


FAMILY = Family(
    name="lab_pd",
    dofs=(1, 3),
    static_fields=("plant.dof", "task"),
    build=build,
    consts=consts,
    init=init,
    pre=pre,
    post=post,
)
