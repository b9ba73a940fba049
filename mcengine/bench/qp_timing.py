"""``mcengine bench --workload timing``: QP solve time per QP (the paper's §IX).

Two measurements, both solve-only on QPs recorded from real closed-loop episodes
(``rollout.cpu.run_episode(..., on_qp=...)``: every tick's ``q, l, u``):

* **CPU reference (OSQP).** For each QP family (1-DOF ``preview_mpc``, 3-DOF
  ``coupled_hard``) the recorded sequence is re-solved in order, warm-started the way
  the episode solved it (one fresh :class:`~mcengine.qp.osqp_ref.OSQPSolver` per
  repetition, so each repetition starts cold at tick 0 like the episode did), ``reps``
  times. Per QP: OSQP's own ``info.solve_time`` and the wall time of the whole
  ``OSQPSolver.solve`` call (vector update + solve + Python wrapper). Mean, p95 and max
  over all (QP, repetition) samples, beside the paper's numbers. The first
  repetition's answers are checked against the recorded ones (``max_dx``).
* **Batched ADMM (JAX).** The batched path's solver (``qp.solvers.solve``: ADMM on
  every lane, mode ``admm``, and the default exact unconstrained shortcut with ADMM
  only where that is infeasible, mode ``shortcut``; column ``ADMM`` = the fraction of
  lane-solves that ran the ADMM) over a batch and scanned
  over the recorded sequence (warm start carried, as in the rollout), jitted, timed
  after compile; amortised cost = wall / (batch x QPs), QPs = min(qps, max(3, 40 000 /
  batch)), the median of ``admm_reps`` runs (and the fastest). Each batch member solves the
  recorded QP with its linear cost scaled by a fixed factor in [0.999, 1.001], so the
  lanes carry distinct data (the fixed-iteration ADMM does the same work regardless).
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.params import Params

# Paper §IX / App. "Real-Time Budget": mean / p95 / max, µs.
PAPER_US = {"1dof": (45.8, 51.7, 201.0), "3dof": (209.4, 368.5, 1626.5)}
QPS = {"1dof": ("preview_mpc", 1), "3dof": ("coupled_hard", 3)}
ADMM_SOLVES = 40_000  # batch x QPs of one timed ADMM run, about (big batches scan fewer QPs)


def machine_info() -> dict:
    """CPU model, cores, load average at the time of the call (and JAX's device)."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = jax.devices()[0]
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {
        "cpu_model": model,
        "cpu_count": os.cpu_count(),
        "loadavg_1_5_15": [round(x, 2) for x in load],
        "machine": platform.machine(),
        "python": platform.python_version(),
        "jax_backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "jax": jax.__version__,
    }


def record_qps(which: str, duration_s: float, seed: int = 0) -> dict:
    """Every QP of one nominal episode: ``{"P", "A", "q", "l", "u", "x", "params", ...}``."""
    from mcengine.control import registry
    from mcengine.rollout import tick
    from mcengine.rollout.cpu import run_episode

    controller, dof = QPS[which]
    params = Params.model_validate({"duration_s": duration_s, "plant": {"dof": dof}})
    seq = {"q": [], "l": [], "u": [], "x": []}

    def on_qp(k, qp, x):
        for name in ("q", "l", "u"):
            seq[name].append(np.array(getattr(qp, name), dtype=float))
        seq["x"].append(None if x is None else np.array(x, dtype=float))

    row = run_episode(params, controller, seed, on_qp=on_qp)
    S = tick.make_structure(params, registry.get(controller, dof))
    out = {k: np.stack(seq[k]) for k in ("q", "l", "u")}
    out.update(
        P=np.asarray(S.qp.P),
        A=np.asarray(S.qp.A),
        x=seq["x"],
        params=params,
        controller=controller,
        status=row["status"],
        eps=params.controller.osqp_eps,
    )
    return out


def _stats(us: np.ndarray) -> dict:
    return {
        "mean_us": float(us.mean()),
        "p95_us": float(np.percentile(us, 95)),
        "max_us": float(us.max()),
        "median_us": float(np.median(us)),
        "samples": int(us.size),
    }


def time_osqp(rec: dict, reps: int) -> dict:
    """Re-solve the recorded sequence ``reps`` times in order (warm-started), timing each QP."""
    from mcengine.qp.osqp_ref import OSQPSolver

    q, l, u = rec["q"], rec["l"], rec["u"]
    n_qp = q.shape[0]
    osqp_us = np.empty((reps, n_qp))
    wall_us = np.empty((reps, n_qp))
    iters = np.empty((reps, n_qp), dtype=int)
    max_dx = 0.0
    for r in range(reps):
        solver = OSQPSolver(rec["P"], rec["A"], rec["eps"])
        for k in range(n_qp):
            t0 = time.perf_counter()
            sol, usable = solver.solve(q[k], l[k], u[k])
            wall_us[r, k] = (time.perf_counter() - t0) * 1e6
            osqp_us[r, k] = solver.solve_time * 1e6
            iters[r, k] = sol.iters
            if r == 0 and rec["x"][k] is not None and usable:
                max_dx = max(max_dx, float(np.max(np.abs(sol.x - rec["x"][k]))))
    return {
        "n_qp": n_qp,
        "reps": reps,
        "n_var": int(rec["P"].shape[0]),
        "n_con": int(rec["A"].shape[0]),
        "osqp_solve_time": _stats(osqp_us.ravel()),
        "wall": _stats(wall_us.ravel()),
        "iters_mean": float(iters.mean()),
        "iters_max": int(iters.max()),
        "max_abs_dx_vs_recorded": max_dx,
    }


class _QP(NamedTuple):
    q: Any
    l: Any
    u: Any


def _admm_fn(factors, settings):
    from mcengine.qp import solvers

    def run(q_seq, l_seq, u_seq, scale, warm):
        active = jnp.ones(scale.shape[0], bool)

        def body(w, qlu):
            q, l, u = qlu
            b = scale.shape[0]
            qp = _QP(q[None, :] * scale, jnp.broadcast_to(l, (b,) + l.shape), jnp.broadcast_to(u, (b,) + u.shape))
            x, w, usable, used_admm = solvers.solve(settings, factors, qp, w, active)
            return w, (jnp.sum(usable), jnp.sum(used_admm), x[0, 0])

        w, (n_usable, n_admm, x0) = jax.lax.scan(body, warm, (q_seq, l_seq, u_seq))
        return w, n_usable, n_admm, x0

    return jax.jit(run)


def time_admm(rec: dict, batch: int, n_qp: int, reps: int, dtype: str = "float64", shortcut: bool = False) -> dict:
    """Amortised batched ADMM cost per QP: ``batch`` lanes x ``n_qp`` recorded QPs, through
    the batched path's own solver (:func:`mcengine.qp.solvers.solve`): every lane ADMM
    (``shortcut=False``) or the default exact unconstrained shortcut + ADMM for the rest."""
    from mcengine.qp import solvers
    from mcengine.rollout import batched
    from mcengine.rollout.precision import cast_args, float64

    c = rec["params"].controller
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    capacity = batched.admm_capacity(c.admm_buffer, batch) if shortcut else None
    settings = solvers.Settings("admm", c.admm_iters, c.admm_fail_res, shortcut, capacity)

    @float64
    def build():
        return solvers.setup(rec["P"], rec["A"], "admm", c.admm_rho)

    factors = cast_args(build(), dtype)
    with jax.enable_x64(dtype == "float64"):
        fn = _admm_fn(factors, settings)
        k = min(n_qp, rec["q"].shape[0])
        q, l, u = (jnp.asarray(rec[x][:k], dt) for x in ("q", "l", "u"))
        scale = jnp.asarray(1.0 + 1e-3 * np.linspace(-1.0, 1.0, batch), dt)[:, None]
        n, m = rec["P"].shape[0], rec["A"].shape[0]
        warm = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), solvers.initial_state(settings, n, m))
        t0 = time.perf_counter()
        compiled = fn.lower(q, l, u, scale, warm).compile()
        compile_s = time.perf_counter() - t0
        runs = []
        for _ in range(reps):
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(q, l, u, scale, warm))
            runs.append(time.perf_counter() - t0)
        usable = float(np.asarray(out[1]).sum()) / (batch * k)
        admm_frac = float(np.asarray(out[2]).sum()) / (batch * k)
    best, med = min(runs), float(np.median(runs))
    return {
        "batch": batch,
        "n_qp": k,
        "reps": reps,
        "dtype": dtype,
        "iters": c.admm_iters,
        "mode": "shortcut" if shortcut else "admm",
        "admm_fraction": admm_frac,
        "compile_s": compile_s,
        "run_s_median": med,
        "run_s_min": best,
        "per_qp_us_median": med / (batch * k) * 1e6,
        "per_qp_us_min": best / (batch * k) * 1e6,
        "per_tick_batch_us_median": med / k * 1e6,
        "usable_fraction": usable,
    }


