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

One compiled function per (structure, batch layout): a ``lax.scan`` over ticks whose
body steps the family's Shared recursion once per distinct design (:class:`Designs`; the
exosystem KF's covariance), runs the tick driver's ``pre`` vmapped over the batch, then
the QP solver on the whole batch, then ``post`` and the MJX step vmapped again. Failures (QP infeasible,
divergence) set a per-episode status and freeze that episode's metrics without
stopping the batch.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from functools import lru_cache
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mcengine import metrics
from mcengine.control import registry
from mcengine.params import Params
from mcengine.plant import fields, mjx_plant
from mcengine.qp import solvers
from mcengine.rollout import devices as devices_mod
from mcengine.rollout import tick, xla_options
from mcengine.rollout.precision import Precision, cast_args, float64
from mcengine.scenario import surface as surf


class Designs(NamedTuple):
    """The distinct designs of a family's Shared recursion in a batch
    (:func:`tick.design_consts`; the exosystem KF's covariance): run once per design."""

    consts: Any  # (D, ...) each design's constants (replicated over devices)
    index: Any  # (B,) int32: each episode's design


class Carry(NamedTuple):
    data: Any  # (B, ...) mjx.Data
    ts: tick.TickState
    acc: metrics.Acc
    qp: Any  # solvers.initial_state's pytree; None: no QP
    n_admm: jnp.ndarray  # (B,) live ticks whose QP needed the ADMM (the shortcut did not apply)


def solver_kind(params: Params, S: tick.Structure) -> str:
    if S.qp is None:
        return "none"
    solver = params.controller.solver or "admm"
    if solver == "osqp":
        raise ValueError(
            "controller.solver=osqp is the CPU reference solver; backend=jax solves "
            "with admm (default) or unconstrained"
        )
    return solver


@lru_cache(maxsize=4096)
def structure_key(params: Params, controller: str):
    """Episodes with equal keys share one compiled rollout."""
    spec = registry.get(controller, params.plant.dof)
    c = params.controller
    S = tick.make_structure(params, spec)
    return (
        S.key,
        params.plant.tip,
        params.duration_s,
        params.task.hover_only,
        solver_kind(params, S),
        c.admm_iters,
        c.admm_rho,
        c.admm_fail_res,
        c.qp_shortcut,
        c.admm_buffer,
        c.qp_active_set_rounds,
        params.dtype,
        surf.table_key(params.surface, params.plant.timestep_s),
    )


class Static(NamedTuple):
    """What one compiled rollout closes over (hashable: the jit cache key)."""

    structure: tick.Structure
    solver: solvers.Settings | None  # None: the family has no QP
    idx: Any
    n_steps: int
    record: bool = False  # also return every tick's raw trace (``mcengine run``)


def _tick(S: Static, model, model_axes, ec, cc, factors, designs, ds, c: Carry, k):
    st, idx = S.structure, S.idx
    rd = jax.vmap(lambda d: tick.Reading(*mjx_plant.read(idx, d), mjx_plant.tip_force(idx, d)))(c.data)
    shared = None
    if designs is not None:  # the Shared recursion once per design, its output per episode
        ds, out = jax.vmap(lambda dc, d: tick.design_step(st, dc, d, k))(designs.consts, ds)
        shared = jax.tree.map(lambda x: x[designs.index], out)
    ts, qp, u_direct, rd = jax.vmap(lambda a, b, t_, r, sh: tick.pre(st, a, b, t_, r, k, sh))(cc, ec, c.ts, rd, shared)
    warm, x, usable, n_admm = c.qp, None, jnp.ones(rd.p.shape[0], bool), c.n_admm
    if st.qp is not None:
        active = ts.status == tick.STATUS_OK
        x, warm, usable, used_admm = solvers.solve(S.solver, factors, qp, c.qp, active)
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
    if S.record:  # the raw per-tick record, the same fields as the CPU path's trace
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
    return Carry(data, ts, acc, warm, n_admm), ds, ys


@lru_cache(maxsize=32)
def _compiled(S: Static, model_axes: tick.Keyed, mesh: tick.Keyed):
    """The jit(scan(vmap)) of one structure; cached by structure, batch layout and mesh.
    On several devices each runs the whole scan on its shard of the batch (shard_map)."""

    def rollout(model, ec, cc, init: Carry, factors, designs):
        ds0 = None if designs is None else jax.vmap(lambda dc: tick.design_init(S.structure, dc))(designs.consts)

        def body(cd, k):
            c, ds, ys = _tick(S, model, model_axes.value, ec, cc, factors, designs, cd[1], cd[0], k)
            return (c, ds), ys

        (final, _), ys = jax.lax.scan(body, (init, ds0), jnp.arange(S.n_steps))
        return (final, ys) if S.record else final

    if mesh.value is None:
        return jax.jit(rollout, compiler_options=xla_options.of_devices())
    b = PartitionSpec(devices_mod.AXIS)
    out = (b, PartitionSpec(None, devices_mod.AXIS)) if S.record else b
    specs = _in_specs(model_axes.value, S.structure.family.shared is not None)
    return jax.jit(
        jax.shard_map(rollout, mesh=mesh.value, in_specs=specs, out_specs=out, check_vma=False),
        compiler_options=xla_options.of_devices(list(mesh.value.devices.flat)),
    )


