"""CPU reference path: the MuJoCo C plant + OSQP, one episode at a time.

The tick (:mod:`mcengine.rollout.tick`: status rules, sensor, controller, metrics
signals) is the shared jax.numpy code, compiled once per controller structure; only the
plant stepper (:class:`mcengine.plant.model.CPlant`) and the QP solver (OSQP) are this
path's own.
"""

from __future__ import annotations

from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from mcengine import metrics
from mcengine.control import registry
from mcengine.params import Params
from mcengine.plant.model import CPlant
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.rollout import tick
from mcengine.rollout.precision import float64


class _Tick:
    """The two jit-compiled halves of a tick for one controller structure.

    Host-side jit dispatch costs about a microsecond per pytree leaf, and the
    controller/sensor state has tens of leaves, so the constants and the tick state
    cross the jit boundary as two flat vectors (``ravel_pytree``) and are unflattened
    inside the compiled function: same equations, a fraction of the dispatch.
    """

    def __init__(self, S: tick.Structure, consts, state):
        _, unravel_c = ravel_pytree(consts)
        _, unravel_s = ravel_pytree(state)

        def pre(cflat, sflat, k, p, v, s, sdot, bad):
            cc, ec = unravel_c(cflat)
            ts, qp, u_direct, _ = tick.pre(S, cc, ec, unravel_s(sflat), tick.Reading(p, v, s, sdot, bad), k)
            return ravel_pytree(ts)[0], ts.status, qp, u_direct

        def post(cflat, sflat, u_direct, x, usable, k):
            cc, ec = unravel_c(cflat)
            ts, u_cmd, servo, aux = tick.post(S, cc, ec, unravel_s(sflat), u_direct, x, usable, k)
            return ravel_pytree(ts)[0], ts.status, u_cmd, servo, aux

        self.pre, self.post = jax.jit(pre), jax.jit(post)
        self.unravel_state = unravel_s


@lru_cache(maxsize=32)
def _compiled_tick(S: tick.Structure, layout: tick.Keyed) -> _Tick:
    return _Tick(S, *layout.value)


@float64
def run_episode(params: Params, controller: str, seed: int, record: bool = False,
                on_qp=None) -> dict:
    """One closed-loop episode; returns the result row (and ``row["trace"]`` if ``record``).

    ``on_qp(k, qp_vectors, x)``, if given, sees every QP and its OSQP answer
    (used to record real QPs for the solver-equivalence tests).
    """
    if params.dtype != "float64":
        raise ValueError(f"dtype: the cpu reference path is float64 only, got {params.dtype!r}")
    spec = registry.get(controller, params.plant.dof)
    S = tick.make_structure(params, spec)
    cc = spec.family.consts(params, S.static, spec.switches)
    ec, ts, tip0, s0, sdot0 = tick.initial(S, params, cc, seed)
    plant = CPlant(params.plant)
    plant.reset(np.asarray(tip0), np.asarray(s0), np.asarray(sdot0))
    dof, Ts, T = S.dof, S.Ts, tick.n_steps(params)
    step = _compiled_tick(S, tick.Keyed(((cc, ec), ts), tick.layout_key((cc, ec), ts)))
    cflat, sflat = ravel_pytree((cc, ec))[0], ravel_pytree(ts)[0]
    solver = OSQPSolver(S.qp.P, S.qp.A, params.controller.osqp_eps) if S.qp is not None else None
    # Raw per-tick record: plant state at t_k, the tip's constraint force of the step
    # taken from it, the command and the controller's diagnostics; signals and metrics
    # come from the shared functions after the loop.
    raw = {k: np.full((T, dof), np.nan) for k in ("p", "v", "s", "sdot", "qfrc", "u", "d_hat")}
    slack, f_hat = np.zeros(T), np.full(T, np.nan)
    fallback = np.zeros(T, dtype=bool)
    solve_times = []
    status = tick.STATUS_OK
    steps_done = 0
    for k in range(T):
        p, v, s, sdot, bad = plant.read()
        sflat, status, qp, u_direct = step.pre(cflat, sflat, k, p, v, s, sdot, bad)
        if int(status) != tick.STATUS_OK:
            break
        x, usable = None, True
        if solver is not None:
            sol, usable = solver.solve(qp.q, qp.l, qp.u)
            solve_times.append(solver.solve_time)
            x = sol.x
            if on_qp is not None:
                on_qp(k, qp, x if usable else None)
        sflat, status, u_cmd, servo, aux = step.post(cflat, sflat, u_direct, x, usable, k)
        if int(status) != tick.STATUS_OK:
            break
        u_cmd = np.asarray(u_cmd)
        plant.step(u_cmd, np.asarray(servo))
        raw["p"][k], raw["v"][k], raw["s"][k], raw["sdot"][k] = p, v, s, sdot
        raw["qfrc"][k], raw["u"][k], raw["d_hat"][k] = plant.tip_force(), u_cmd, np.asarray(aux.d_hat)
        slack[k], fallback[k], f_hat[k] = float(aux.slack), bool(aux.fallback), float(aux.f_hat)
        steps_done = k + 1

    final = step.unravel_state(sflat)
    status = int(final.status)
    row = {"status": tick.STATUS_NAMES[status], "t_fail_s": float(final.t_fail)}
    hover = params.task.hover_only
    times = np.arange(T) * Ts
    if status == tick.STATUS_OK:
        sig = _signals(S.task, jnp.asarray(times), *(jnp.asarray(raw[k]) for k in
                       ("p", "v", "s", "sdot", "qfrc")), jnp.asarray(slack), jnp.asarray(fallback))
        row.update(metrics.finalize(metrics.from_traces(ec.win, ec.v_budget, sig), dof, Ts, hover))
    else:
        row.update({k: float("nan") for k in metrics.metric_columns(dof, hover)})
    st = np.asarray(solve_times) * 1e6
    row.update({
        "solve_mean_us": float(st.mean()) if st.size else float("nan"),
        "solve_p95_us": float(np.percentile(st, 95)) if st.size else float("nan"),
        "solve_max_us": float(st.max()) if st.size else float("nan"),
        "admm_fraction": float("nan"),  # batched path only
        "steps": steps_done,
    })
    if record:
        raw.update(slack=slack, fallback=fallback, f_hat=f_hat)
        row["trace"] = {k: v[:steps_done] for k, v in raw.items()}
    return row


@partial(jax.jit, static_argnums=0)
def _signals(task, t, p, v, s, sdot, qfrc, slack, fallback):
    return jax.vmap(lambda *a: tick.signals(task, *a))(t, p, v, s, sdot, qfrc, slack, fallback)
