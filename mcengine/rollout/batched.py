"""Batched path: MJX plant + the shared controllers + JAX QP solvers in one jit(scan(vmap)).

Episodes are grouped by *structure* (controller family and the constant QP
matrices, the MJX model's static layout). Within a group every episode may have
its own plant (a MuJoCo model compiled per distinct plant point, so that
mass-derived constants such as ``body_invweight0`` and the calibrated contact are
right; only the fields that differ are batched), its own seed, its own ablation
switches and its own non-structural parameters (noise, latency, detune, budget, …).
Initial states are built per grid point with ``vmap`` over seeds, so preparing a
100 000-episode batch costs about as much as preparing one per point.
Time is the step index times ``Ts``; nothing accumulates a float time.
``Params.dtype = "float32"`` runs a group in single precision (:class:`Precision`).

One compiled function per (structure, batch size): a ``lax.scan`` over ticks of a
``vmap`` over episodes. Failures (QP infeasible, divergence) set a per-episode
status and freeze that episode's metrics without stopping the batch.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from functools import lru_cache
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mcengine import metrics
from mcengine.control import controller as ctl
from mcengine.control import registry
from mcengine.params import GRAVITY, Params
from mcengine.plant.mjcf import build_mjcf
from mcengine.plant.model import indices
from mcengine.plant.mjx_import import mjx
from mcengine.qp import admm
from mcengine.qp.types import is_usable
from mcengine.rollout import common
from mcengine.scenario import sensor as sens
from mcengine.scenario import surface as surf

# (Newton iterations, line-search iterations) of MJX's constraint solver by DOF.
# Under vmap its loops run to the batch maximum, so they are capped: for the
# frictionless 1-DOF contact one iteration is exact (MJX = MuJoCo C to ~1e-16 m);
# the 3-DOF elliptic friction cone needs 3/6 (6e-8 m after 0.9 s of sliding
# contact, against 1.4e-5 m with 1/4). Both are tested against MuJoCo C.
MJX_SOLVER = {1: (1, 4), 3: (3, 6)}


@lru_cache(maxsize=64)
def mjx_model(plant) -> tuple[Any, Any]:
    """(mjx.Model, Indices) of a plant point; same MJCF as the CPU path."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(plant))
    m.opt.iterations, m.opt.ls_iterations = MJX_SOLVER[plant.dof]
    return mjx.put_model(m), indices(m, plant.dof)


def stack_models(models):
    """Stack distinct mjx models leaf by leaf: (model, in_axes) batching only what differs.

    MJX keeps some fields (geom types, ...) as static tree structure: models are
    grouped so that every model in one stack has the same structure.
    """
    treedefs = {jax.tree.structure(m) for m in models}
    if len(treedefs) != 1:
        raise ValueError("plant points with different MJX layouts (e.g. tip shapes) cannot share a batch")
    leaves0, treedef = jax.tree.flatten(models[0])
    all_leaves = [jax.tree.flatten(m)[0] for m in models]
    out, axes = [], []
    for i, leaf in enumerate(leaves0):
        vals = [lv[i] for lv in all_leaves]
        if all(np.array_equal(np.asarray(v), np.asarray(leaf)) for v in vals[1:]):
            out.append(leaf)
            axes.append(None)
        else:
            out.append(jnp.stack([jnp.asarray(v) for v in vals]))
            axes.append(0)
    return jax.tree.unflatten(treedef, out), jax.tree.unflatten(treedef, axes)


class Carry(NamedTuple):
    data: Any
    cs: ctl.CtrlState
    ss: sens.SensorState
    acc: metrics.Acc
    qp: admm.ADMMState | None
    status: jnp.ndarray
    t_fail: jnp.ndarray


def _solver_kind(params: Params, spec) -> str:
    if not spec.uses_qp:
        return "none"
    solver = params.controller.solver or "admm"
    if solver == "osqp":
        raise ValueError("controller.solver=osqp is the CPU reference solver; backend=jax solves "
                         "with admm (default) or unconstrained")
    return solver


def structure_key(params: Params, controller: str):
    """Episodes with equal keys share one compiled rollout."""
    spec = registry.get(controller)
    c = params.controller
    return (ctl.structure_key(params, spec), params.plant.tip, params.duration_s,
            _solver_kind(params, spec), c.admm_iters, c.admm_rho, c.admm_fail_res, params.dtype)


class Static(NamedTuple):
    """What one compiled rollout closes over (hashable: the jit cache key)."""

    structure: ctl.Structure
    solver: str
    iters: int
    fail_res: float
    idx: Any
    n_steps: int


