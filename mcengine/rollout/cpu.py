"""CPU reference path: MuJoCo C plant + OSQP, one episode at a time.

The controller, sensor and metrics are the shared jax.numpy functions (compiled
once per controller structure); only the plant stepper (``mujoco.mj_step``) and
the QP solver (OSQP) are specific to this path.
"""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mcengine import metrics
from mcengine.control import registry
from mcengine.params import Params
from mcengine.plant.model import compile_model
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.qp.types import QPStatus
from mcengine.rollout import common
from mcengine.scenario import surface as surf
from mcengine.scenario.task import reference


@lru_cache(maxsize=32)
def _compiled_tick(key):
    """jit-compiled pre/post halves of a tick for one controller structure."""
    from mcengine.control import controller as ctl

    structure = key.structure
    pre = jax.jit(lambda cc, ec, cs, ss, k, p, v, s: common.tick_pre(structure, cc, ec, cs, ss, k, p, v, s))
    post = jax.jit(lambda cs, u_direct, x: ctl.control_post(structure, cs, u_direct, x))
    return pre, post


def run_episode(params: Params, controller: str, seed: int, record: bool = False,
                on_qp=None) -> dict:
    """One closed-loop episode; returns the result row (and traces if ``record``).

    ``on_qp(k, qp_vectors, x)``, if given, sees every QP and its OSQP answer
    (used to record real QPs for the solver-equivalence tests).
    """
    spec = registry.get(controller)
    structure, cc, ec, cs, ss, tip0, s0 = common.start(params, spec, seed)
    model, idx = compile_model(params.plant)
    data = mujoco.MjData(model)
    dof = structure.dof
    tq, tv, sq, sv = (list(x) for x in (idx.tip_q, idx.tip_v, idx.tissue_q, idx.tissue_v))
    data.qpos[tq] = tip0
    data.qpos[sq] = s0
    T = common.n_steps(params)
    Ts = params.plant.timestep_s
    times = np.arange(T) * Ts
    # Prescribed servo targets for the whole episode, from the shared waveform.
    d_target = np.asarray(jax.vmap(lambda t: surf.surface(ec.surface, t, dof))(jnp.asarray(times)))
    solver = OSQPSolver(structure.mats.H, structure.mats.A, params.controller.osqp_eps) if spec.uses_qp else None
    pre, post = _compiled_tick(_cache_key(structure))

    e = np.full(T, np.nan)
    edot = np.full(T, np.nan)
    force = np.full(T, np.nan)
    trace = {k: np.full(T, np.nan) for k in ("p", "s", "u", "y")} if record else None
    solve_times = []
    status, t_fail = common.STATUS_OK, float("nan")
    x_prev = np.zeros(structure.N) if spec.uses_qp else None
    r_ref, rdot_ref = (np.asarray(a) for a in reference(structure.task, jnp.asarray(times)))
    steps_done = 0
    for k in range(T):
        p = data.qpos[tq].copy()
        v = data.qvel[tv].copy()
        s = data.qpos[sq].copy()
        sdot = data.qvel[sv].copy()
        gap = p[0] - s[0]
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))) or abs(gap) > common.DIVERGED_GAP_M:
            status, t_fail = common.STATUS_DIVERGED, k * Ts
            break
        cs, ss, qp, u_direct = pre(cc, ec, cs, ss, k, p, v, s)
        if solver is not None:
            x, qst, t_solve, _ = solver.solve(qp.q, qp.l, qp.u)
            solve_times.append(t_solve)
            if on_qp is not None:
                on_qp(k, qp, x)
            if qst in (QPStatus.PRIMAL_INFEASIBLE, QPStatus.NON_FINITE):
                status, t_fail = common.STATUS_QP_INFEASIBLE, k * Ts
                break
            x_prev = x
            cs, u_cmd = post(cs, None, jnp.asarray(x_prev))
        else:
            cs, u_cmd = post(cs, u_direct, None)
        data.ctrl[list(idx.tip_ctrl)] = np.asarray(u_cmd)
        data.ctrl[list(idx.servo_ctrl)] = d_target[k]
        mujoco.mj_step(model, data)
        # Metrics of tick k: state at t_k, contact force computed from that state.
        e[k] = r_ref[k] - gap
        edot[k] = rdot_ref[k] - (v[0] - sdot[0])
        force[k] = data.qfrc_constraint[idx.tip_v[0]]
        if record:
            trace["p"][k], trace["s"][k], trace["u"][k] = p[0], s[0], float(u_cmd[0])
            trace["y"][k] = float(ss.y_hold[0])
        steps_done = k + 1

    row = {"status": common.STATUS_NAMES[status], "t_fail_s": t_fail}
    if status == common.STATUS_OK:
        acc = metrics.from_traces(jnp.asarray(metrics.windows(params.task)), jnp.asarray(times),
                                  jnp.asarray(e), jnp.asarray(edot), jnp.asarray(force))
        row.update(metrics.finalize(acc))
    else:
        row.update({k: float("nan") for k in metric_columns(dof)})
    st = np.asarray(solve_times) * 1e6
    row.update({
        "fallback_rate": 0.0,
        "solve_mean_us": float(st.mean()) if st.size else float("nan"),
        "solve_p95_us": float(np.percentile(st, 95)) if st.size else float("nan"),
        "solve_max_us": float(st.max()) if st.size else float("nan"),
        "steps": steps_done,
    })
    if record:
        row["trace"] = {"t": times, "e": e, "edot": edot, "force": force, "r_ref": r_ref, **trace}
    return row


def metric_columns(dof: int) -> list[str]:
    return ["rms_e_free_um", "peak_edot_free_mm_s", "rms_e_contact_um", "peak_edot_contact_mm_s",
            "peak_force_contact_mN", "force_ripple_contact_mN"]


class _Key:
    """Hashable wrapper: one compiled tick per distinct controller structure."""

    def __init__(self, structure):
        self.structure = structure
        m = structure.mats
        self._h = (structure.spec.structure, structure.dof, structure.N, structure.Ts, structure.m_nom,
                   structure.task, None if m is None else (m.q_p, m.q_v, float(m.H[0, 0])))

    def __hash__(self):
        return hash(self._h)

    def __eq__(self, other):
        return isinstance(other, _Key) and self._h == other._h


def _cache_key(structure):
    return _Key(structure)
