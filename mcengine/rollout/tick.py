"""The one tick driver both execution paths run (SPEC §7-8).

A tick is split around the QP solve so that the paths differ only in the plant stepper
(MuJoCo C vs MJX, :mod:`mcengine.plant`) and the QP solver (OSQP vs ADMM, :mod:`mcengine.qp`)::

    reading              = stepper.read(data)                     # plant state at t_k
    ts, qp, u_direct     = pre(st, cc, ec, ts, reading, k)        # status, sensor, family.pre
    x, usable            = solver(qp)                             # if st.qp is not None
    ts, u_cmd, servo, aux = post(st, cc, ec, ts, u_direct, x, usable, k)
    data                  = stepper.step(data, u_cmd, servo)

``pre`` and ``post`` hold every rule around the controller: divergence (non-finite
state or a runaway gap -> ``diverged``), "an unusable solve ends a 1-DOF MPC episode"
(``QPSpec.on_infeasible == "end"``), the gravity feed-forward, parking a failed
episode (gravity compensation only; its metrics freeze), the tissue servo target.

Random streams: the episode key is ``fold_in(PRNGKey(ROOT), seed)`` and each stream is
``fold_in(episode_key, STREAM)``; per-tick draws fold in the tick index. So an
episode's randomness depends on its seed only (paired across controllers and grid
points, independent of batching and chunking), and the CPU path reproduces the
batched path's streams exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine import metrics
from mcengine.control import family as fam
from mcengine.control.registry import ControllerSpec
from mcengine.episode import STATUSES
from mcengine.memo import ByIdentity
from mcengine.params import GRAVITY, Params
from mcengine.rollout import executables
from mcengine.scenario import sensor as sens
from mcengine.scenario import surface as surf
from mcengine.scenario.task import Task, make_task, reference

ROOT = 20260514
STREAM_SENSOR, STREAM_TIP, STREAM_BROADBAND, STREAM_ECTOPIC, STREAM_FORCE = range(5)
DIVERGED_GAP_M = 0.05  # |r| beyond 5 cm (100x the task's scale) counts as diverged

STATUS_OK, STATUS_QP_INFEASIBLE, STATUS_DIVERGED = (STATUSES.index(s) for s in ("ok", "qp_infeasible", "diverged"))
STATUS_NAMES = dict(enumerate(STATUSES))


# --------------------------------------------------------------------------- structure


@dataclass(frozen=True, eq=False)
class Structure:
    """Static part of one controller on one plant: what is traced into a compiled tick.
    Compared and hashed by ``key`` (:func:`structure_key`)."""

    spec: ControllerSpec
    static: Any  # the family's own static object
    qp: fam.QPSpec | None
    dof: int
    Ts: float
    m_nom: float
    task: Task
    key: tuple

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, Structure) and self.key == other.key

    @property
    def family(self) -> fam.Family:
        return self.spec.family


def structure_key(params: Params, spec: ControllerSpec, merged: bool = False) -> tuple:
    """The family's key plus what the driver itself closes over (DOF, period, nominal
    mass of the feed-forward, the task of the metric signals) and the dtype it is traced
    in: each dtype gets its own static arrays (JAX caches a traced NumPy constant by
    identity, so one array shared by a float64 and a float32 trace would carry float64
    into the float32 program). ``merged``: built with the family's merged switches
    (:attr:`~mcengine.control.family.Family.merged`)."""
    return (
        fam.static_key(spec.family, spec.switches, params, merged),
        params.plant.dof,
        params.plant.timestep_s,
        params.plant.tip_mass_kg,
        make_task(params.task),
        params.dtype,
    )


def make_structure(params: Params, spec: ControllerSpec, merged: bool = False) -> Structure:
    key = structure_key(params, spec, merged)
    switches = fam.build_switches(spec.family, spec.switches, merged)
    static, qp = _build(Keyed((spec, fam.static_view(spec.family, params), switches), key))
    return Structure(
        spec,
        static,
        qp,
        params.plant.dof,
        params.plant.timestep_s,
        params.plant.tip_mass_kg,
        make_task(params.task),
        key,
    )


@lru_cache(maxsize=64)
def _build(held: Keyed):
    spec, view, switches = held.value
    static = spec.family.build(view, switches)
    return static, spec.family.qp(static)


class Keyed:
    """An unhashable static object (pytrees, in_axes, a family's build inputs) carried
    into an ``lru_cache``d build or compile, compared and hashed by ``key`` alone."""

    def __init__(self, value, key):
        self.value, self.key = value, key

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, Keyed) and self.key == other.key


def layout_key(*trees) -> tuple:
    """Tree structure, shapes and dtypes: what a compiled function depends on."""
    return tuple(
        (str(jax.tree.structure(t)), tuple((jnp.shape(x), str(jnp.result_type(x))) for x in jax.tree.leaves(t)))
        for t in trees
    )


# --------------------------------------------------------------------------- world side


class EpisodeConsts(NamedTuple):
    """Per-episode numbers for the world side (batchable leaves)."""

    surface: surf.SurfaceTrue
    sensor: sens.SensorConsts
    tip_noise_std: jnp.ndarray
    key: jax.Array
    win: jnp.ndarray  # (W, 2) metric windows, s (metrics.WINDOWS order)
    v_budget: jnp.ndarray  # shear budget of the violation metric, m/s
    force_noise_std: jnp.ndarray  # force-sensor noise, N


def n_steps(params: Params) -> int:
    return int(round(params.duration_s / params.plant.timestep_s))


def episode_key(seed) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(ROOT), seed)


def stream(key: jax.Array, which: int) -> jax.Array:
    return jax.random.fold_in(key, which)


class PointConsts(NamedTuple):
    """The deterministic numbers of one point's world side (NumPy leaves, built without
    JAX dispatch; :func:`point_consts`): what :func:`episode_consts_from` and
    :func:`initial_from` combine with an episode's seed. Stacks along a batch axis."""

    surface: surf.SurfacePoint
    sensor: sens.SensorConsts
    tip_noise_std: Any
    win: Any  # (W, 2)
    v_budget: Any
    force_noise_std: Any
    start_gap: Any  # the tip's initial gap above the surface, m