def _tick(S: Static, model, ec, cc, factors, P_inv, c: Carry, k):
    st, idx = S.structure, S.idx
    data = c.data
    tq, tv, sq, sv = (jnp.array(x) for x in (idx.tip_q, idx.tip_v, idx.tissue_q, idx.tissue_v))
    p, v = data.qpos[tq], data.qvel[tv]
    s, sdot = data.qpos[sq], data.qvel[sv]
    t = k * st.Ts
    diverged = (c.status == common.STATUS_OK) & common.bad_state(jnp, p, v, s, sdot)
    status = jnp.where(diverged, common.STATUS_DIVERGED, c.status)
    t_fail = jnp.where(diverged, t, c.t_fail)
    p, v, s, sdot = (jnp.where(jnp.isfinite(a), a, 0.0) for a in (p, v, s, sdot))
    z_s, z_p = common.draws(ec, k, st.dof)
    cs, ss, qp, u_direct = common.tick_pre(st, cc, ec, c.cs, c.ss, k, p, v, s, z_s, z_p)
    qstate, x, ok = c.qp, None, jnp.asarray(True)
    if S.solver == "admm":
        sol, qstate = admm.admm_solve(factors, qp.q, qp.l, qp.u, c.qp, S.iters)
        # Infeasible: OSQP's certificate, or (fixed iterations may stop before the
        # certificate forms) a primal residual far above what feasible solves reach.
        ok = is_usable(sol.status) & (sol.prim_res <= S.fail_res)
        x = jnp.where(ok, sol.x, 0.0)
        qstate = jax.tree.map(lambda a: jnp.where(ok, a, 0.0), qstate)  # restart cold after a failure
    elif S.solver == "unconstrained":
        sol = admm.unconstrained_solve(P_inv, qp.q)
        ok = is_usable(sol.status)
        x = jnp.where(ok, sol.x, 0.0)
    if st.spec.uses_qp and not st.fallback:  # 1-DOF MPC: an infeasible QP ends the episode
        infeasible = (status == common.STATUS_OK) & ~ok
        status = jnp.where(infeasible, common.STATUS_QP_INFEASIBLE, status)
        t_fail = jnp.where(infeasible, t, t_fail)
    cs, u_cmd, aux = ctl.control_post(st, cc, cs, u_direct, x, ok)
    live = status == common.STATUS_OK
    # A failed episode is parked: gravity compensation only, metrics frozen.
    hold = jnp.zeros_like(u_cmd).at[0].set(st.m_nom * GRAVITY)
    u_cmd = jnp.where(live, u_cmd, hold)
    ctrl = data.ctrl.at[jnp.array(idx.tip_ctrl)].set(u_cmd)
    ctrl = ctrl.at[jnp.array(idx.servo_ctrl)].set(surf.surface(ec.surface, t, st.dof))
    data = mjx.step(model, data.replace(ctrl=ctrl))
    sig = common.signals(st.task, t, p, v, s, sdot, data.qfrc_constraint[tv], aux.slack, aux.fallback)
    acc = metrics.update(c.acc, ec.win, ec.v_budget, sig, live)
    return Carry(data, cs, ss, acc, qstate, status, t_fail), None


@lru_cache(maxsize=32)
def _compiled(S: Static, model_axes: common.Keyed):
    """The jit(vmap(scan)) of one structure; cached by structure and batch layout."""

    def episode_rollout(model, ec, cc, init: Carry, factors, P_inv):
        def body(c, k):
            return _tick(S, model, ec, cc, factors, P_inv, c, k)

        final, _ = jax.lax.scan(body, init, jnp.arange(S.n_steps))
        return final

    return jax.jit(jax.vmap(episode_rollout, in_axes=(model_axes.value, 0, 0, 0, None, None)))


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)


