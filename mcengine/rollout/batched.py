"""Batched path: MJX plant + the shared controllers + JAX QP solvers in one jit(scan(vmap)).

Episodes are grouped by *structure* (controller and the constant QP matrices).
Within a group every episode may have its own plant (a MuJoCo model compiled per
distinct plant point, so that mass-derived constants such as ``body_invweight0``
and the calibrated contact are right; only the fields that differ are batched),
its own seed and its own non-structural parameters (noise, latency, detune, …).
Time is the step index times ``Ts``; nothing accumulates a float time.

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
from mcengine.qp.types import QPStatus
from mcengine.rollout import common
from mcengine.scenario import sensor as sens
from mcengine.scenario import surface as surf
from mcengine.scenario.task import reference

MJX_ITERATIONS = 1
MJX_LS_ITERATIONS = 4


@lru_cache(maxsize=64)
def mjx_model(plant) -> tuple[Any, Any]:
    """(mjx.Model, Indices) of a plant point; same MJCF as the CPU path."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(plant))
    # Under vmap the constraint-solver loops run to the batch maximum; one Newton
    # iteration is exact for this single-contact quadratic problem (tested).
    m.opt.iterations = MJX_ITERATIONS
    m.opt.ls_iterations = MJX_LS_ITERATIONS
    return mjx.put_model(m), indices(m, plant.dof)


def stack_models(models):
    """Stack mjx models leaf by leaf; returns (model, in_axes) batching only what differs."""
    leaves0, treedef = jax.tree.flatten(models[0])
    all_leaves = [jax.tree.flatten(m)[0] for m in models]
    out, axes = [], []
    for i, leaf in enumerate(leaves0):
        vals = [lv[i] for lv in all_leaves]
        same = all(np.array_equal(np.asarray(v), np.asarray(leaf)) for v in vals[1:])
        if same:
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
    return params.controller.solver or "admm"


def structure_key(params: Params, controller: str):
    """Episodes with equal keys share one compiled rollout."""
    spec = registry.get(controller)
    c = params.controller
    return (ctl.structure_key(params, spec), params.duration_s, _solver_kind(params, spec),
            c.admm_iters, c.admm_rho, c.admm_fail_res)


class Static(NamedTuple):
    """What one compiled rollout closes over (hashable: the jit cache key)."""

    structure: ctl.Structure
    solver: str
    iters: int
    fail_res: float
    idx: Any
    n_steps: int


def _tick(S: Static, model, ec, cc, factors, P_inv, win, v_budget, c: Carry, k):
    st, idx = S.structure, S.idx
    data = c.data
    tq, tv, sq, sv = (jnp.array(x) for x in (idx.tip_q, idx.tip_v, idx.tissue_q, idx.tissue_v))
    p, v = data.qpos[tq], data.qvel[tv]
    s, sdot = data.qpos[sq], data.qvel[sv]
    gap = p[0] - s[0]
    finite = jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(v))
    alive = c.status == common.STATUS_OK
    diverged = alive & (~finite | (jnp.abs(gap) > common.DIVERGED_GAP_M))
    status = jnp.where(diverged, common.STATUS_DIVERGED, c.status)
    t = k * st.Ts
    t_fail = jnp.where(diverged, t, c.t_fail)
    p = jnp.where(finite, p, 0.0)
    v = jnp.where(finite, v, 0.0)
    z_s, z_p = common.draws(ec, k, st.dof)
    cs, ss, qp, u_direct = common.tick_pre(st, cc, ec, c.cs, c.ss, k, p, v, s, z_s, z_p)
    qstate, x, ok = c.qp, None, jnp.asarray(True)
    if S.solver == "admm":
        sol, qstate = admm.admm_solve(factors, qp.q, qp.l, qp.u, c.qp, S.iters)
        # Infeasible: OSQP's certificate, or (fixed iterations may stop before the
        # certificate forms) a primal residual far above what feasible solves reach.
        ok = ((sol.status == QPStatus.SOLVED) | (sol.status == QPStatus.MAX_ITER)) \
            & (sol.prim_res <= S.fail_res)
        x = jnp.where(ok, sol.x, 0.0)
        qstate = jax.tree.map(lambda a: jnp.where(ok, a, 0.0), qstate)  # restart cold after a failure
    elif S.solver == "unconstrained":
        x = -(P_inv @ qp.q)
        ok = jnp.all(jnp.isfinite(x))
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
    r_ref, rdot_ref = reference(st.task, t)
    rel_v = v - sdot
    fc = data.qfrc_constraint
    sig = metrics.Signals(
        t=t, e=r_ref - gap, edot=rdot_ref - rel_v[0],
        e_lat=jnp.linalg.norm(p[1:] - s[1:]), shear=jnp.linalg.norm(rel_v[1:]),
        force=fc[idx.tip_v[0]],
        friction=jnp.linalg.norm(fc[jnp.array(idx.tip_v[1:], dtype=int)]),
        slack=aux.slack, fallback=aux.fallback,
    )
    acc = metrics.update(c.acc, win, v_budget, sig, live)
    return Carry(data, cs, ss, acc, qstate, status, t_fail), None