def _in_specs(model_axes, shared: bool):
    """(model, ec, cc, carry, factors, designs): batch-sharded or replicated (a design's
    constants are replicated, each episode's design index sharded with the batch)."""
    b, rep = PartitionSpec(devices_mod.AXIS), PartitionSpec()
    model_spec = (
        rep
        if model_axes is None
        else jax.tree.map(lambda ax: rep if ax is None else b, model_axes, is_leaf=lambda x: x is None)
    )
    return (model_spec, b, b, b, rep, Designs(rep, b) if shared else rep)


def _place(args, model_axes, mesh):
    """Put each argument on the mesh as the rollout's shard_map expects it."""
    out = []
    for a, spec in zip(args, _in_specs(model_axes, args[-1] is not None)):
        if isinstance(spec, Designs):
            out.append(Designs(*(jax.device_put(x, NamedSharding(mesh, sp)) for x, sp in zip(a, spec))))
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


def _pad(tree, n: int):
    """Append copies of the first episode so the leading (batch) axis has length ``n``."""

    def pad(x):
        extra = n - x.shape[0]
        xp = np if isinstance(x, np.ndarray) else jnp
        return x if extra == 0 else xp.concatenate([x, xp.broadcast_to(x[:1], (extra,) + x.shape[1:])])

    return jax.tree.map(pad, tree)


@lru_cache(maxsize=64)
def _fresh_program(settings, qp_shape, n: int):
    """``n`` episodes' metric accumulators and QP solver states before the first tick
    (None: no QP state), built on the device by one compiled program."""

    def fresh():
        broadcast = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)  # noqa: E731
        qstate = None if qp_shape is None else solvers.initial_state(settings, *qp_shape)
        return broadcast(metrics.init()), broadcast(qstate)

    return jax.jit(fresh)


def _init_key(params: Params) -> Params:
    """The point with the true plant's numbers (fields.KEYS) at their defaults."""
    return params.model_copy(update={"plant": fields.layout(params.plant)})


def _stack(trees):
    """Leaf-wise NumPy stack of per-point pytrees (one row per point)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _init_batch(S: tick.Structure, points, seeds, settings):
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
    ccs = [spec.family.consts(p, S.static, spec.switches) for p, spec in points]
    pc, cc = _stack(pcs), _stack(ccs)  # one row per point; episode e reads row sel[e]
    kinds: dict[str, list[int]] = defaultdict(list)  # sensor.prehistory is static (a branch)
    for e, i in enumerate(sel):
        kinds[points[i][0].sensor.prehistory].append(e)
    parts, perm = [], []
    for kind, members in kinds.items():
        m = slice(None) if len(kinds) == 1 else np.asarray(members, dtype=np.intp)
        parts.append(tick.initial_batch(S, pc, cc, seed[m], kind, rows=sel[m]))
        perm += members
    if len(parts) == 1:
        ec, ts, tip0, s0, sdot0 = parts[0]
    else:
        inv = np.argsort(np.asarray(perm))
        ec, ts, tip0, s0, sdot0 = jax.tree.map(lambda *xs: np.concatenate(xs)[inv], *parts)
    qp_shape = None if settings is None or settings.kind != "admm" else (S.qp.P.shape[0], S.qp.A.shape[0])
    acc, qstate = _fresh_program(settings, qp_shape, n)()
    designs = _designs(S, ccs, pcs, sel)
    if designs is not None:  # the rollout steps the Shared state once per design, not per episode
        ts = ts._replace(design=None)
    return ec, (cc, sel), Carry((tip0, s0, sdot0), ts, acc, qstate, np.zeros(n, np.int32)), designs


@jax.jit
def _gather(tree, index):
    """Rows ``index`` of every leaf of a pytree of per-point arrays, on the device."""
    return jax.tree.map(lambda x: x[index], tree)


@lru_cache(maxsize=64)
def _reset_program(idx):
    """Every episode's initial ``mjx.Data`` from one template, compiled (a pure scatter)."""
    return jax.jit(jax.vmap(lambda d, a, b, c: mjx_plant.reset(d, idx, a, b, c), in_axes=(None, 0, 0, 0)))


