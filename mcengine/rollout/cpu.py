"""CPU reference path: MuJoCo C plant + OSQP, one episode at a time.

The controller, sensor and metrics are the shared jax.numpy functions (compiled
once per controller structure); only the plant stepper (``mujoco.mj_step``) and
the QP solver (OSQP) are specific to this path.
"""

from __future__ import annotations

from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jax.flatten_util import ravel_pytree

from mcengine import metrics
from mcengine.control import controller as ctl
from mcengine.control import registry
from mcengine.params import Params
from mcengine.plant.model import compile_model
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.qp.types import is_usable
from mcengine.rollout import common
from mcengine.scenario import surface as surf


class _Tick:
    """The two jit-compiled halves of a tick for one controller structure.

    Host-side jit dispatch costs about a microsecond per pytree leaf, and the
    controller/sensor state has ~60 leaves, so the constants and the state cross
    the jit boundary as two flat vectors (``ravel_pytree``) and are unflattened
    inside the compiled function: same equations, a fraction of the dispatch.
    """

    def __init__(self, st: ctl.Structure, consts, state):
        _, unravel_c = ravel_pytree(consts)
        _, unravel_s = ravel_pytree(state)

        def pre(cflat, sflat, k, p, v, s, zs, zp):
            cc, ec = unravel_c(cflat)
            cs, ss = unravel_s(sflat)
            cs, ss, qp, u_direct = common.tick_pre(st, cc, ec, cs, ss, k, p, v, s, zs, zp)
            return ravel_pytree((cs, ss))[0], qp, u_direct

        def post(cflat, sflat, u_direct, x, ok):
            cc, _ = unravel_c(cflat)
            cs, ss = unravel_s(sflat)
            cs, u_cmd, aux = ctl.control_post(st, cc, cs, u_direct, x, ok)
            return ravel_pytree((cs, ss))[0], u_cmd, aux

        self.pre, self.post = jax.jit(pre), jax.jit(post)
        self.unravel_state = unravel_s


@lru_cache(maxsize=32)
def _compiled_tick(st: ctl.Structure, layout: common.Keyed) -> "_Tick":
    return _Tick(st, *layout.value)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _episode_streams(ec: common.EpisodeConsts, dof: int, T: int, Ts: float):
    """Servo targets and noise draws of every tick, from the shared per-tick functions."""
    ks = jnp.arange(T)
    d_target = jax.vmap(lambda k: surf.surface(ec.surface, k * Ts, dof))(ks)
    z_s, z_p = jax.vmap(lambda k: common.draws(ec, k, dof))(ks)
    return d_target, z_s, z_p