def point_consts(params: Params) -> PointConsts:
    """The world side's deterministic numbers of a point (pure NumPy/Python; read-only
    arrays, kept for the point's sections: :mod:`mcengine.memo`)."""
    return _point_consts(params.plant.timestep_s, params.surface, params.sensor, params.task)


def _point_consts_of(Ts: float, surface, sensor, task) -> PointConsts:
    Ts_ms = Ts * 1e3
    sc = sens.SensorConsts(
        latency_steps=np.asarray(int(round(sensor.latency_ms / Ts_ms))),
        period_steps=np.asarray(int(round(1000.0 / sensor.rate_hz / Ts_ms))),
        noise_std=np.asarray(sensor.noise_um * 1e-6),
    )
    pc = PointConsts(
        surf.surface_point(surface, task.contact_window_s, Ts),
        sc,
        np.asarray(sensor.tip_noise_um * 1e-6),
        np.asarray(metrics.windows(task)),
        np.asarray(task.shear_budget_mm_s * 1e-3),
        np.asarray(sensor.force_noise_mN * 1e-3),
        np.asarray(task.start_gap_mm * 1e-3),
    )
    for x in jax.tree.leaves(pc):
        if isinstance(x, np.ndarray):
            x.flags.writeable = False
    return pc


_point_consts = ByIdentity(_point_consts_of, maxsize=1 << 14)


def episode_consts_from(pc: PointConsts, seed) -> EpisodeConsts:
    """World-side constants of one episode from its point's :class:`PointConsts`;
    traceable (``pc`` and ``seed`` may be traced, vmapped over episodes)."""
    key = episode_key(seed)
    s = surf.draw_from(pc.surface, stream(key, STREAM_BROADBAND), stream(key, STREAM_ECTOPIC))
    f = jnp.asarray
    return EpisodeConsts(
        s,
        sens.SensorConsts(*(f(x) for x in pc.sensor)),
        f(pc.tip_noise_std),
        key,
        f(pc.win),
        f(pc.v_budget),
        f(pc.force_noise_std),
    )


def episode_consts(params: Params, seed) -> EpisodeConsts:
    """World-side constants of one episode; ``seed`` may be traced (vmapped over seeds)."""
    return episode_consts_from(point_consts(params), seed)