def _concat(trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def _init_point(structure, params: Params, spec, seeds, model, idx, solver):
    """Batched initial carry of the episodes of one (grid point, controller): vmap over seeds."""
    n = len(seeds)
    cc = ctl.make_consts(params, spec)
    ec, cs, ss, tip0, s0 = jax.vmap(lambda sd: common.initial(structure, params, cc, sd))(
        jnp.asarray(seeds))
    data = _broadcast(mjx.make_data(model), n)
    data = data.replace(qpos=data.qpos.at[:, jnp.array(idx.tip_q)].set(tip0)
                        .at[:, jnp.array(idx.tissue_q)].set(s0))
    acc = _broadcast(metrics.init(len(metrics.WINDOWS)), n)
    qstate = None
    if solver == "admm":
        P, A = structure.qp_matrices
        qstate = _broadcast(admm.admm_init_state(P.shape[0], A.shape[0]), n)
    status = jnp.full((n,), common.STATUS_OK)
    carry = Carry(data, cs, ss, acc, qstate, status, jnp.full((n,), jnp.nan))
    return ec, _broadcast(cc, n), carry


class Precision(NamedTuple):
    """A jitted function traced and run at one precision (``Params.dtype``).

    float32 traces with ``jax_enable_x64`` off, so every constant the rollout closes
    over (structure matrices, gains, indices) becomes float32/int32 too; the
    arguments are cast by :func:`cast_args`.
    """

    fn: Any
    x64: bool

    def __call__(self, *args):
        with jax.enable_x64(self.x64):
            return self.fn(*args)

    def lower(self, *args):
        with jax.enable_x64(self.x64):
            return self.fn.lower(*args)


def cast_args(tree, dtype: str):
    """float64 -> float32 and int64 -> int32 leaves for a float32 run; unchanged otherwise."""
    if dtype == "float64":
        return tree

    def cast(x):
        if isinstance(x, jax.Array | np.ndarray):
            if jnp.issubdtype(x.dtype, jnp.floating):
                return jnp.asarray(x, jnp.float32)
            if x.dtype == np.int64:
                return jnp.asarray(x, jnp.int32)
            if x.dtype == np.uint64:
                return jnp.asarray(x, jnp.uint32)
        return x

    return jax.tree.map(cast, tree)


class Prepared(NamedTuple):
    """A group ready to run: the jitted batch function, its arguments, the episode order."""

    fn: Any
    args: tuple
    specs: Sequence  # the group's episodes in batch order
    order: list[int]  # their positions in the group as given


def prepare_group(specs: Sequence, structure_params: Params) -> Prepared:
    """Models, initial carries and solver factors for episodes sharing one structure.

    The episodes are reordered point by point (``Prepared.specs`` is that order).
    """
    spec0 = registry.get(specs[0].controller)
    structure = ctl.make_structure(structure_params, spec0)
    solver = _solver_kind(structure_params, spec0)
    key = structure_key(structure_params, specs[0].controller)
    plants = list(dict.fromkeys(s.params.plant for s in specs))
    models = [mjx_model(pl)[0] for pl in plants]
    idx = mjx_model(plants[0])[1]
    points: dict[Any, list[int]] = defaultdict(list)
    for i, s in enumerate(specs):
        points[(s.params, s.controller)].append(i)
    order, parts, plant_of = [], [], []
    for (params, controller), members in points.items():
        model = models[plants.index(params.plant)]
        parts.append(_init_point(structure, params, registry.get(controller),
                                 [specs[i].seed for i in members], model, idx, solver))
        order += members
        plant_of += [plants.index(params.plant)] * len(members)
    ec, cc, carry = (_concat(x) for x in zip(*parts))
    if len(models) > 1:
        stacked, axes = stack_models(models)
        sel = jnp.asarray(plant_of)
        model = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[sel], stacked, axes,
                             is_leaf=lambda x: x is None)
        model_axes = axes
    else:
        model, model_axes = models[0], None
    factors = P_inv = None
    c = structure_params.controller
    if solver == "admm":
        P, A = structure.qp_matrices
        factors = admm.admm_setup(P, A, admm.ADMMSettings(rho=c.admm_rho, iters=c.admm_iters))
    elif solver == "unconstrained":
        if structure.coupled is not None:
            raise ValueError("controller.solver=unconstrained would ignore the shear rows; use admm for 3-DOF")
        P_inv = jnp.asarray(structure.mats.H_inv)
    static = Static(structure, solver, c.admm_iters, c.admm_fail_res, idx, common.n_steps(structure_params))
    fn = _compiled(static, common.Keyed(model_axes, (key, _axes_sig(model_axes))))
    dtype = structure_params.dtype
    args = cast_args((model, ec, cc, carry, factors, P_inv), dtype)
    return Prepared(Precision(fn, dtype == "float64"), args, [specs[i] for i in order], order)


def execute(prep: Prepared) -> list[dict]:
    """Run a prepared group; rows in ``prep.specs`` order."""
    return _rows(prep.fn(*prep.args), prep.specs)


def groups(specs: Sequence) -> dict[Any, list[int]]:
    """Indices of ``specs`` grouped by compiled structure, in first-seen order."""
    out: dict[Any, list[int]] = defaultdict(list)
    for i, s in enumerate(specs):
        out[structure_key(s.params, s.controller)].append(i)
    return out


def _axes_sig(model_axes):
    if model_axes is None:
        return None
    return tuple(jax.tree.leaves(model_axes, is_leaf=lambda x: x is None))


def _rows(final: Carry, specs) -> list[dict]:
    status = np.asarray(final.status)
    t_fail = np.asarray(final.t_fail)
    p0 = specs[0].params
    cols = metrics.finalize_batch(final.acc, p0.plant.dof, p0.plant.timestep_s)
    n_steps = common.n_steps(p0)
    rows = []
    for i in range(len(specs)):
        ok = status[i] == common.STATUS_OK
        row = {"status": common.STATUS_NAMES[int(status[i])], "t_fail_s": float(t_fail[i])}
        row.update({k: float(v[i]) if ok else float("nan") for k, v in cols.items()})
        row.update({"solve_mean_us": float("nan"), "solve_p95_us": float("nan"),
                    "solve_max_us": float("nan"),
                    # ticks completed (a failed episode stops at its failure tick)
                    "steps": n_steps if ok else int(round(t_fail[i] / p0.plant.timestep_s))})
        rows.append(row)
    return rows


def run_batch(specs: Sequence) -> list[dict]:
    """Backend ``jax``: group by structure, one batched call per group, rows in input order."""
    rows: list[dict | None] = [None] * len(specs)
    for members in groups(specs).values():
        group = [specs[i] for i in members]
        prep = prepare_group(group, group[0].params)
        for j, r in zip(prep.order, execute(prep)):
            rows[members[j]] = r
    return rows  # type: ignore[return-value]