def run_episode(params: Params, controller: str, seed: int, record: bool = False,
                on_qp=None) -> dict:
    """One closed-loop episode; returns the result row (and traces if ``record``).

    ``on_qp(k, qp_vectors, x)``, if given, sees every QP and its OSQP answer
    (used to record real QPs for the solver-equivalence tests).
    """
    if params.dtype != "float64":
        raise ValueError(f"dtype: the cpu reference path is float64 only, got {params.dtype!r}")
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
    d_target, z_s, z_p = (np.asarray(a) for a in _episode_streams(ec, dof, T, Ts))
    solver = None
    if spec.uses_qp:
        P, A = structure.qp_matrices
        solver = OSQPSolver(P, A, params.controller.osqp_eps)
    tick = _compiled_tick(structure, common.Keyed(((cc, ec), (cs, ss)), common.layout_key((cc, ec), (cs, ss))))
    cflat = ravel_pytree((cc, ec))[0]
    sflat = ravel_pytree((cs, ss))[0]
    # Raw per-tick record: plant state at t_k, the tip's constraint force of the step
    # taken from it, and the controller's diagnostics; signals and metrics come from
    # the shared functions after the loop.
    raw = {k: np.full((T, dof), np.nan) for k in ("p", "v", "s", "sdot", "qfrc", "u")}
    slack = np.zeros(T)
    fallback = np.zeros(T, dtype=bool)
    y_trace = np.full((T, dof), np.nan) if record else None
    solve_times = []
    status, t_fail = common.STATUS_OK, float("nan")
    steps_done = 0
    badqacc = mujoco.mjtWarning.mjWARN_BADQACC
    for k in range(T):
        p = data.qpos[tq].copy()
        v = data.qvel[tv].copy()
        s = data.qpos[sq].copy()
        sdot = data.qvel[sv].copy()
        # MuJoCo C resets a state whose acceleration blew up (MJX would go non-finite):
        # either way the episode has diverged.
        if common.bad_state(np, p, v, s, sdot) or data.warning[badqacc].number > 0:
            status, t_fail = common.STATUS_DIVERGED, k * Ts
            break
        sflat, qp, u_direct = tick.pre(cflat, sflat, k, p, v, s, z_s[k], z_p[k])
        x, ok = None, True
        if solver is not None:
            x, qst, t_solve, _ = solver.solve(qp.q, qp.l, qp.u)
            solve_times.append(t_solve)
            if on_qp is not None:
                on_qp(k, qp, x)
            ok = bool(is_usable(qst))
            if not ok and not structure.fallback:
                status, t_fail = common.STATUS_QP_INFEASIBLE, k * Ts
                break
            x = np.zeros(solver.n) if x is None or not ok else x
        sflat, u_cmd, aux = tick.post(cflat, sflat, u_direct, x, ok)
        u_cmd = np.asarray(u_cmd)
        data.ctrl[list(idx.tip_ctrl)] = u_cmd
        data.ctrl[list(idx.servo_ctrl)] = d_target[k]
        mujoco.mj_step(model, data)
        raw["p"][k], raw["v"][k], raw["s"][k], raw["sdot"][k] = p, v, s, sdot
        raw["qfrc"][k] = data.qfrc_constraint[tv]
        raw["u"][k] = u_cmd
        slack[k], fallback[k] = float(aux.slack), bool(aux.fallback)
        if record:
            y_trace[k] = np.asarray(tick.unravel_state(sflat)[1].y_hold)
        steps_done = k + 1

    row = {"status": common.STATUS_NAMES[status], "t_fail_s": t_fail}
    if status == common.STATUS_OK:
        sig = _signals(structure.task, jnp.asarray(times), *(jnp.asarray(raw[k]) for k in
                       ("p", "v", "s", "sdot", "qfrc")), jnp.asarray(slack), jnp.asarray(fallback))
        acc = metrics.from_traces(ec.win, ec.v_budget, sig)
        row.update(metrics.finalize(acc, dof, Ts))
    else:
        row.update({k: float("nan") for k in metrics.metric_columns(dof)})
    st = np.asarray(solve_times) * 1e6
    row.update({
        "solve_mean_us": float(st.mean()) if st.size else float("nan"),
        "solve_p95_us": float(np.percentile(st, 95)) if st.size else float("nan"),
        "solve_max_us": float(st.max()) if st.size else float("nan"),
        "steps": steps_done,
    })
    if record:
        sig = _signals(structure.task, jnp.asarray(times), *(jnp.asarray(raw[k]) for k in
                       ("p", "v", "s", "sdot", "qfrc")), jnp.asarray(slack), jnp.asarray(fallback))
        row["trace"] = {"t": times, **{k: np.asarray(getattr(sig, k)) for k in ("e", "edot", "force", "shear")},
                        "p": raw["p"], "s": raw["s"], "u": raw["u"], "y": y_trace}
    return row


@partial(jax.jit, static_argnums=0)
def _signals(task, t, p, v, s, sdot, qfrc, slack, fallback):
    return jax.vmap(lambda *a: common.signals(task, *a))(t, p, v, s, sdot, qfrc, slack, fallback)