def draws(ec: EpisodeConsts, k, n_ax: int):
    """Standard-normal draws of tick k: (surface sensor, tip encoder), each (n_ax,).

    The batched path calls this inside its scan; the CPU path vmaps it over all
    ticks once per episode (same values, no per-tick RNG dispatch on the host).
    """
    return (sens.noise(stream(ec.key, STREAM_SENSOR), k, n_ax), sens.noise(stream(ec.key, STREAM_TIP), k, n_ax))


def bad_state(p, v, s, sdot):
    """True when the plant state is non-finite or the gap has run away (-> ``diverged``)."""
    finite = (
        jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(sdot))
    )
    return ~finite | (jnp.abs(p[0] - s[0]) > DIVERGED_GAP_M)


def signals(task, t, p, v, s, sdot, qfrc_tip, slack, fallback) -> metrics.Signals:
    """The metric signals of one tick from the plant state at t and the tip's
    constraint force of the step taken from it (both paths; vmap it over a trace)."""
    r_ref, rdot_ref = reference(task, t)
    rel_v = v - sdot
    return metrics.Signals(
        t=t,
        e=r_ref - (p[0] - s[0]),
        edot=rdot_ref - rel_v[0],
        e_lat=jnp.linalg.norm(p[1:] - s[1:]),
        shear=jnp.linalg.norm(rel_v[1:]),
        force=qfrc_tip[0],
        friction=jnp.linalg.norm(qfrc_tip[1:]),
        slack=slack,
        fallback=fallback,
    )


# --------------------------------------------------------------------------- the tick


def result_row(
    status: int,
    t_fail: float,
    values,
    dof: int,
    hover: bool,
    steps: int,
    solve_us=None,
    admm_fraction: float = float("nan"),
) -> dict:
    """One episode's result row, the same columns on both paths: status, failure time, every
    metric of (dof, hover) in table units (NaN unless the episode ended ``ok``), the QP
    solve-time statistics (µs; the CPU reference's OSQP only, NaN without), the share of
    ticks that ran ADMM (batched path only) and the ticks completed. ``values`` maps each
    metric name to its value (e.g. :func:`mcengine.metrics.finalize`)."""
    solve = None
    if solve_us is not None and len(solve_us):
        us = np.asarray(solve_us, dtype=float)
        solve = [(float(us.mean()), float(np.percentile(us, 95)), float(us.max()))]
    return result_rows(
        [status], [t_fail], {k: [v] for k, v in values.items()}, dof, hover, [steps], solve, [admm_fraction]
    )[0]


def result_rows(status, t_fail, values, dof: int, hover: bool, steps, solve=None, admm_fraction=None) -> list[dict]:
    """:func:`result_row` of many episodes from columns: ``status``, ``t_fail``, ``steps``
    and ``admm_fraction`` (None: NaN) one entry per episode, ``values`` one sequence per
    metric name, ``solve`` (None: NaN) one (mean, p95, max) µs per episode. Built column
    by column (100 000 rows of the batched path in well under a second)."""
    nan = float("nan")
    n = len(status)
    names = [m.name for m in metrics.select(dof, hover)]
    keys = ("status", "t_fail_s", *names, "solve_mean_us", "solve_p95_us", "solve_max_us", "admm_fraction", "steps")
    missing = [nan] * n  # a metric a failed episode has no value for
    by_episode = zip(*([float(v) for v in values.get(name, missing)] for name in names)) if names else iter([()] * n)
    no_values = (nan,) * len(names)
    solve = solve if solve is not None else [(nan, nan, nan)] * n
    admm = [nan] * n if admm_fraction is None else admm_fraction
    rows = []
    for code, tf, vals, sv, af, k in zip(status, t_fail, by_episode, solve, admm, steps):
        code = int(code)
        rows.append(
            dict(
                zip(
                    keys,
                    (
                        STATUS_NAMES[code],
                        float(tf),
                        *(vals if code == STATUS_OK else no_values),
                        *sv,
                        float(af),
                        int(k),
                    ),
                )
            )
        )
    return rows


class Reading(NamedTuple):
    """Plant state at t_k as a stepper reads it (each (n_ax,)), and the stepper's own
    failure flag (MuJoCo C resets a state whose acceleration blew up)."""

    p: Any
    v: Any
    s: Any
    sdot: Any
    bad: Any = False
    f: Any = None  # the tip's constraint force of the previous step (None: zeros)


class TickState(NamedTuple):
    cs: Any  # the family's state
    ss: sens.SensorState
    status: jnp.ndarray
    t_fail: jnp.ndarray
    shared: Any = None  # the family's Shared state, when the episode carries its own (CPU path)


