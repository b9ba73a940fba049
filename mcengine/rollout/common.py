"""What both execution paths build identically for one episode.

Random streams: the episode key is ``fold_in(PRNGKey(ROOT), seed)`` and each
stream is ``fold_in(episode_key, STREAM)``; per-tick draws fold in the tick
index. So an episode's randomness depends on its seed only (paired across
controllers and grid points, independent of batching and chunking), and the
CPU path can reproduce the batched path's streams exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine import metrics
from mcengine.control import controller as ctl
from mcengine.control.registry import ControllerSpec
from mcengine.params import Params
from mcengine.scenario import sensor as sens
from mcengine.scenario import surface as surf
from mcengine.scenario.task import reference

ROOT = 20260514
STREAM_SENSOR, STREAM_TIP, STREAM_BROADBAND, STREAM_ECTOPIC, STREAM_FORCE = range(5)
DIVERGED_GAP_M = 0.05  # |r| beyond 5 cm (100x the task's scale) counts as diverged

STATUS_OK, STATUS_QP_INFEASIBLE, STATUS_DIVERGED = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_QP_INFEASIBLE: "qp_infeasible", STATUS_DIVERGED: "diverged"}


def bad_state(xp, p, v, s, sdot):
    """True when the plant state is non-finite or the gap has run away (-> ``diverged``).

    ``xp`` is ``numpy`` (CPU loop, per tick on the host) or ``jax.numpy`` (batched).
    """
    finite = xp.all(xp.isfinite(p)) & xp.all(xp.isfinite(v)) & xp.all(xp.isfinite(s)) \
        & xp.all(xp.isfinite(sdot))
    return ~finite | (xp.abs(p[0] - s[0]) > DIVERGED_GAP_M)


def signals(task, t, p, v, s, sdot, qfrc_tip, slack, fallback) -> metrics.Signals:
    """The metric signals of one tick from the plant state at t and the tip's
    constraint force of the step taken from it (both paths; vmap it over a trace)."""
    r_ref, rdot_ref = reference(task, t)
    rel_v = v - sdot
    return metrics.Signals(
        t=t, e=r_ref - (p[0] - s[0]), edot=rdot_ref - rel_v[0],
        e_lat=jnp.linalg.norm(p[1:] - s[1:]), shear=jnp.linalg.norm(rel_v[1:]),
        force=qfrc_tip[0], friction=jnp.linalg.norm(qfrc_tip[1:]), slack=slack, fallback=fallback)


class Keyed:
    """An unhashable static object (pytrees, in_axes) carried into an ``lru_cache``d
    compile, compared and hashed by ``key`` alone."""

    def __init__(self, value, key):
        self.value, self.key = value, key

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, Keyed) and self.key == other.key


def layout_key(*trees) -> tuple:
    """Tree structure, shapes and dtypes: what a compiled function depends on."""
    return tuple((str(jax.tree.structure(t)), tuple((jnp.shape(x), str(jnp.result_type(x)))
                                                    for x in jax.tree.leaves(t))) for t in trees)


def episode_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(ROOT), seed)


def stream(key: jax.Array, which: int) -> jax.Array:
    return jax.random.fold_in(key, which)


class EpisodeConsts(NamedTuple):
    """Per-episode numbers for the world side (batchable leaves)."""

    surface: surf.SurfaceTrue
    sensor: sens.SensorConsts
    tip_noise_std: jnp.ndarray
    key: jax.Array
    win: jnp.ndarray  # (W, 2) metric windows, s
    v_budget: jnp.ndarray  # shear budget for the violation metric, m/s


def n_steps(params: Params) -> int:
    return int(round(params.duration_s / params.plant.timestep_s))


def episode_consts(params: Params, seed) -> EpisodeConsts:
    """World-side constants of one episode; ``seed`` may be traced (vmapped over seeds)."""
    key = episode_key(seed)
    s = surf.draw_surface(params.surface, stream(key, STREAM_BROADBAND), stream(key, STREAM_ECTOPIC),
                          params.task.contact_window_s)
    Ts_ms = params.plant.timestep_s * 1e3
    sc = sens.SensorConsts(
        latency_steps=jnp.asarray(int(round(params.sensor.latency_ms / Ts_ms))),
        period_steps=jnp.asarray(int(round(1000.0 / params.sensor.rate_hz / Ts_ms))),
        noise_std=jnp.asarray(params.sensor.noise_um * 1e-6),
    )
    return EpisodeConsts(s, sc, jnp.asarray(params.sensor.tip_noise_um * 1e-6), key,
                         jnp.asarray(metrics.windows(params.task)),
                         jnp.asarray(params.controller.v_shear_mm_s * 1e-3))


def initial_positions(params: Params, ec: EpisodeConsts, dof: int):
    """(tip position, tissue position) at t = 0, each (n_ax,): tip at the start gap."""
    s0 = surf.surface(ec.surface, jnp.asarray(0.0), dof)
    tip0 = s0.at[0].add(params.task.start_gap_mm * 1e-3)
    return tip0, s0


def draws(ec: EpisodeConsts, k, n_ax: int):
    """Standard-normal draws of tick k: (surface sensor, tip encoder), each (n_ax,).

    The batched path calls this inside its scan; the CPU path vmaps it over all
    ticks once per episode (same values, no per-tick RNG dispatch on the host).
    """
    return (sens.noise(stream(ec.key, STREAM_SENSOR), k, n_ax),
            sens.noise(stream(ec.key, STREAM_TIP), k, n_ax))


def tick_pre(structure: ctl.Structure, cc: ctl.CtrlConsts, ec: EpisodeConsts,
             cs: ctl.CtrlState, ss: sens.SensorState, k, p, v, s_true, z_s, z_p):
    """Sensor + controller up to the QP, for tick k, given the plant state and draws."""
    ss, y, new = sens.sensor_step(ec.sensor, ss, s_true, k, z_s)
    ob = ctl.Obs(k, p + ec.tip_noise_std * z_p, v, y, new)
    cs, qp, u_direct = ctl.control_pre(structure, cc, cs, ob)
    return cs, ss, qp, u_direct


def start(params: Params, spec: ControllerSpec, seed: int):
    """Everything an episode needs before its first tick (CPU path)."""
    structure = ctl.make_structure(params, spec)
    cc = ctl.make_consts(params, spec)
    ec, cs, ss, tip0, s0 = initial(structure, params, cc, seed)
    return structure, cc, ec, cs, ss, np.asarray(tip0), np.asarray(s0)


def initial(structure: ctl.Structure, params: Params, cc: ctl.CtrlConsts, seed):
    """World constants and initial sensor/controller state; vmappable over ``seed``."""
    ec = episode_consts(params, seed)
    tip0, s0 = initial_positions(params, ec, structure.dof)
    ss = sens.sensor_init(s0)
    cs = ctl.control_init(structure, cc, tip0, jnp.zeros_like(tip0), s0)
    return ec, cs, ss, tip0, s0