@lru_cache(maxsize=32)
def _compiled(S: Static, model_axes_holder):
    """The jit(scan(vmap)) of one structure; cached by structure and batch layout."""
    model_axes = model_axes_holder.value

    def episode_rollout(model, ec, cc, init: Carry, factors, P_inv, win, v_budget):
        def body(c, k):
            return _tick(S, model, ec, cc, factors, P_inv, win, v_budget, c, k)

        final, _ = jax.lax.scan(body, init, jnp.arange(S.n_steps))
        return final

    f = jax.vmap(episode_rollout, in_axes=(model_axes, 0, 0, 0, None, None, None, None))
    return jax.jit(f)


class _Hold:
    """Hashable-by-key holder for an unhashable static object passed to the cache."""

    def __init__(self, value, key):
        self.value, self._key = value, key

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, o):
        return isinstance(o, _Hold) and self._key == o._key


def _init_episode(params: Params, spec, seed: int, model, idx, structure, solver):
    _, cc, ec, cs, ss, tip0, s0 = common.start(params, spec, seed)
    data = mjx.make_data(model)
    data = data.replace(qpos=data.qpos.at[jnp.array(idx.tip_q)].set(tip0)
                        .at[jnp.array(idx.tissue_q)].set(s0))
    win = metrics.windows(params.task)
    acc = metrics.init(win.shape[0])
    qstate = None
    if solver == "admm":
        P, A = structure.qp_matrices
        qstate = admm.admm_init_state(P.shape[0], A.shape[0])
    carry = Carry(data, cs, ss, acc, qstate, jnp.asarray(common.STATUS_OK), jnp.asarray(jnp.nan))
    return ec, cc, carry


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


class Prepared(NamedTuple):
    """A group ready to run: the jitted batch function and its arguments."""

    fn: Any
    args: tuple
    specs: Sequence


def prepare_group(specs: Sequence, structure_params: Params) -> Prepared:
    """Build models, initial carries and solver factors for episodes sharing one structure."""
    spec0 = registry.get(specs[0].controller)
    structure = ctl.make_structure(structure_params, spec0)
    solver = _solver_kind(structure_params, spec0)
    key = structure_key(structure_params, specs[0].controller)
    models, idxs = zip(*(mjx_model(s.params.plant) for s in specs))
    idx = idxs[0]
    if len({s.params.plant for s in specs}) > 1:
        model, model_axes = stack_models(list(models))
    else:
        model, model_axes = models[0], None
    # Each episode's own controller (the ablation variants share a structure but
    # differ in their switches) and its own plant model.
    inits = [_init_episode(s.params, registry.get(s.controller), s.seed, models[i], idx, structure, solver)
             for i, s in enumerate(specs)]
    ec, cc, carry = (_stack(x) for x in zip(*inits))
    factors = P_inv = None
    c = structure_params.controller
    P, A = structure.qp_matrices if spec0.uses_qp else (None, None)
    if solver == "admm":
        factors = admm.admm_setup(P, A, admm.ADMMSettings(rho=c.admm_rho, iters=c.admm_iters))
    elif solver == "unconstrained":
        if structure.coupled is not None:
            raise ValueError("solver='unconstrained' ignores the shear rows; use admm for 3-DOF")
        P_inv = jnp.asarray(np.linalg.inv(P))
    win = jnp.asarray(metrics.windows(structure_params.task))
    static = Static(structure, solver, c.admm_iters, c.admm_fail_res, idx, common.n_steps(structure_params))
    fn = _compiled(static, _Hold(model_axes, (key, _axes_sig(model_axes))))
    args = (model, ec, cc, carry, factors, P_inv, win, jnp.asarray(c.v_shear_mm_s * 1e-3))
    return Prepared(fn, args, specs)


def execute(prep: Prepared) -> list[dict]:
    final = prep.fn(*prep.args)
    return _rows(final, prep.specs)


def run_group(specs: Sequence, structure_params: Params) -> list[dict]:
    """Run episodes that share one structure as one batched call."""
    return execute(prepare_group(specs, structure_params))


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
    spec0 = specs[0].params
    cols = metrics.finalize_batch(final.acc, spec0.plant.dof, spec0.plant.timestep_s)
    n_steps = common.n_steps(spec0)
    rows = []
    for i in range(len(specs)):
        ok = status[i] == common.STATUS_OK
        row = {"status": common.STATUS_NAMES[int(status[i])], "t_fail_s": float(t_fail[i])}
        row.update({k: float(v[i]) if ok else float("nan") for k, v in cols.items()})
        row.update({"solve_mean_us": float("nan"), "solve_p95_us": float("nan"),
                    "solve_max_us": float("nan"), "steps": n_steps})
        rows.append(row)
    return rows


def run_batch(specs: Sequence) -> list[dict]:
    """Backend ``jax``: group by structure, one batched call per group, rows in input order."""
    rows: list[dict | None] = [None] * len(specs)
    for members in groups(specs).values():
        group_specs = [specs[i] for i in members]
        for i, r in zip(members, run_group(group_specs, group_specs[0].params)):
            rows[i] = r
    return rows  # type: ignore[return-value]