# --------------------------------------------------------------------------- shared part


def shared_consts(st: Structure, cc, sensor: sens.SensorConsts):
    """What the family's :class:`~mcengine.control.family.Shared` recursion reads: its
    part of the family's constants and the sensor's sample period (None: no recursion).
    Episodes with equal Shared constants compute equal numbers in it."""
    sh = st.family.shared
    return None if sh is None else (sh.consts(cc), sensor.period_steps)


def shared_init(st: Structure, consts):
    return st.family.shared.init(st.static, consts[0])


def shared_step(st: Structure, consts, state, k):
    """The Shared recursion one tick from its :func:`shared_consts`: ``(state, out)``."""
    return st.family.shared.step(st.static, consts[0], state, sens.fresh(consts[1], k))


def initial(st: Structure, params: Params, cc, seed):
    """One episode's :func:`initial_from` of the point's :func:`point_consts`, through the
    same compiled program as a batch (:func:`initial_batch`, a batch of one)."""
    one = lambda t: jax.tree.map(lambda x: np.asarray(x)[None], t)  # noqa: E731
    out = initial_batch(st, one(point_consts(params)), one(cc), np.asarray([seed]), params.sensor.prehistory)
    return jax.tree.map(lambda x: jax.device_put(x[0]), out)


INIT_CHUNK = 1024  # episodes per call of the compiled init (one program shape for every batch)


def initial_batch(st: Structure, pc: PointConsts, cc, seed, prehistory: str, rows=None):
    """:func:`initial_from` vmapped over episodes (leading axis of ``pc``, ``cc`` and
    ``seed``; host or device arrays), returned as NumPy arrays. With ``rows`` (one index per
    episode), ``pc`` and ``cc`` have one row per point instead and episode i reads row
    ``rows[i]``.

    It runs as one compiled XLA program per structure and ``prehistory`` whose shape is
    always :data:`INIT_CHUNK` episodes: the batch is cut into chunks (the last one padded
    with copies of an episode). XLA's fusion depends on the shapes it compiles for, so
    one shape for every batch makes an episode's numbers the same bits in any batch and
    on the CPU path (a batch of one, :func:`initial`), with one compile per structure.
    Against op-by-op (eager) evaluation they may differ by rounding (XLA contracts
    multiply-adds into FMAs: ≲ 1e-14 relative)."""
    n = int(np.shape(seed)[0])
    program = _initial_program(st, prehistory)
    part = lambda t, i: jax.tree.map(lambda x: np.asarray(x)[i], t)  # noqa: E731 - rows i of every leaf
    parts = []
    for a in range(0, n, INIT_CHUNK):
        # a slice of each episode leaf; only a last, short chunk is copied (padded with its
        # last row). With ``rows``, pc and cc are per point and each chunk gathers its rows.
        last = None if a + INIT_CHUNK <= n else np.minimum(np.arange(a, a + INIT_CHUNK), n - 1)
        ep = slice(a, a + INIT_CHUNK) if last is None else last
        of_points = ep if rows is None else np.asarray(rows)[ep]
        parts.append(program(part(pc, of_points), part(cc, of_points), part(seed, ep)))
    # Every chunk is dispatched before any is read back, and then one device_get starts all
    # their copies at once (on a GPU, reading each leaf of each chunk in turn cost ~0.15 ms
    # a leaf: 0.7 s for 100 000 episodes).
    parts = jax.device_get(parts)
    return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *parts)


@lru_cache(maxsize=256)
def _initial_program(st: Structure, prehistory: str):
    program = jax.jit(jax.vmap(lambda pc, cc, seed: initial_from(st, pc, cc, seed, prehistory)))
    return executables.stored(program, ("initial", st.key, prehistory), st.family)