def run(
    duration_s: float = 8.0,
    reps: int = 20,
    batches=(1, 120, 10_000),
    admm_qps: int = 200,
    admm_reps: int = 3,
    which=("1dof", "3dof"),
    dtype: str = "float64",
    shortcut_modes=(False, True),
) -> dict:
    out = {"workload": "timing", "duration_s": duration_s, "machine": machine_info(), "osqp": {}, "admm": {}}
    for w in which:
        rec = record_qps(w, duration_s)
        o = time_osqp(rec, reps)
        o.update(
            controller=rec["controller"],
            episode_status=rec["status"],
            paper_mean_p95_max_us=PAPER_US[w],
            eps=rec["eps"],
        )
        out["osqp"][w] = o
        # QPs per ADMM run: at most admm_qps, fewer for big batches (>= 3; a run solves
        # batch x QPs problems either way)
        out["admm"][w] = [
            time_admm(rec, b, max(3, min(admm_qps, ADMM_SOLVES // b)), admm_reps, dtype, sc)
            for sc in shortcut_modes
            for b in batches
        ]
    out["machine"]["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    return out


def format_table(out: dict) -> str:
    m = out["machine"]
    lines = [
        f"mcengine bench --workload timing: QPs recorded from one {out['duration_s']:g} s nominal episode each",
        f"machine: {m['cpu_model']}, {m['cpu_count']} cores, load avg {m['loadavg_1_5_15']} -> "
        f"{m.get('loadavg_after')}; jax {m['jax']} on {m['jax_backend']}:{m['device_kind']}",
        "CPU reference, OSQP re-solving the recorded sequence in order, warm-started (µs per QP):",
        f"{'QP':6s} {'ctrl':13s} {'n x m':>8s} {'QPs x reps':>11s} {'clock':12s} {'mean':>8s} "
        f"{'p95':>8s} {'max':>9s} {'median':>8s}   {'paper mean / p95 / max':>24s} {'iters':>6s}",
    ]
    for w, o in out["osqp"].items():
        pm = " / ".join(f"{x:g}" for x in o["paper_mean_p95_max_us"])
        for label, key in (("osqp info", "osqp_solve_time"), ("wall (call)", "wall")):
            s = o[key]
            lines.append(
                f"{w:6s} {o['controller']:13s} {o['n_var']:>3d} x {o['n_con']:<3d} "
                f"{o['n_qp']:>5d} x {o['reps']:<4d} {label:12s} {s['mean_us']:8.1f} {s['p95_us']:8.1f} "
                f"{s['max_us']:9.1f} {s['median_us']:8.1f}   {pm if key == 'wall' else '':>24s} "
                f"{format(o['iters_mean'], '.1f') if key == 'wall' else '':>6}"
            )
        lines.append(f"{'':6s} re-solve vs recorded answer: max |dx| = {o['max_abs_dx_vs_recorded']:.2e}")
    lines.append(
        "Batched path solver (jit(scan(qp.solvers.solve)) over the batch, after compile), amortised per QP; "
        "ADMM = fraction of lane-solves that ran the ADMM:"
    )
    lines.append(
        f"{'QP':6s} {'mode':9s} {'batch':>7s} {'QPs':>5s} {'iters':>5s} {'dtype':8s} {'compile s':>9s} "
        f"{'per QP µs (med)':>16s} {'(min)':>9s} {'per tick µs':>12s} {'usable':>7s} {'ADMM':>6s}"
    )
    for w, rows in out["admm"].items():
        for r in rows:
            lines.append(
                f"{w:6s} {r['mode']:9s} {r['batch']:7d} {r['n_qp']:5d} {r['iters']:5d} {r['dtype']:8s} "
                f"{r['compile_s']:9.1f} {r['per_qp_us_median']:16.3f} {r['per_qp_us_min']:9.3f} "
                f"{r['per_tick_batch_us_median']:12.1f} {r['usable_fraction']:7.3f} {r['admm_fraction']:6.2f}"
            )
    return "\n".join(lines)
