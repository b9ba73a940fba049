"""Task profile r_ref(t) (gap, positive above the surface) and metric windows (SPEC §2).

Half-cosine approach from ``start_gap`` to ``hover_gap`` over ``approach_s``, hover,
half-cosine ramp to ``depth`` over ``ramp_s``, hold. With ``hover_only`` the ramp
is omitted (drift study). Pure jax.numpy functions of time, SI units.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mcengine.params import TaskParams

MM = 1e-3


class Task(NamedTuple):
    g0: float
    g1: float
    g2: float
    a0: float
    a1: float
    b0: float
    b1: float


def make_task(p: TaskParams) -> Task:
    g2 = p.hover_gap_mm if p.hover_only else p.depth_mm
    return Task(p.start_gap_mm * MM, p.hover_gap_mm * MM, g2 * MM, *p.approach_s, *p.ramp_s)


def _blend(t, t0, t1, y0, y1):
    """Half-cosine from y0 (t<=t0) to y1 (t>=t1): value and time derivative."""
    T = t1 - t0
    x = jnp.clip((t - t0) / T, 0.0, 1.0)
    val = y0 + (y1 - y0) * 0.5 * (1.0 - jnp.cos(jnp.pi * x))
    inside = (t > t0) & (t < t1)
    der = jnp.where(inside, (y1 - y0) * 0.5 * jnp.pi / T * jnp.sin(jnp.pi * x), 0.0)
    return val, der


def reference(task: Task, t):
    """(r_ref(t), d r_ref/dt (t)); ``t`` may be an array."""
    v1, d1 = _blend(t, task.a0, task.a1, task.g0, task.g1)
    v2, d2 = _blend(t, task.b0, task.b1, 0.0, task.g2 - task.g1)
    return v1 + v2, d1 + d2