def initial_from(st: Structure, pc: PointConsts, cc, seed, prehistory: str):
    """World constants, initial tick state and the plant's initial (tip position, tissue
    position, tissue velocity); traceable and vmappable over (``pc``, ``cc``, ``seed``).
    The tip starts at rest at the start gap; the tissue at d(0), at rest with the
    sensor's buffer holding d(0) (``prehistory == "hold"``) or moving with d'(0) and the
    buffer holding the surface's motion before t = 0 (``"true_motion"``, a static
    choice: ``sensor.prehistory``)."""
    ec = episode_consts_from(pc, seed)
    s0 = surf.surface(ec.surface, jnp.asarray(0.0), st.dof)
    tip0 = s0.at[0].add(pc.start_gap)
    if prehistory == "true_motion":
        past = st.Ts * (jnp.arange(sens.BUFFER) - sens.BUFFER)
        ss = sens.sensor_init(s0, jax.vmap(lambda t: surf.surface(ec.surface, t, st.dof), out_axes=1)(past))
        sdot0 = jax.jacfwd(lambda t: surf.surface(ec.surface, t, st.dof))(jnp.asarray(0.0))
    else:
        ss = sens.sensor_init(s0)
        sdot0 = jnp.zeros_like(s0)
    z = jnp.zeros_like(tip0)
    cs = st.family.init(st.static, cc, fam.Obs(jnp.asarray(0), jnp.asarray(0.0), tip0, z, s0, jnp.asarray(True), z))
    sh_consts = shared_consts(st, cc, ec.sensor)
    sh_state = None if sh_consts is None else shared_init(st, sh_consts)
    ts = TickState(cs, ss, jnp.asarray(STATUS_OK), jnp.asarray(jnp.nan, tip0.dtype), sh_state)
    return ec, ts, tip0, s0, sdot0


def pre(st: Structure, cc, ec: EpisodeConsts, ts: TickState, rd: Reading, k, shared=None):
    """Status, sensor and the family's ``pre`` for tick k. Returns
    ``(ts, qp, u_direct, reading)`` with the reading made finite (a diverged episode
    keeps running, parked, on zeros). ``shared``: this tick's output of the family's
    Shared recursion, computed by the caller once per distinct set of Shared constants
    (the batched path); None steps the episode's own ``ts.shared``."""
    t = k * st.Ts
    diverged = (ts.status == STATUS_OK) & (bad_state(rd.p, rd.v, rd.s, rd.sdot) | rd.bad)
    status = jnp.where(diverged, STATUS_DIVERGED, ts.status)
    t_fail = jnp.where(diverged, t, ts.t_fail)
    p, v, s, sdot = (jnp.where(jnp.isfinite(a), a, 0.0) for a in (rd.p, rd.v, rd.s, rd.sdot))
    z_s, z_p = draws(ec, k, st.dof)
    ss, y, new = sens.sensor_step(ec.sensor, ts.ss, s, k, z_s)
    f = jnp.zeros_like(p) if rd.f is None else jnp.where(jnp.isfinite(rd.f), rd.f, 0.0)
    z_f = sens.noise(stream(ec.key, STREAM_FORCE), k, st.dof)
    sh_state = ts.shared
    if st.family.shared is not None and shared is None:
        sh_state, shared = shared_step(st, shared_consts(st, cc, ec.sensor), sh_state, k)
    ob = fam.Obs(k, t, p + ec.tip_noise_std * z_p, v, y, new, f + ec.force_noise_std * z_f, shared)
    cs, qp, u_direct = st.family.pre(st.static, cc, ts.cs, ob)
    return TickState(cs, ss, status, t_fail, sh_state), qp, u_direct, Reading(p, v, s, sdot, f=f)


def post(st: Structure, cc, ec: EpisodeConsts, ts: TickState, u_direct, x, usable, k):
    """The family's ``post``, the QP-failure rule, gravity feed-forward and parking.
    Returns ``(ts, u_cmd, servo_target, aux)``; ``u_cmd`` is the tip actuator force."""
    t = k * st.Ts
    status, t_fail = ts.status, ts.t_fail
    usable = jnp.asarray(usable, bool)
    if st.qp is not None:
        x = jnp.where(usable, x, 0.0)
        if st.qp.on_infeasible == "end":
            ended = (status == STATUS_OK) & ~usable
            status = jnp.where(ended, STATUS_QP_INFEASIBLE, status)
            t_fail = jnp.where(ended, t, t_fail)
    cs, u, aux = st.family.post(st.static, cc, ts.cs, u_direct, x, usable)
    gravity = jnp.zeros_like(u).at[0].set(st.m_nom * GRAVITY)
    u_cmd = jnp.where(status == STATUS_OK, u + gravity, gravity)
    servo = surf.surface(ec.surface, t, st.dof)
    return TickState(cs, ts.ss, status, t_fail, ts.shared), u_cmd, servo, aux