def _designs(S: tick.Structure, ccs, pcs, sel) -> Designs | None:
    """The distinct designs of the family's Shared recursion among the points (compared
    bit for bit on the host) and each episode's design (None: no recursion)."""
    if S.family.shared is None:
        return None
    table: dict[tuple, int] = {}
    consts, of_point = [], []
    for c, p in zip(ccs, pcs):
        dc = tick.design_consts(S, c, p.sensor)
        key = tuple((np.asarray(x).dtype.str, np.shape(x), np.asarray(x).tobytes()) for x in jax.tree.leaves(dc))
        if key not in table:
            table[key] = len(consts)
            consts.append(dc)
        of_point.append(table[key])
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *consts)
    return Designs(stacked, np.asarray(of_point, dtype=np.int32)[sel])


class Prepared(NamedTuple):
    """A group ready to run: the jitted batch function, its arguments, the episode order."""

    fn: Any
    args: tuple
    specs: Sequence  # the group's episodes in batch order
    order: list[int]  # their positions in the group as given


def admm_capacity(buffer: float, episodes: int, n_devices: int = 1) -> int | None:
    """Rows of the ADMM buffer (``controller.admm_buffer`` of the batch each device runs,
    its shard); None: one full pass. Per shard, not per group: on two CPU devices the
    3-DOF noise bench ran 1.15x faster with it (49.8 -> 43.3 s, rows bit-identical)."""
    if buffer >= 1.0:
        return None
    return max(1, math.ceil(buffer * (devices_mod.padded(episodes, n_devices) // n_devices)))


@float64
def prepare_group(specs: Sequence, structure_params: Params, record: bool = False, devices: Any = "all") -> Prepared:
    """Models, initial carries and solver factors for episodes sharing one structure.

    The episodes are reordered point by point (``Prepared.specs`` is that order). On
    several devices that order is interleaved (:func:`_interleaved`) and the batch is padded
    to a multiple of their count (rows beyond ``len(Prepared.specs)`` are padding).
    """
    dof = structure_params.plant.dof
    S = tick.make_structure(structure_params, registry.get(specs[0].controller, dof))
    solver = solver_kind(structure_params, S)
    key = structure_key(structure_params, specs[0].controller)
    # The episodes of one point usually share one Params object: hash and compare each
    # distinct object once, not once per episode.
    by_object: dict[tuple, list[int]] = defaultdict(list)
    for i, s in enumerate(specs):
        by_object[(id(s.params), s.controller)].append(i)
    distinct = {id(specs[m[0]].params): specs[m[0]].params for m in by_object.values()}
    plants = list(dict.fromkeys(p.plant for p in distinct.values()))
    model, model_axes, idx = mjx_plant.plant_batch(plants)
    row = {pl: i for i, pl in enumerate(plants)}
    plant_row = {k: row[p.plant] for k, p in distinct.items()}
    init_key = {k: _init_key(p) for k, p in distinct.items()}
    # Episodes whose points differ only in the true plant's numbers (fields.KEYS, which no
    # controller reads) share one initial-carry computation, vmapped over their seeds.
    points: dict[Any, list[int]] = defaultdict(list)
    for (pid, controller), members in by_object.items():
        points[(init_key[pid], controller)] += members
    order, plant_of, per_point, seeds = [], [], [], []
    for j, ((params, controller), members) in enumerate(points.items()):
        members.sort()  # spec order within a point
        per_point.append((params, registry.get(controller, dof)))
        seeds += [(j, specs[i].seed) for i in members]
        order += members
        plant_of += [plant_row[id(specs[i].params)] for i in members]
    factors, settings = None, None
    c = structure_params.controller
    mesh = devices_mod.mesh(devices)
    if mesh is not None:  # each device's shard a strided sample of the points, not a run of them
        perm = _interleaved(len(order), mesh.size)
        order, plant_of, seeds = ([x[i] for i in perm] for x in (order, plant_of, seeds))
    if solver != "none":
        platform = devices_mod.local_devices(devices)[0].platform
        blocks = solvers.qp_blocks(S.qp.P, S.qp.A, solver, c.qp_shortcut, platform)
        factors = solvers.setup(S.qp.P, S.qp.A, solver, c.admm_rho, blocks)
        capacity = admm_capacity(c.admm_buffer, len(order), 1 if mesh is None else mesh.size)
        settings = solvers.Settings(
            solver, c.admm_iters, c.admm_fail_res, c.qp_shortcut, capacity, c.qp_active_set_rounds, blocks
        )
    ec, (cc_points, cc_of), carry, designs = _init_batch(S, per_point, seeds, settings)
    data0 = mjx_plant.make_data(mjx_plant.mjx_model(fields.layout(plants[0]))[0])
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
    static = Static(S, settings, idx, tick.n_steps(structure_params), record)
    if mesh is not None:
        n = devices_mod.padded(len(order), mesh.size)
        ec, cc_of, carry = _pad((ec, cc_of, carry), n)
        if designs is not None:
            designs = designs._replace(index=_pad(designs.index, n))
        if model_axes is not None:
            model = jax.tree.map(
                lambda leaf, ax: leaf if ax is None else _pad(leaf, n), model, model_axes, is_leaf=lambda x: x is None
            )
    fn = _compiled(
        static,
        tick.Keyed(model_axes, (key, _axes_sig(model_axes))),
        tick.Keyed(mesh, None if mesh is None else tuple(d.id for d in mesh.devices.flat)),
    )
    dtype = structure_params.dtype
    # Each episode's family constants (3.4 KB an episode in the 1-DOF ablation, the same for
    # every episode of a point): gathered from the points' rows on the device, not on the host.
    cc = _gather(jax.device_put(cast_args(cc_points, dtype)), jax.device_put(np.asarray(cc_of, np.int32)))
    args = cast_args((model, ec, cc, carry, factors, designs), dtype)
    # Host (NumPy) leaves become device arrays here, under float64: a caller that runs an
    # AOT-compiled `fn.lower(*args).compile()` outside the float64 context (mcengine bench)
    # must not see them converted to float32 at the call. (`device_put`, not `jnp.asarray`:
    # the latter compiles a small program per shape for a NumPy array.)
    args = jax.tree.map(lambda x: jax.device_put(x) if isinstance(x, np.ndarray) else x, args)
    if mesh is not None:
        args = _place(args, model_axes, mesh)
    return Prepared(Precision(fn, dtype == "float64"), args, [specs[i] for i in order], order)


def execute(prep: Prepared) -> list[dict]:
    """Run a prepared group; rows in ``prep.specs`` order."""
    return _rows(prep.fn(*prep.args), prep.specs)


def groups(specs: Sequence) -> dict[Any, list[int]]:
    """Indices of ``specs`` grouped by compiled structure, in first-seen order."""
    out: dict[Any, list[int]] = defaultdict(list)
    seen: dict[tuple, Any] = {}  # the key of each (Params object, controller): hashed once
    for i, s in enumerate(specs):
        k = (id(s.params), s.controller)
        if k not in seen:
            seen[k] = structure_key(s.params, s.controller)
        out[seen[k]].append(i)
    return out


def _axes_sig(model_axes):
    if model_axes is None:
        return None
    return tuple(jax.tree.leaves(model_axes, is_leaf=lambda x: x is None))


def _rows(final: Carry, specs) -> list[dict]:
    status = np.asarray(final.ts.status)[: len(specs)]
    t_fail = np.asarray(final.ts.t_fail)[: len(specs)]
    p0 = specs[0].params
    cols = metrics.finalize_batch(final.acc, p0.plant.dof, p0.plant.timestep_s, p0.task.hover_only)
    cols = {k: v[: len(specs)].tolist() for k, v in cols.items()}  # Python floats: one conversion per column
    ok = status == tick.STATUS_OK
    steps = np.where(ok, tick.n_steps(p0), np.rint(np.where(ok, 0.0, t_fail) / p0.plant.timestep_s)).astype(int)
    admm = None
    if final.qp is not None:
        admm = (np.asarray(final.n_admm)[: len(specs)] / np.maximum(steps, 1)).tolist()
    return tick.result_rows(
        status.tolist(), t_fail.tolist(), cols, p0.plant.dof, p0.task.hover_only, steps.tolist(), admm_fraction=admm
    )


def run_batch(specs: Sequence, record: bool = False, devices: Any = "all") -> list[dict]:
    """Backend ``jax``: group by structure, one batched call per group, rows in input order.

    ``record``: each row also carries ``row["trace"]``, the episode's raw per-tick record
    (the CPU path's fields; ticks after a failure are dropped).
    """
    rows: list[dict | None] = [None] * len(specs)
    for members in groups(specs).values():
        group = [specs[i] for i in members]
        prep = prepare_group(group, group[0].params, record, devices)
        out = prep.fn(*prep.args)
        final, ys = out if record else (out, None)
        for j, (b, r) in enumerate(zip(prep.order, _rows(final, prep.specs))):
            if record:
                n = r["steps"]
                r["trace"] = {k: np.asarray(v[:n, j]) for k, v in ys.items()}
            rows[members[b]] = r
    return rows  # type: ignore[return-value]
