"""Batched path: MJX plant + the shared tick + JAX QP solvers in one jit(scan(vmap)).

Episodes are grouped by *structure* (controller family and its static fields, the MJX
model's static layout, solver settings, dtype). Within a group every episode may have
its own plant (a MuJoCo model compiled per distinct plant point, so that mass-derived
constants such as ``body_invweight0`` and the calibrated contact are right; only the
fields that differ are batched), its own seed, its own ablation switches and its own
non-structural parameters (noise, latency, detune, budget, …). Initial states are
built by one ``vmap`` over all episodes of a group, from per-point constants that are
NumPy (:func:`~mcengine.rollout.tick.point_consts`) or one compiled call, so preparing a
batch costs a fixed part plus about a millisecond or two per distinct point. Time is the step index times ``Ts``;
nothing accumulates a float time. ``Params.dtype = "float32"`` runs a group in single
precision (:class:`~mcengine.rollout.precision.Precision`).

One compiled program per (structure, batch layout), keyed by :func:`compile_key` and the
batch shape: a ``lax.scan`` over ticks whose body steps the family's Shared recursion once
per distinct set of its constants (:class:`SharedGroups`; the exosystem KF's covariance),
runs the tick driver's ``pre`` vmapped over the batch, then the QP solver on the whole
batch, then ``post`` and the MJX step vmapped again. Failures (QP infeasible, divergence)
set a per-episode status and freeze that episode's metrics without stopping the batch.

Shapes and compiles: a group is padded to a :class:`BatchShape` the caller may give per
compile key (:func:`options`, ``shapes``; the sweep gives each structure the most of its
episodes, and of its distinct (controller, point) pairs, in any chunk), so the short last
chunk of a structure runs the program the others compiled; the padding rows are copies
of the group's first episode (and of its first set of Shared constants) and never reach
a row. Each program is lowered and compiled once per process (:func:`program`, held
in :data:`_programs`), ahead of time, so its compile is timed and reported apart from
its run; :func:`run_batch` prepares every group first, then compiles each while the
groups before it run (dispatch is asynchronous) and reads every result back at the end.

Reverse-mode derivatives (:mod:`mcengine.studies.derivatives`) take the same rollout with
its scan in checkpointed segments of about √T ticks (:func:`checkpointed`): an outer scan
over segments, each an inner scan under ``jax.checkpoint``, so the backward pass keeps
only the carry at each segment's start and recomputes one segment's ticks at a time.
Nothing else runs that form; the compiled programs above are the plain scan's.
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mcengine import metrics
from mcengine.collector import while_paused
from mcengine.control import registry
from mcengine.memo import ByIdentity
from mcengine.params import Params
from mcengine.plant import fields, mjx_plant
from mcengine.qp import solvers
from mcengine.rollout import devices as devices_mod
from mcengine.rollout import executables, tick, xla_options
from mcengine.rollout.compiled import ProgramCache
from mcengine.rollout.precision import Precision, cast_args, float64
from mcengine.scenario import surface as surf


class SharedGroups(NamedTuple):
    """The distinct constants of a family's Shared recursion in a batch
    (:func:`tick.shared_consts`; the exosystem KF's covariance): the recursion runs once
    per distinct set, and each episode reads its set's output."""

    consts: Any  # (D, ...) each set's constants (replicated over devices)
    index: Any  # (B,) int32: each episode's set


class Carry(NamedTuple):
    data: Any  # (B, ...) mjx.Data
    ts: tick.TickState
    acc: metrics.Acc
    qp: Any  # solvers.initial_state's pytree; None: no QP
    n_admm: jnp.ndarray  # (B,) live ticks whose QP needed the ADMM (the shortcut did not apply)


class GroupStructure(NamedTuple):
    """What a group of episodes shares, built once per (Params, controller): its compile
    key (:func:`compile_key`), the tick driver's :class:`~mcengine.rollout.tick.Structure`
    and the batched solver's settings (None: the family has no QP)."""

    key: tuple
    st: tick.Structure
    solver: solvers.Settings | None


# Platforms where structures that differ only in a family's merged switches
# (:attr:`~mcengine.control.family.Family.merged`: noise.yaml's no_row, coupled_hard and
# coupled_soft) share one program, built with the merged values: a GPU runs a control step
# of a small batch in about the same time whatever the batch (its ≈ 900 kernels each take a
# few µs), so one program over the three groups' episodes takes about the time of one group
# instead of three. A CPU's time grows with the work, and the embedded QP is larger
# (the no-row QP gains the facet rows and the slack), so CPUs keep one program each.
MERGE_PLATFORMS = ("gpu",)


def group_structure(params: Params, controller: str) -> GroupStructure:
    """The :class:`GroupStructure` of ``controller`` at ``params`` on JAX's default backend
    (merged there, :data:`MERGE_PLATFORMS`)."""
    return _group_structure(params, controller, jax.default_backend() in MERGE_PLATFORMS)


@lru_cache(maxsize=4096)
def _group_structure(params: Params, controller: str, merged: bool) -> GroupStructure:
    st = tick.make_structure(params, registry.get(controller, params.plant.dof), merged)
    solver = solvers.Settings.from_params(params, st.qp)
    if merged and solver is not None and st.qp.pinned:
        solver = replace(solver, pinned=st.qp.pinned)
    key = (
        st.key,
        params.plant.tip,
        params.duration_s,
        params.task.hover_only,
        solver,
        params.dtype,
        surf.table_key(params.surface, params.plant.timestep_s),
    )
    return GroupStructure(key, st, solver)


def compile_key(params: Params, controller: str) -> tuple:
    """What one compiled rollout is keyed on (with the batch shape): episodes with equal keys
    share it. Every solver setting is in it through :class:`~mcengine.qp.solvers.Settings`."""
    return group_structure(params, controller).key


class Static(NamedTuple):
    """What one compiled rollout closes over (hashable: the jit cache key)."""

    structure: tick.Structure
    solver: solvers.Settings | None  # None: the family has no QP
    idx: Any
    n_steps: int
    record: bool = False  # also return every tick's raw trace (``mcengine run``)


def _tick(static: Static, model, model_axes, ec, cc, factors, shared, sh_state, c: Carry, k):
    st, idx = static.structure, static.idx
    rd = jax.vmap(lambda d: tick.Reading(*mjx_plant.read(idx, d), mjx_plant.tip_force(idx, d)))(c.data)
    sh_out = None
    if shared is not None:  # the Shared recursion once per distinct set, its output per episode
        sh_state, out = jax.vmap(lambda sc, s: tick.shared_step(st, sc, s, k))(shared.consts, sh_state)
        sh_out = jax.tree.map(lambda x: x[shared.index], out)
    ts, qp, u_direct, rd = jax.vmap(lambda a, b, t_, r, sh: tick.pre(st, a, b, t_, r, k, sh))(cc, ec, c.ts, rd, sh_out)
    warm, x, usable, n_admm = c.qp, None, jnp.ones(rd.p.shape[0], bool), c.n_admm
    if st.qp is not None:
        active = ts.status == tick.STATUS_OK
        x, warm, usable, used_admm = solvers.solve(static.solver, factors, qp, c.qp, active)
        n_admm = n_admm + (used_admm & active)
    ts, u_cmd, servo, aux = jax.vmap(lambda a, b, t_, ud, xx, us: tick.post(st, a, b, t_, ud, xx, us, k))(
        cc, ec, ts, u_direct, x, usable
    )
    data = jax.vmap(lambda m, d, u, s: mjx_plant.step(m, idx, d, u, s), in_axes=(model_axes, 0, 0, 0))(
        model, c.data, u_cmd, servo
    )
    force = jax.vmap(lambda d: mjx_plant.tip_force(idx, d))(data)
    live = ts.status == tick.STATUS_OK
    t = k * st.Ts
    sig = jax.vmap(lambda r, f, sl, fb: tick.signals(st.task, t, r.p, r.v, r.s, r.sdot, f, sl, fb))(
        rd, force, aux.slack, aux.fallback
    )
    acc = jax.vmap(metrics.update)(c.acc, ec.win, ec.v_budget, sig, live)
    ys = None
    if static.record:  # the raw per-tick record, the same fields as the CPU path's trace
        ys = {
            "p": rd.p,
            "v": rd.v,
            "s": rd.s,
            "sdot": rd.sdot,
            "qfrc": force,
            "u": u_cmd,
            "d_hat": aux.d_hat,
            "f_hat": aux.f_hat,
            "slack": aux.slack,
            "fallback": aux.fallback,
        }
    return Carry(data, ts, acc, warm, n_admm), sh_state, ys


def _rollout_fn(static: Static, model_axes: tick.Keyed, mesh: tick.Keyed, segment: int | None = None):
    """The rollout of one structure as a plain function of ``(model, ec, cc, init, factors,
    shared)``: a ``lax.scan`` of :func:`_tick` over ``static.n_steps`` ticks (``segment``
    None, what :func:`_compiled` jits), or the same ticks in checkpointed segments of
    ``segment`` ticks (:func:`_scan`, :func:`checkpointed`). On several devices each runs
    the whole scan on its shard of the batch (shard_map)."""

    def rollout(model, ec, cc, init: Carry, factors, shared):
        sh0 = None
        if shared is not None:
            sh0 = jax.vmap(lambda sc: tick.shared_init(static.structure, sc))(shared.consts)

        def body(carry, k):
            c, sh_state = carry
            c, sh_state, ys = _tick(static, model, model_axes.value, ec, cc, factors, shared, sh_state, c, k)
            return (c, sh_state), ys

        (final, _), ys = _scan(body, (init, sh0), static.n_steps, segment)
        return (final, ys) if static.record else final

    if mesh.value is None:
        return rollout
    b = PartitionSpec(devices_mod.AXIS)
    out = (b, PartitionSpec(None, devices_mod.AXIS)) if static.record else b
    specs = _in_specs(model_axes.value, static.structure.family.shared is not None)
    return jax.shard_map(rollout, mesh=mesh.value, in_specs=specs, out_specs=out, check_vma=False)


def _scan(body, init, n_steps: int, segment: int | None):
    """``lax.scan(body, init, arange(n_steps))``; with ``segment`` = L, the same ticks as an
    outer scan over ``n_steps // L`` segments, each an inner scan of L ticks under
    ``jax.checkpoint``, and a checkpointed tail of ``n_steps % L`` ticks. The values are
    the plain scan's; what changes is what reverse mode keeps: the carry at each segment's
    start (not every tick's residuals), each segment's ticks recomputed in the backward
    pass, so its memory goes as ``n_steps / L`` carries plus ``L`` ticks' residuals."""
    ks = jnp.arange(n_steps)
    if segment is None:
        return jax.lax.scan(body, init, ks)
    if segment < 1:
        raise ValueError(f"a checkpoint segment has at least one tick, given {segment}")
    n_seg, tail = divmod(n_steps, segment)
    # prevent_cse=False: JAX's documented setting for a checkpoint inside a scan (the scan
    # itself keeps the recomputation from being merged with the forward pass)
    run = jax.checkpoint(lambda c, k: jax.lax.scan(body, c, k), prevent_cse=False)
    carry, parts = init, []
    if n_seg:
        carry, ys = jax.lax.scan(run, carry, ks[: n_seg * segment].reshape(n_seg, segment))
        parts.append(jax.tree.map(lambda y: y.reshape((n_seg * segment,) + y.shape[2:]), ys))
    if tail:
        carry, ys = run(carry, ks[n_seg * segment :])
        parts.append(ys)
    if not parts:  # no ticks
        return jax.lax.scan(body, init, ks)
    return carry, jax.tree.map(lambda *y: jnp.concatenate(y), *parts)


def segment_length(n_steps: int) -> int:
    """The checkpoint segment :func:`checkpointed` takes by default for a T-tick rollout:
    about √T ticks (where the T / L stored carries and the L ticks of residuals balance).
    The divisor of T nearest √T within [⌈√T⌉ / 2, 2 ⌈√T⌉] (50 of 3 000, 25 of 750), so that
    there is no tail (a tail is one more copy of the tick in the compiled program: minutes
    of XLA's compile on a CPU); ⌈√T⌉ and a tail where T has no such divisor."""
    if n_steps < 1:
        return 1
    root = math.isqrt(n_steps - 1) + 1
    near = sorted(range(max(1, root // 2), 2 * root + 1), key=lambda L: (abs(L * L - n_steps), L))
    return next((L for L in near if n_steps % L == 0), root)


@lru_cache(maxsize=32)
def _compiled(static: Static, model_axes: tick.Keyed, mesh: tick.Keyed):
    """The jit(scan(vmap)) of one structure; cached by structure, batch layout and mesh.
    Its unjitted function (``__wrapped__``) carries ``(static, model_axes, mesh)`` for
    :func:`checkpointed`."""
    fn = _rollout_fn(static, model_axes, mesh)
    fn.rollout_source = (static, model_axes, mesh)
    devices = None if mesh.value is None else list(mesh.value.devices.flat)
    return jax.jit(fn, compiler_options=xla_options.of_devices(devices))


def checkpointed(rollout, segment: int | None = None):
    """The rollout of a compiled program (``Prepared.fn.fn``, from :func:`_compiled`) as a
    plain function of the same arguments whose scan over ticks runs in checkpointed
    segments of ``segment`` ticks (default :func:`segment_length`: about √T), for reverse-mode
    derivatives (:func:`mcengine.studies.derivatives.diff_fns`): the same ticks and values,
    with memory bounded in the rollout's length (:func:`_scan`). The compiled program itself,
    its key and its stored executable are untouched: nothing else runs this form."""
    source = getattr(getattr(rollout, "__wrapped__", rollout), "rollout_source", None)
    if source is None:
        raise TypeError(f"{rollout!r} is not a batched rollout (a Prepared.fn.fn)")
    static = source[0]
    return _rollout_fn(*source, segment_length(static.n_steps) if segment is None else segment)


def _in_specs(model_axes, shared: bool):
    """(model, ec, cc, carry, factors, shared): batch-sharded or replicated (the Shared
    constants are replicated, each episode's index into them sharded with the batch)."""
    b, rep = PartitionSpec(devices_mod.AXIS), PartitionSpec()
    model_spec = (
        rep
        if model_axes is None
        else jax.tree.map(lambda ax: rep if ax is None else b, model_axes, is_leaf=lambda x: x is None)
    )
    return (model_spec, b, b, b, rep, SharedGroups(rep, b) if shared else rep)


def _place(args, model_axes, mesh):
    """Put each argument on the mesh as the rollout's shard_map expects it."""
    out = []
    for a, spec in zip(args, _in_specs(model_axes, args[-1] is not None)):
        if isinstance(spec, SharedGroups):
            out.append(SharedGroups(*(jax.device_put(x, NamedSharding(mesh, sp)) for x, sp in zip(a, spec))))
        elif isinstance(spec, PartitionSpec):
            out.append(jax.device_put(a, NamedSharding(mesh, spec)))
        else:  # the model: one spec per leaf
            out.append(
                jax.tree.map(
                    lambda leaf, sp: jax.device_put(leaf, NamedSharding(mesh, sp)), a, spec, is_leaf=lambda x: x is None
                )
            )
    return tuple(out)


def _interleaved(n: int, n_devices: int) -> list[int]:
    """Batch order for ``n`` episodes on ``n_devices``: episodes ``d, d + n_devices, …``
    side by side, so that each device's contiguous shard samples every point of the group.
    Points in a group differ (noise level, plant, ...) and so does their work per tick (the
    share of ticks needing the QP's tiers and ADMM); a shard of consecutive points could
    carry the heavy ones, and the slowest device sets the run time."""
    return [i for d in range(n_devices) for i in range(d, n, n_devices)]


class BatchShape(NamedTuple):
    """The leading axes a group's program is compiled for, each at least what the group
    needs: ``rows`` episodes, ``shared`` sets of Shared-recursion constants (the family's
    :class:`~mcengine.control.family.Shared`; at most one per (controller, point))."""

    rows: int
    shared: int = 1


def batch_rows(n: int, rows: int | None = None, n_devices: int = 1) -> int:
    """Rows of the batch that runs ``n`` episodes: at least ``rows`` (the shape the group's
    program is compiled for), a multiple of the device count. A lone episode keeps its
    batch of one (see :func:`_padded_axis`)."""
    return devices_mod.padded(_padded_axis(n, rows), n_devices)


def _padded_axis(n: int, to: int | None) -> int:
    """The length a batched axis of ``n`` is padded to for a program compiled at ``to``.
    An axis of one stays one: XLA compiles a unit batch axis as no axis at all (a batched
    product becomes a plain one), whose rounding differs from a batch's, so padding it
    would change the episode's numbers; axes of two or more round alike at any length."""
    return n if n < 2 or to is None else max(n, to)


def _pad_rows(tree, n: int):
    """Append copies of the first row so every leaf's leading axis has length ``n``."""

    def pad(x):
        x = np.asarray(x)
        extra = n - x.shape[0]
        return x if extra <= 0 else np.concatenate([x, np.broadcast_to(x[:1], (extra,) + x.shape[1:])])

    return jax.tree.map(pad, tree)


@lru_cache(maxsize=64)
def _fresh_program(settings, qp_shape, n: int):
    """``n`` episodes' metric accumulators and QP solver states before the first tick
    (None: no QP state), built on the device by one compiled program."""

    def fresh():
        broadcast = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)  # noqa: E731
        qstate = None if qp_shape is None else solvers.initial_state(settings, *qp_shape)
        return broadcast(metrics.init()), broadcast(qstate)

    return executables.stored(jax.jit(fresh), ("fresh", settings, qp_shape, n))


def _plant_rows_of(where: str, *plant_of_point):
    """The distinct plants of a group's points (equal ones once), each point's row among
    them, and their :func:`mjx_plant.plant_batch` (``where``: the backend and default
    device its arrays were put on)."""
    plants = list(dict.fromkeys(plant_of_point))
    row = {pl: i for i, pl in enumerate(plants)}
    return plants, tuple(row[p] for p in plant_of_point), mjx_plant.plant_batch(plants)


# kept for the points' very plant instances: a derivative's shifted set-ups of a parameter
# outside the plant pass the base's (mcengine.memo)
_plant_rows = ByIdentity(_plant_rows_of, maxsize=2)


def _init_key(params: Params) -> Params:
    """The point with the true plant's numbers (fields.KEYS) at their defaults."""
    return params.model_copy(update={"plant": fields.layout(params.plant)})


def _stack(trees):
    """Leaf-wise NumPy stack of per-point pytrees (one row per point)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _stacked_of(*trees):
    stacked = _stack(trees)
    for x in jax.tree.leaves(stacked):
        x.flags.writeable = False
    return stacked


# The points' world constants stacked, kept for the very (kept) constants of
# tick.point_consts: a derivative's shifted set-ups of a controller parameter pass the same.
_stacked_kept = ByIdentity(_stacked_of, maxsize=2)


def _init_batch(st: tick.Structure, points, seeds, settings):
    """Batched initial carry of a group: ``points`` is one (params, spec) per distinct
    (point, controller), ``seeds`` (point index, seed) per episode. The world constants
    (:func:`tick.point_consts`) and the family's constants are built per point on the
    host; the family's constants come back per point with each episode's point (``(cc,
    sel)``, gathered per episode on the device by the caller). One compiled ``vmap`` of
    ``tick.initial_from`` over all episodes (:func:`tick.initial_batch`, one per
    ``sensor.prehistory`` present, reading the points' rows chunk by chunk) draws
    every episode's randomness and initial state. The CPU path runs the same program on
    a batch of one, so every initial state is bit-identical to the CPU path's; its cost
    is one compile per structure plus microseconds per episode, whatever the number of
    points. The carry's ``data`` holds (tip0, s0, sdot0) until the caller builds the MJX
    data; every leaf but the metric accumulators and the QP state is NumPy here."""
    n = len(seeds)
    sel = np.asarray([i for i, _ in seeds], dtype=np.intp)
    seed = np.asarray([s for _, s in seeds])
    pcs = [tick.point_consts(p) for p, _ in points]
    ccs = [spec.family.consts(p, st.static, spec.switches) for p, spec in points]
    pc, cc = _stacked_kept(*pcs), _stack(ccs)  # one row per point; episode e reads row sel[e]
    kinds: dict[str, list[int]] = defaultdict(list)  # sensor.prehistory is static (a branch)
    for e, i in enumerate(sel):
        kinds[points[i][0].sensor.prehistory].append(e)
    parts, perm = [], []
    for kind, members in kinds.items():
        m = slice(None) if len(kinds) == 1 else np.asarray(members, dtype=np.intp)
        parts.append(tick.initial_batch(st, pc, cc, seed[m], kind, rows=sel[m]))
        perm += members
    if len(parts) == 1:
        ec, ts, tip0, s0, sdot0 = parts[0]
    else:
        inv = np.argsort(np.asarray(perm))
        ec, ts, tip0, s0, sdot0 = jax.tree.map(lambda *xs: np.concatenate(xs)[inv], *parts)
    qp_shape = None if settings is None or settings.kind != "admm" else (st.qp.P.shape[0], st.qp.A.shape[0])
    acc, qstate = _fresh_program(settings, qp_shape, n)()
    shared = _shared_groups(st, ccs, pcs, sel)
    if shared is not None:  # the rollout steps the Shared state once per distinct set, not per episode
        ts = ts._replace(shared=None)
    return ec, (cc, sel), Carry((tip0, s0, sdot0), ts, acc, qstate, np.zeros(n, np.int32)), shared


def _gather_rows(tree, index):
    """Rows ``index`` of every leaf of a pytree of per-point arrays, on the device."""
    return jax.tree.map(lambda x: x[index], tree)


_gather = executables.stored(jax.jit(_gather_rows), ("gather",))
_make_data = executables.stored(mjx_plant.make_data, ("make_data",))  # the model's layout is its argument's


@lru_cache(maxsize=64)
def _reset_program(idx):
    """Every episode's initial ``mjx.Data`` from one template, compiled (a pure scatter)."""
    program = jax.jit(jax.vmap(lambda d, a, b, c: mjx_plant.reset(d, idx, a, b, c), in_axes=(None, 0, 0, 0)))
    return executables.stored(program, ("reset", idx))


def _shared_groups(st: tick.Structure, ccs, pcs, sel) -> SharedGroups | None:
    """The distinct constants of the family's Shared recursion among the points (compared
    bit for bit on the host) and each episode's index into them (None: no recursion)."""
    if st.family.shared is None:
        return None
    table: dict[tuple, int] = {}
    consts, of_point = [], []
    for c, p in zip(ccs, pcs):
        sc = tick.shared_consts(st, c, p.sensor)
        key = tuple((np.asarray(x).dtype.str, np.shape(x), np.asarray(x).tobytes()) for x in jax.tree.leaves(sc))
        if key not in table:
            table[key] = len(consts)
            consts.append(sc)
        of_point.append(table[key])
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *consts)
    return SharedGroups(stacked, np.asarray(of_point, dtype=np.int32)[sel])


class Prepared(NamedTuple):
    """A group ready to run: the jitted batch function, its arguments, the episode order."""

    fn: Any  # Precision(jit): call it, or lower it (``program`` compiles it once per process)
    args: tuple
    specs: Sequence  # the group's episodes in batch order (the batch's first len(specs) rows)
    order: list[int]  # their positions in the group as given
    program_key: tuple = ()  # what the compiled program depends on (compile key, batch layout)
    description: str = ""  # the structure and batch shape, for "compiling ..." notes


def admm_capacity(buffer: float, episodes: int, n_devices: int = 1) -> int | None:
    """Rows of the ADMM buffer (``controller.admm_buffer`` of the batch each device runs,
    its shard); None: one full pass. Per shard, not per group: each device compacts its
    own rows, so a buffer sized on the group would be too large on every shard."""
    if buffer >= 1.0:
        return None
    return max(1, math.ceil(buffer * (devices_mod.padded(episodes, n_devices) // n_devices)))


def describe(controllers: Sequence[str], st: tick.Structure, rows: int, dtype: str) -> str:
    """``name[, name…] (dof-DOF, rows episodes, dtype)`` of a group's compiled program."""
    names = ", ".join(dict.fromkeys(controllers))
    return f"{names} ({st.dof}-DOF, {rows} episode{'' if rows == 1 else 's'}, {dtype})"


@while_paused
@float64
def prepare_group(
    specs: Sequence,
    structure_params: Params,
    record: bool = False,
    devices: Any = "all",
    shape: BatchShape | None = None,
    group: GroupStructure | None = None,
) -> Prepared:
    """Models, initial carries and solver factors for episodes sharing one structure.

    The episodes are reordered point by point (``Prepared.specs`` is that order). On
    several devices that order is interleaved (:func:`_interleaved`). The batch is padded
    with copies of its first episode to :func:`batch_rows` (``shape.rows``, a multiple of
    the device count; rows beyond ``len(Prepared.specs)`` are padding) and the Shared
    constants to ``shape.shared`` sets (copies of the first, which no episode reads); an
    axis of one is not padded (:func:`_padded_axis`). ``group``: the
    :func:`group_structure` of ``(structure_params, specs[0].controller)``, if already built.
    """
    dof = structure_params.plant.dof
    group = group or group_structure(structure_params, specs[0].controller)
    st = group.st
    spec_of = {specs[0].controller: st.spec}  # one registry look-up per controller
    for s in specs:
        if s.controller not in spec_of:
            spec_of[s.controller] = registry.get(s.controller, dof)
    # The episodes of one point usually share one Params object: hash and compare each
    # distinct object once, not once per episode.
    by_object: dict[tuple, list[int]] = defaultdict(list)
    for i, s in enumerate(specs):
        by_object[(id(s.params), s.controller)].append(i)
    distinct = {id(specs[m[0]].params): specs[m[0]].params for m in by_object.values()}
    where = f"{jax.default_backend()}/{jax.config.jax_default_device}"
    plants, rows, (model, model_axes, idx) = _plant_rows(where, *(p.plant for p in distinct.values()))
    plant_row = dict(zip(distinct, rows))
    init_key = {k: _init_key(p) for k, p in distinct.items()}
    # Episodes whose points differ only in the true plant's numbers (fields.KEYS, which no
    # controller reads) share one initial-carry computation, vmapped over their seeds.
    points: dict[Any, list[int]] = defaultdict(list)
    for (pid, controller), members in by_object.items():
        points[(init_key[pid], controller)] += members
    order, plant_of, per_point, seeds = [], [], [], []
    for j, ((params, controller), members) in enumerate(points.items()):
        members.sort()  # spec order within a point
        per_point.append((params, spec_of[controller]))
        seeds += [(j, specs[i].seed) for i in members]
        order += members
        plant_of += [plant_row[id(specs[i].params)] for i in members]
    factors, settings = None, None
    mesh = devices_mod.mesh(devices)
    n_devices = 1 if mesh is None else mesh.size
    if mesh is not None:  # each device's shard a strided sample of the points, not a run of them
        perm = _interleaved(len(order), mesh.size)
        order, plant_of, seeds = ([x[i] for i in perm] for x in (order, plant_of, seeds))
    n = batch_rows(len(order), None if shape is None else shape.rows, n_devices)
    # padding rows: copies of the first episode (its seed, its point, its plant)
    plant_of += plant_of[:1] * (n - len(order))
    seeds += seeds[:1] * (n - len(order))
    if group.solver is not None:
        sv = group.solver
        platform = devices_mod.local_devices(devices)[0].platform
        blocks = solvers.qp_blocks(st.qp.P, st.qp.A, sv.kind, sv.shortcut, platform)
        factors = solvers.setup(st.qp.P, st.qp.A, sv.kind, sv.rho, blocks, executables.stored)
        settings = sv.for_batch(admm_capacity(sv.buffer, n, n_devices), blocks)
    ec, (cc_points, cc_of), carry, shared = _init_batch(st, per_point, seeds, settings)
    if shared is not None and shape is not None:
        n_sets = jax.tree.leaves(shared.consts)[0].shape[0]
        shared = shared._replace(consts=_pad_rows(shared.consts, _padded_axis(n_sets, shape.shared)))
    data0 = _make_data(mjx_plant.mjx_model(fields.layout(plants[0]))[0])
    data = _reset_program(idx)(data0, *carry.data)
    carry = carry._replace(data=data)
    if model_axes is not None:
        sel = np.asarray(plant_of)  # each episode's plant row, gathered on the host (no compile)
        model = jax.tree.map(
            lambda leaf, ax: leaf if ax is None else np.asarray(leaf)[sel],
            model,
            model_axes,
            is_leaf=lambda x: x is None,
        )
    static = Static(st, settings, idx, tick.n_steps(structure_params), record)
    axes = tick.Keyed(model_axes, (group.key, _axes_sig(model_axes)))
    on = tick.Keyed(mesh, None if mesh is None else tuple(d.id for d in mesh.devices.flat))
    fn = _compiled(static, axes, on)
    dtype = structure_params.dtype
    # Each episode's family constants (3.4 KB an episode in the 1-DOF ablation, the same for
    # every episode of a point): gathered from the points' rows on the device, not on the host.
    cc = _gather(jax.device_put(cast_args(cc_points, dtype)), jax.device_put(np.asarray(cc_of, np.int32)))
    args = cast_args((model, ec, cc, carry, factors, shared), dtype)
    # Host (NumPy) leaves become device arrays here, under float64: a caller that runs an
    # AOT-compiled `fn.lower(*args).compile()` outside the float64 context (mcengine bench)
    # must not see them converted to float32 at the call. (`device_put`, not `jnp.asarray`:
    # the latter compiles a small program per shape for a NumPy array.)
    args = jax.tree.map(lambda x: jax.device_put(x) if isinstance(x, np.ndarray) else x, args)
    if mesh is not None:
        args = _place(args, model_axes, mesh)
    program_key = (static, axes, on, _arg_layout(args))
    return Prepared(
        Precision(fn, dtype == "float64"),
        args,
        [specs[i] for i in order],
        order,
        program_key,
        describe([s.controller for s in specs], st, n, dtype),
    )


# ----------------------------------------------------------------- compiled programs


@dataclass
class Stats:
    """Where this process's batched rollouts spent their time (seconds) and how many programs
    it compiled (:func:`program`); read by the benchmarks, reset with :meth:`reset`."""

    compiles: int = 0  # rollout programs lowered and compiled (loads from the persistent cache included)
    reused: int = 0  # rollout programs taken from this process's cache
    loaded: int = 0  # rollout programs loaded as executables (:mod:`executables`): not traced, lowered or compiled
    lower_s: float = 0.0  # tracing and lowering to StableHLO
    compile_s: float = 0.0  # XLA's compile (or the persistent cache's load)
    load_s: float = 0.0  # loading stored executables (each load's own time, in whichever thread)
    load_wait_s: float = 0.0  # ... of which the batch waited for (not overlapped with its set-up)
    prepare_s: float = 0.0  # models, initial states, factors (prepare_group)
    run_s: float = 0.0  # from the first dispatch to the rows, less the loads and compiles in between

    def reset(self) -> None:
        for k, v in Stats().__dict__.items():
            setattr(self, k, v)


stats = Stats()
_stats_lock = threading.Lock()
_programs = ProgramCache()  # Prepared.program_key -> Precision(compiled executable)


class Options(NamedTuple):
    shapes: Mapping[Any, BatchShape] | None = None  # compile key -> the shape of its program
    on_compile: Callable[[str, float | None], None] | None = None  # (description, None | seconds)


_OPTIONS: ContextVar[Options | None] = ContextVar("mcengine_batched_options", default=None)


@contextmanager
def options(
    shapes: Mapping[Any, BatchShape] | None = None, on_compile: Callable[[str, float | None], None] | None = None
) -> Iterator[None]:
    """Within the block, :func:`run_batch` pads each group whose compile key is in
    ``shapes`` to that :class:`BatchShape`, and calls ``on_compile(description, None)`` before
    and ``on_compile(description, seconds)`` after each compile (a chunk's runner keeps the
    ``(specs, backend)`` signature; the sweep sets these around its chunks)."""
    token = _OPTIONS.set(Options(shapes, on_compile))
    try:
        yield
    finally:
        _OPTIONS.reset(token)


def _lower(prep: Prepared):
    """Trace and lower a group's rollout (in the calling thread: it holds the precision)."""
    t0 = time.perf_counter()
    with jax.enable_x64(prep.fn.x64):
        lowered = prep.fn.fn.lower(*prep.args)
    with _stats_lock:
        stats.lower_s += time.perf_counter() - t0
    return lowered


def _compile(prep: Prepared, lowered, digest: str | None = None, hint: str | None = None) -> Precision:
    """XLA's compile (or the persistent cache's load) of a lowered rollout, kept in
    :data:`_programs` and, under ``digest``, on disk (:mod:`executables`; not when it came
    from the persistent cache); safe to run in a worker thread."""
    t0 = time.perf_counter()
    compiled, fresh = executables.compile_fresh(lowered)
    exe = Precision(compiled, prep.fn.x64)
    with _stats_lock:
        stats.compiles += 1
        stats.compile_s += time.perf_counter() - t0
        _programs[prep.program_key] = exe
    if digest is not None and fresh and executables.store(digest, compiled):
        executables.remember(hint, digest)
        executables.used(digest, prep.fn.x64)
    return exe


def _digest(prep: Prepared) -> str | None:
    """The name of a program's stored executable (:func:`executables.key_digest`): its
    in-memory key written down exactly (each leaf's placement by its repr, which names the
    device). None for a program over several devices (a mesh) or without a key."""
    if not prep.program_key:
        return None
    static, axes, on, (treedef, leaves) = prep.program_key
    if on.key is not None:
        return None
    devices = sorted(
        {d for x in jax.tree.leaves(prep.args) if isinstance(x, jax.Array) for d in x.sharding.device_set},
        key=lambda d: d.id,
    )
    key = (
        static.structure.key,
        static.solver,
        static.idx,
        static.n_steps,
        static.record,
        axes.key,
        treedef,
        tuple((shape, dtype, repr(sharding)) for shape, dtype, sharding in leaves),
    )
    return executables.key_digest(
        key, static.structure.family, devices, xla_options.of_devices(devices or None), prep.fn.x64
    )


def _load(prep: Prepared, digest: str | None) -> Precision | None:
    """The program's stored executable, if there is one, kept in :data:`_programs`: the
    load the command started (:func:`executables.preload`), else one here."""
    if digest is None or executables.directory() is None:
        return None
    preloaded = executables.preloaded(digest)
    if preloaded is not None:
        return _kept(prep, digest, *preloaded.result())
    return _kept(prep, digest, *executables.load_timed(digest, jax.config.jax_enable_x64))


def _kept(prep: Prepared, digest: str, compiled, seconds: float) -> Precision | None:
    """A loaded executable (None: none was) kept in :data:`_programs` as the group's
    program, counted in :data:`stats` and noted as run (:func:`executables.used`)."""
    if compiled is None:
        return None
    exe = Precision(compiled, prep.fn.x64)
    executables.used(digest, prep.fn.x64)
    with _stats_lock:
        stats.loaded += 1
        stats.load_s += seconds
        _programs[prep.program_key] = exe
    return exe


def _load_all(
    preps: Sequence[Prepared], digests: Mapping[tuple, str | None], early: Mapping[str, Any] | None = None
) -> list[Precision | None]:
    """:func:`_load` of each group's program, side by side in threads when there are several
    (deserialising an executable is C++ work outside the GIL: on one H100 the three 3-DOF
    programs of ``noise.yaml`` loaded in 1.8 s instead of 5.0 s one after another). A
    program whose entry is among the ``early`` loads (:func:`_load_early`: entry name ->
    future of the loaded executable) takes that one."""
    early = early or {}
    taken = [_taken(p, digests[p.program_key], early) for p in preps]
    rest = [p for p, exe in zip(preps, taken) if exe is None]
    if len(rest) < 2 or executables.directory() is None:
        loaded = iter([_load(p, digests[p.program_key]) for p in rest])
        return [exe if exe is not None else next(loaded) for exe in taken]
    preps = rest
    x64 = jax.config.jax_enable_x64  # the caller's (a thread-local context): the workers load under it

    def load(p):
        with jax.enable_x64(x64):
            return _load(p, digests[p.program_key])

    with ThreadPoolExecutor(max_workers=min(len(preps), COMPILE_THREADS)) as pool:
        loaded = iter(pool.map(load, preps))
    return [exe if exe is not None else next(loaded) for exe in taken]


def _taken(prep: Prepared, digest: str | None, early: Mapping[str, Any]) -> Precision | None:
    """The early load of the program's entry (:func:`_load_early`), kept in :data:`_programs`,
    or None when there is none or it failed."""
    future = early.get(digest) if digest is not None else None
    return None if future is None else _kept(prep, digest, *future.result())


def _hint(g: GroupStructure, params: Params, episodes: int, record: bool, devices: Any, shape) -> str | None:
    """The name a group's program goes by before its set-up (:func:`executables.remember`):
    its structure, batch rows, steps and devices. None on several devices (whose programs are
    not stored) or without stored executables."""
    devs = devices_mod.local_devices(devices)
    if len(devs) != 1 or executables.directory() is None:
        return None
    rows = batch_rows(episodes, None if shape is None else shape.rows, 1)
    key = ("hint", g.key, rows, tick.n_steps(params), record, devs[0].id)
    return executables.key_digest(key, g.st.family, devs, xla_options.of_devices(devs), params.dtype == "float64")


_hinted: dict[str, tuple] = {}  # hint -> the program key this process last gave it (_Programs)


def _load_early(hints: Sequence[str | None]) -> tuple[dict[str, Any], ThreadPoolExecutor | None]:
    """Start loading, in threads, the entries the ``hints`` name (:func:`executables.recall`):
    ``(entry name -> future of (executable or None, seconds), pool)``; an entry the command
    already started loading (:func:`executables.preload`) is that load. They load while the
    groups are set up; :func:`_taken` uses one only where its program's key names it."""
    hints = [h for h in hints if h is not None and _hinted.get(h) not in _programs]  # not those in memory
    digests = list(dict.fromkeys(d for d in map(executables.recall, hints) if d is not None))
    started = {d: f for d in digests if (f := executables.preloaded(d)) is not None}  # by the command
    rest = [d for d in digests if d not in started]
    if not rest:
        return started, None
    x64 = jax.config.jax_enable_x64  # the caller's (a thread-local context): the workers load under it
    pool = ThreadPoolExecutor(max_workers=min(len(rest), COMPILE_THREADS))
    return {**started, **{d: pool.submit(executables.load_timed, d, x64) for d in rest}}, pool


def program(prep: Prepared, on_compile: Callable[[str, float | None], None] | None = None) -> Precision:
    """The compiled executable of a prepared group: loaded from its stored executable
    (:mod:`executables`) or lowered and compiled, once per ``prep.program_key`` in this
    process, then reused by every group of the same structure and batch shape."""
    return _Programs([prep], on_compile).get(0)


COMPILE_THREADS = 4  # programs compiled at once (XLA's compile of one program is mostly serial)


class _Programs:
    """The programs of several prepared groups: each new one is lowered here, in order,
    and compiled in a worker thread, so the compiles run side by side and beside the
    groups already dispatched; :meth:`get` waits for group ``i``'s. ``on_compile`` hears
    ``(description, None)`` when a compile starts and ``(description, seconds)`` when the
    caller has waited for it (the seconds its lowering and the wait took)."""

    def __init__(self, preps: Sequence[Prepared], on_compile=None, hints=None, early=None):
        self.preps, self.on_compile = preps, on_compile
        hint_of = {p.program_key: h for p, h in zip(preps, hints or [None] * len(preps))}
        _hinted.update({h: k for k, h in hint_of.items() if h is not None})
        self.pending: dict[tuple, Any] = {}  # program key -> Future
        self.lowering: dict[tuple, float] = {}  # program key -> seconds its lowering took here
        new = [p for p in preps if p.program_key not in _programs]
        new = list({p.program_key: p for p in new}.values())
        t0 = time.perf_counter()
        digests = {p.program_key: _digest(p) for p in new}
        loaded = _load_all(new, digests, early)
        for p, exe in zip(new, loaded):
            if exe is not None:
                executables.remember(hint_of.get(p.program_key), digests[p.program_key])
        new = [p for p, exe in zip(new, loaded) if exe is None]
        self.load_wall_s = time.perf_counter() - t0  # naming and loading stored executables (wall time)
        self.pool = None
        if new:
            self.pool = ThreadPoolExecutor(max_workers=min(len(new), COMPILE_THREADS))
        for p in new:
            if on_compile is not None:
                on_compile(p.description, None)
            t0 = time.perf_counter()
            lowered = _lower(p)
            self.lowering[p.program_key] = time.perf_counter() - t0
            digest = digests[p.program_key]
            self.pending[p.program_key] = self.pool.submit(_compile, p, lowered, digest, hint_of.get(p.program_key))

    def get(self, i: int) -> Precision:
        prep = self.preps[i]
        future = self.pending.pop(prep.program_key, None)
        if future is None:
            with _stats_lock:
                stats.reused += 1
            return _programs[prep.program_key]
        t0 = time.perf_counter()
        exe = future.result()
        if self.on_compile is not None:
            self.on_compile(prep.description, self.lowering[prep.program_key] + time.perf_counter() - t0)
        if not self.pending and self.pool is not None:
            self.pool.shutdown(wait=False)
        return exe


def execute(prep: Prepared) -> list[dict]:
    """Run a prepared group; rows in ``prep.specs`` order."""
    record = bool(prep.program_key) and prep.program_key[0].record
    picked, _ = jax.device_get(_results(program(prep)(*prep.args), record))
    return _rows_from(picked, prep.specs)


def groups(specs: Sequence) -> dict[Any, list[int]]:
    """Indices of ``specs`` grouped by compile key, in first-seen order."""
    return {g.key: members for g, members in _grouped(specs)}


def _grouped(specs: Sequence) -> list[tuple[GroupStructure, list[int]]]:
    out: dict[Any, tuple[GroupStructure, list[int]]] = {}
    seen: dict[tuple, GroupStructure] = {}  # each (Params object, controller): hashed once
    for i, s in enumerate(specs):
        k = (id(s.params), s.controller)
        if k not in seen:
            seen[k] = group_structure(s.params, s.controller)
        g = seen[k]
        out.setdefault(g.key, (g, []))[1].append(i)
    return list(out.values())


def _arg_layout(args) -> tuple:
    """What a compiled executable takes: the arguments' tree structure (compared as jit
    compares it: the MJX model's static fields by value) and each leaf's shape, dtype and
    placement."""
    leaves, treedef = jax.tree.flatten(args)
    return treedef, tuple((x.shape, str(x.dtype), getattr(x, "sharding", None)) for x in leaves)


def _axes_sig(model_axes):
    if model_axes is None:
        return None
    return tuple(jax.tree.leaves(model_axes, is_leaf=lambda x: x is None))


def _results(out, record: bool):
    """The parts of a rollout's output the rows read (and the trace): what comes back to
    the host, in one transfer for every group (not the final plant and solver states)."""
    final, ys = out if record else (out, None)
    picked = (final.ts.status, final.ts.t_fail, final.acc, None if final.qp is None else final.n_admm)
    return picked, ys


def _rows(final: Carry, specs) -> list[dict]:
    """The rows of a rollout's final carry (on the device or the host), in ``specs`` order."""
    return _rows_from(_results(final, False)[0], specs)


def _rows_from(picked, specs) -> list[dict]:
    status, t_fail, acc, n_admm = (None if x is None else jax.tree.map(np.asarray, x) for x in picked)
    n = len(specs)
    status, t_fail = status[:n], t_fail[:n]
    p0 = specs[0].params
    cols = metrics.finalize_batch(acc, p0.plant.dof, p0.plant.timestep_s, p0.task.hover_only)
    cols = {k: v[:n].tolist() for k, v in cols.items()}  # Python floats: one conversion per column
    ok = status == tick.STATUS_OK
    steps = np.where(ok, tick.n_steps(p0), np.rint(np.where(ok, 0.0, t_fail) / p0.plant.timestep_s)).astype(int)
    admm = None
    if n_admm is not None:
        admm = (n_admm[:n] / np.maximum(steps, 1)).tolist()
    return tick.result_rows(
        status.tolist(), t_fail.tolist(), cols, p0.plant.dof, p0.task.hover_only, steps.tolist(), admm_fraction=admm
    )


def run_batch(
    specs: Sequence,
    record: bool = False,
    devices: Any = "all",
    shapes: Mapping[Any, BatchShape] | None = None,
    on_compile: Callable[[str, float | None], None] | None = None,
) -> list[dict]:
    """Backend ``jax``: group by structure, one batched call per group, rows in input order.

    Every group is prepared first; then each group's program is compiled (or taken from
    this process's cache) and dispatched, so a compile overlaps the groups already
    running, and every group's results come back in one transfer at the end.
    ``shapes`` (compile key -> :class:`BatchShape`) and ``on_compile`` default to the
    enclosing :func:`options`.

    ``record``: each row also carries ``row["trace"]``, the episode's raw per-tick record
    (the CPU path's fields; ticks after a failure are dropped).
    """
    opts = _OPTIONS.get() or Options()
    shapes = opts.shapes if shapes is None else shapes
    on_compile = opts.on_compile if on_compile is None else on_compile
    t0 = time.perf_counter()
    grouped = _grouped(specs)
    shape_of = [None if shapes is None else shapes.get(g.key) for g, _ in grouped]
    hints = [_hint(g, specs[m[0]].params, len(m), record, devices, shape) for (g, m), shape in zip(grouped, shape_of)]
    early, pool = _load_early(hints)  # the stored programs load while the groups are set up
    preps, members_of = [], []
    for (g, members), shape in zip(grouped, shape_of):
        group = [specs[i] for i in members]
        preps.append(prepare_group(group, group[0].params, record, devices, shape=shape, group=g))
        members_of.append(members)
    t1 = time.perf_counter()
    waited = [0.0]  # the lowering and the compiles this thread waited for

    def note(description: str, seconds: float | None) -> None:
        if seconds is not None:
            waited[0] += seconds
        if on_compile is not None:
            on_compile(description, seconds)

    programs = _Programs(preps, note, hints, early)
    if pool is not None:
        pool.shutdown(wait=False)  # an early load no program took finishes and is dropped
    waited[0] += programs.load_wall_s  # loading stored executables is not running them
    stats.load_wait_s += programs.load_wall_s
    outs = [_results(programs.get(i)(*prep.args), record) for i, prep in enumerate(preps)]
    outs = jax.device_get(outs)
    stats.prepare_s += t1 - t0
    stats.run_s += time.perf_counter() - t1 - waited[0]
    rows: list[dict | None] = [None] * len(specs)
    for prep, members, (picked, ys) in zip(preps, members_of, outs):
        for j, (b, r) in enumerate(zip(prep.order, _rows_from(picked, prep.specs))):
            if record:
                r["trace"] = {k: np.asarray(v[: r["steps"], j]) for k, v in ys.items()}
            rows[members[b]] = r
    return rows  # type: ignore[return-value]
