"""``mcengine bench``: throughput of the batched JAX path vs the CPU reference path.

Workloads: ``ablation`` (the paper's 2x2, 4 variants x seeds, 1-DOF), ``noise``
(3-DOF no_row / coupled_hard / coupled_soft x 5 noise levels x seeds) and
``lab_pd`` / ``lab_pd3`` (1-DOF / 3-DOF lab-frame PD, no QP: the profiling baselines);
each structure group's run time is reported too (``groups``); the full
8 s episode unless ``--duration`` says otherwise. Both paths run in the same
process on the same machine; compile time is measured separately (explicit
``lower().compile()``), and the CPU path's per-structure jit warm-up is excluded
the same way. Throughput = episodes / wall time of the run itself.

``sobol`` times a sampling design against a grid of the same size (preparation of a
100 000-row design, run cost per episode); see :mod:`mcengine.bench.sampling`.

``timing`` is another kind of workload: time per QP (OSQP on the CPU reference,
the batched ADMM amortised), solve-only on recorded QPs; see :mod:`mcengine.bench.qp_timing`.
"""

from __future__ import annotations

import json
import math
import time
import typing
from pathlib import Path

import jax
import numpy as np

from mcengine.bench.timing import device_info, time_group
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.rollout import compile_cache, tick

WORKLOADS = {
    "ablation": {"controllers": ("neither", "preview_only", "offset_free_only", "full"), "dof": 1, "noise_um": (5.0,)},
    "noise": {
        "controllers": ("no_row", "coupled_hard", "coupled_soft"),
        "dof": 3,
        "noise_um": (5.0, 7.5, 10.0, 12.5, 15.0),
    },
    # Profiling baseline: the same plant, sensor, observers and metrics with no QP.
    "lab_pd": {"controllers": ("lab_pd",), "dof": 1, "noise_um": (5.0,), "qp": False},
    "lab_pd3": {"controllers": ("lab_pd_3axis",), "dof": 3, "noise_um": (5.0, 7.5, 10.0, 12.5, 15.0), "qp": False},
}


def has_qp(workload: str) -> bool:
    return WORKLOADS[workload].get("qp", True)


def _admm_share(rows) -> float:
    """Mean ADMM share of ticks over the rows that have a QP (NaN: none has)."""
    fractions = [r["admm_fraction"] for r in rows if not math.isnan(r.get("admm_fraction", math.nan))]
    return float(np.mean(fractions)) if fractions else float("nan")


def workload_params(
    workload: str,
    duration_s: float,
    admm_iters: int | None,
    dtype: str = "float64",
    shortcut: bool = True,
    active_rounds: int | None = None,
    solver: str | None = None,
    admm_buffer: float | None = None,
) -> list[Params]:
    w = WORKLOADS[workload]
    ctrl = {"qp_shortcut": shortcut}
    if admm_buffer is not None:
        ctrl["admm_buffer"] = admm_buffer
    if solver is not None:
        ctrl["solver"] = solver
    if admm_iters is not None:
        ctrl["admm_iters"] = admm_iters
    if active_rounds is not None:
        ctrl["qp_active_set_rounds"] = active_rounds
    return [
        Params.model_validate(
            {
                "duration_s": duration_s,
                "controller": ctrl,
                "dtype": dtype,
                "plant": {"dof": w["dof"]},
                "sensor": {"noise_um": s},
            }
        )
        for s in w["noise_um"]
    ]


def _specs(workload: str, n_episodes: int, points: list[Params]) -> list[EpisodeSpec]:
    """controllers x points x seeds, about ``n_episodes`` in all (at least one seed)."""
    ctrls = WORKLOADS[workload]["controllers"]
    per = max(1, n_episodes // (len(ctrls) * len(points)))
    specs = []
    for c in ctrls:
        for p in points:
            for s in range(per):
                specs.append(EpisodeSpec(len(specs), c, s, p))
    return specs


def bench_jax(workload: str, n_episodes: int, points: list[Params]) -> dict:
    from mcengine.rollout import batched

    specs = _specs(workload, n_episodes, points)
    setup_s = compile_s = run_s = 0.0
    rows, groups = [], []
    for members in batched.groups(specs).values():
        t = time_group([specs[i] for i in members])
        setup_s, compile_s, run_s = setup_s + t.setup_s, compile_s + t.compile_s, run_s + t.run_s
        rows += t.rows
        groups.append(
            {
                "controller": specs[members[0]].controller,
                "episodes": len(members),
                "run_s": t.run_s,
                "admm_fraction": _admm_share(t.rows),
            }
        )
    steps = len(specs) * tick.n_steps(points[0])
    ok = sum(r["status"] == "ok" for r in rows)
    admm = _admm_share(rows)
    n_dev = jax.local_device_count()
    return {
        "backend": "jax",
        "episodes": len(specs),
        "setup_s": setup_s,
        "compile_s": compile_s,
        "run_s": run_s,
        "episodes_per_s": len(specs) / run_s,
        "steps_per_s": steps / run_s,
        "devices": n_dev,
        "steps_per_s_per_device": steps / run_s / n_dev,
        "admm_fraction": admm,
        "end_to_end_episodes_per_s": len(specs) / (setup_s + compile_s + run_s),
        "ok": ok,
        "groups": groups,
    }


def bench_cpu(workload: str, n_episodes: int, points: list[Params]) -> dict:
    """CPU reference on a sample of the workload (every controller and point, few seeds),
    run as a sweep runs it: episodes of one structure in lockstep (``rollout.cpu.WIDTH``).

    Also reports the time per tick spent in OSQP (its own solve time) and in
    ``mj_step``, so that the shared controller code's share (jit dispatch of the
    jax.numpy tick on the host) is visible, and the time per tick of one episode run
    alone (``tick_us_alone``: the compiled calls are not shared).
    """
    import mujoco

    from mcengine.plant.model import compile_model
    from mcengine.rollout.cpu import run_cpu, run_episode

    specs = _specs(workload, n_episodes, points)
    t0 = time.perf_counter()
    for c in WORKLOADS[workload]["controllers"]:  # warm-up: compile each structure's tick once
        run_episode(points[0], c, 10_000)
    compile_s = time.perf_counter() - t0  # includes one episode per controller
    t0 = time.perf_counter()
    rows = run_cpu([(s.params, s.controller, s.seed) for s in specs])
    run_s = time.perf_counter() - t0
    steps = len(specs) * tick.n_steps(points[0])
    t0 = time.perf_counter()
    alone = run_episode(specs[0].params, specs[0].controller, specs[0].seed)
    alone_us = (time.perf_counter() - t0) / tick.n_steps(points[0]) * 1e6
    model, _ = compile_model(points[0].plant)
    data = mujoco.MjData(model)
    t1 = time.perf_counter()
    for _ in range(5000):
        mujoco.mj_step(model, data)
    mj_us = (time.perf_counter() - t1) / 5000 * 1e6
    solve = float(np.nanmean([r["solve_mean_us"] for r in rows]))
    return {
        "backend": "cpu",
        "episodes": len(specs),
        "compile_s": compile_s,
        "run_s": run_s,
        "episodes_per_s": len(specs) / run_s,
        "steps_per_s": steps / run_s,
        "ok": sum(r["status"] == "ok" for r in rows),
        "osqp_solve_mean_us": solve,
        "mj_step_us": mj_us,
        "tick_us": run_s / steps * 1e6,
        "tick_us_alone": alone_us,
        "osqp_solve_mean_us_alone": float(alone["solve_mean_us"]),
        "setup_s": 0.0,
        "end_to_end_episodes_per_s": len(specs) / (compile_s + run_s),
    }


def run(
    sizes: list[int],
    cpu_episodes: int,
    duration_s: float,
    admm_iters: int | None = None,
    workload: str = "ablation",
    dtype: str = "float64",
    shortcut: bool = True,
    active_rounds: int | None = None,
    solver: str | None = None,
    admm_buffer: float | None = None,
) -> dict:
    """The CPU reference always runs in float64; ``dtype`` sets the JAX path's arithmetic;
    ``solver`` the JAX path's QP solver (default admm; ``unconstrained``: the closed form)."""
    points = workload_params(workload, duration_s, admm_iters, dtype, shortcut, active_rounds, solver, admm_buffer)
    if jax.default_backend() == "gpu":
        jax.config.update("jax_default_matmul_precision", "highest")
    w = WORKLOADS[workload]
    out = {
        "workload": f"{workload} ({', '.join(w['controllers'])} x noise {list(w['noise_um'])} um x seeds)",
        "duration_s": duration_s,
        "admm_iters": points[0].controller.admm_iters,
        "dtype": dtype,
        "qp_shortcut": shortcut,
        "qp_active_set_rounds": points[0].controller.qp_active_set_rounds,
        "admm_buffer": points[0].controller.admm_buffer,
        "solver": solver or "admm",
        # compile and set-up times are cold unless the user set JAX's persistent cache
        "compilation_cache": compile_cache.active(),
        "device": device_info(),
        "results": [],
    }
    if cpu_episodes > 0:
        out["results"].append(bench_cpu(workload, cpu_episodes, workload_params(workload, duration_s, admm_iters)))
    for n in sizes:
        out["results"].append(bench_jax(workload, n, points))
    cpu = next((r for r in out["results"] if r["backend"] == "cpu"), None)
    for r in out["results"]:
        r["speedup_vs_cpu"] = r["episodes_per_s"] / cpu["episodes_per_s"] if cpu else None
    return out


def format_table(out: dict) -> str:
    d = out["device"]
    if not has_qp(out["workload"].split(" ")[0]):
        qp = "no QP"
    elif out.get("solver") == "unconstrained":
        qp = "MPC closed form -H^-1 q, no constraints"
    else:
        shortcut = out.get("qp_shortcut", True)
        rounds = out.get("qp_active_set_rounds")
        qp = (
            f"ADMM {out['admm_iters']} it{' + exact shortcut' if shortcut else ''}"
            f"{' + active set x' + str(rounds) if shortcut and rounds else ''}"
        )
    lines = [
        f"mcengine bench: {out['workload']}, {out['duration_s']} s episodes, "
        f"{qp}, {out['dtype']}, device {d['jax_backend']}:{d['device_kind']} "
        f"(jax {d['jax']})"
        + (
            f"; persistent compilation cache {out['compilation_cache']}: compile and "
            f"set-up are loads where it holds the programs"
            if out.get("compilation_cache")
            else ""
        ),
        f"{'backend':8s} {'episodes':>9s} {'setup s':>8s} {'compile s':>10s} {'run s':>9s} "
        f"{'episodes/s':>11s} {'steps/s':>12s} {'x cpu':>7s} {'end-to-end ep/s':>16s} {'ok':>9s}",
    ]
    for r in out["results"]:
        sp = f"{r['speedup_vs_cpu']:.1f}" if r["speedup_vs_cpu"] else "-"
        dev = (
            f" ({r['devices']} devices, {r['steps_per_s_per_device']:.3g} steps/s each)"
            if r.get("devices", 1) > 1
            else ""
        )
        lines.append(
            f"{r['backend']:8s} {r['episodes']:9d} {r['setup_s']:8.1f} {r['compile_s']:10.1f} "
            f"{r['run_s']:9.2f} {r['episodes_per_s']:11.2f} {r['steps_per_s']:12.3g} {sp:>7s} "
            f"{r['end_to_end_episodes_per_s']:16.2f} {r['ok']:>4d}/{r['episodes']}{dev}"
        )
    for r in out["results"]:
        if len(r.get("groups", ())) > 1:
            lines.append(
                f"  {r['episodes']} episodes, run s per structure group (ADMM share of ticks): "
                + ", ".join(
                    f"{g['controller']} {g['run_s']:.2f}"
                    + ("" if math.isnan(g["admm_fraction"]) else f" ({g['admm_fraction']:.3f})")
                    for g in r["groups"]
                )
            )
    cpu = next((r for r in out["results"] if r["backend"] == "cpu"), None)
    if cpu:
        lines.append(
            f"cpu path per tick: {cpu['tick_us']:.0f} us = OSQP {cpu['osqp_solve_mean_us']:.0f} us"
            f" + mj_step {cpu['mj_step_us']:.1f} us + shared jax.numpy tick (host dispatch) and Python"
            f" ({cpu['tick_us'] / cpu['osqp_solve_mean_us']:.1f}x OSQP's own solve; episodes in lockstep)"
        )
        alone_osqp = cpu.get("osqp_solve_mean_us_alone", float("nan"))
        lines.append(
            f"one episode alone ({cpu['tick_us_alone']:.0f} us a tick"
            + (
                ", no QP)"
                if math.isnan(alone_osqp)
                else f", {cpu['tick_us_alone'] / alone_osqp:.1f}x its OSQP {alone_osqp:.0f} us)"
            )
        )
    return "\n".join(lines)


def format_ratios(outs: list[dict]) -> str:
    """Run times of several bench runs of one process, and their ratios to the last."""
    buffers = len({o.get("admm_buffer") for o in outs if has_qp(o["workload"].split(" ")[0])}) > 1

    def label(o):
        w = o["workload"].split(" ")[0]
        if not has_qp(w):
            return w
        if o.get("solver") == "unconstrained":
            return f"{w} (closed form, no constraints)"
        return f"{w} (active set x{o['qp_active_set_rounds']}" + (f", buffer {o['admm_buffer']:g})" if buffers else ")")

    lines = ["run times in this process (JAX path, s), ratio to the last:"]
    sizes = [r["episodes"] for r in outs[-1]["results"] if r["backend"] == "jax"]
    for k, n in enumerate(sizes):
        ref = [r for r in outs[-1]["results"] if r["backend"] == "jax"][k]["run_s"]
        parts = []
        for o in outs:
            r = [x for x in o["results"] if x["backend"] == "jax"][k]
            parts.append(f"{label(o)} {r['run_s']:.2f} ({r['run_s'] / ref:.2f}x)")
        lines.append(f"  {n} episodes: " + ", ".join(parts))
    return "\n".join(lines)


def main(
    sizes: str | None = None,
    cpu_episodes: int = 8,
    duration_s: float | None = None,
    admm_iters: int | None = None,
    json_out: str | None = "default",
    workload: str = "ablation",
    dtype: str = "float64",
    shortcut: bool = True,
    reps: int = 20,
    qps: int = 200,
    prep_rows: int | None = None,
    active_rounds: int | str | None = None,
    solver: str | None = None,
    admm_buffer: float | str | None = None,
) -> int:
    """``timing``: ``sizes`` are the ADMM batch sizes (default 1,120,10000), ``duration_s``
    the recorded episode, ``reps`` the OSQP repetitions, ``qps`` the QPs per ADMM run.
    ``sobol``: ``sizes`` are the run sizes (default 120), ``prep_rows`` the design whose
    preparation is timed (default 100 000).
    ``optimize``: ``sizes`` are the scenario episodes of the gradient step (default 1000),
    ``duration_s`` their length (default 3 s; 8 s for the other workloads): see
    :mod:`mcengine.bench.optimize_step`.
    Several ``workload``s (``ablation,lab_pd``) and/or ``active_rounds`` (``4,0``), comma-
    separated, run one after the other in this process (the CPU reference once, with the
    first), and their run times are compared (ratios to the last), so the ratios are of one
    run on one machine state. ``solver`` (``admm,unconstrained``) likewise: ``unconstrained``
    runs the MPC's closed form ``-H^-1 q`` with no constraints (the MPC's cost without a QP);
    and ``admm_buffer`` (``0.25,1``: controller.admm_buffer, the compacted QP buffer's share of
    the batch; 1 = every row in one full pass, no loop of passes)."""
    names = [w for w in workload.split(",") if w]
    if len(names) > 1 and any(w not in WORKLOADS for w in names):
        raise SystemExit(f"several workloads: choose among {', '.join(WORKLOADS)}")
    if not names or any(w not in WORKLOADS and w not in ("timing", "sobol", "optimize") for w in names):
        raise SystemExit(f"unknown workload {workload!r}; choose from {', '.join(WORKLOADS)}, timing, sobol, optimize")
    if prep_rows is not None and workload != "sobol":
        raise SystemExit("--prep-rows is an option of --workload sobol")
    try:
        rounds = [None] if active_rounds is None else [int(r) for r in str(active_rounds).split(",") if r]
    except ValueError:
        raise SystemExit(f"--active-rounds: integers 0..25, comma-separated, got {active_rounds!r}") from None
    if active_rounds is not None and (names[0] not in WORKLOADS or not rounds or not all(0 <= r <= 25 for r in rounds)):
        raise SystemExit(f"--active-rounds: 0..25, for the {', '.join(WORKLOADS)} workloads")
    solvers = [None] if solver is None else [v for v in str(solver).split(",") if v]
    if solver is not None and (
        names[0] not in WORKLOADS or not solvers or not set(solvers) <= {"admm", "unconstrained"}
    ):
        raise SystemExit(
            f"--solver: admm and/or unconstrained, comma-separated, for the {', '.join(WORKLOADS)} "
            f"workloads, got {solver!r}"
        )
    try:
        buffers = [None] if admm_buffer is None else [float(b) for b in str(admm_buffer).split(",") if b]
    except ValueError:
        raise SystemExit(f"--admm-buffer: numbers in (0, 1], comma-separated, got {admm_buffer!r}") from None
    if admm_buffer is not None and (names[0] not in WORKLOADS or not buffers or not all(0 < b <= 1 for b in buffers)):
        raise SystemExit(f"--admm-buffer: numbers in (0, 1], for the {', '.join(WORKLOADS)} workloads")
    dtypes = typing.get_args(Params.model_fields["dtype"].annotation)
    if dtype not in dtypes:
        raise SystemExit(f"unknown dtype {dtype!r}; choose from {', '.join(dtypes)}")
    if duration_s is None:
        duration_s = 3.0 if workload == "optimize" else 8.0
    if workload == "timing":
        from mcengine.bench import qp_timing as bench_timing

        if admm_iters is not None:
            raise SystemExit("--admm-iters: the timing workload uses controller.admm_iters (default 50)")
        batches = [int(s) for s in (sizes or "1,120,10000").split(",") if s]
        out = bench_timing.run(duration_s, reps, batches, qps, dtype=dtype)
        print(bench_timing.format_table(out))
        json_out = "results/bench/timing.json" if json_out == "default" else json_out
    elif workload == "sobol":
        from mcengine.bench import sampling as bench_design

        if admm_iters is not None or not shortcut or cpu_episodes != 8:
            raise SystemExit("--admm-iters/--no-shortcut/--cpu-episodes: the sobol workload runs the defaults on JAX")
        batch = [int(s) for s in (sizes or "120").split(",") if s and int(s) > 0]
        out = bench_design.run(batch, 100_000 if prep_rows is None else prep_rows, duration_s, dtype)
        print(bench_design.format_table(out))
        json_out = "results/bench/sobol.json" if json_out == "default" else json_out
    elif workload == "optimize":
        from mcengine.bench import optimize_step

        if admm_iters is not None or not shortcut or cpu_episodes != 8 or dtype != "float64":
            raise SystemExit(
                "--admm-iters/--no-shortcut/--cpu-episodes/--dtype: the optimize workload runs the defaults "
                "on JAX in float64 (derivatives need float64)"
            )
        batch = [int(s) for s in (sizes or "1000").split(",") if s and int(s) > 0]
        out = optimize_step.run(batch, duration_s)
        print(optimize_step.format_table(out))
        json_out = "results/bench/optimize.json" if json_out == "default" else json_out
    else:
        batch = [int(s) for s in (sizes or "120").split(",") if s and int(s) > 0]  # 0: CPU path only
        outs = []
        variants = [
            (w, r, v, b)
            for w in names
            for r in (rounds if has_qp(w) else [None])
            for v in (solvers if has_qp(w) else [None])
            for b in (buffers if has_qp(w) else [None])
        ]
        for i, (w, r, v, b) in enumerate(variants):
            outs.append(run(batch, cpu_episodes if i == 0 else 0, duration_s, admm_iters, w, dtype, shortcut, r, v, b))
            print(format_table(outs[-1]), flush=True)
        out = outs[0] if len(outs) == 1 else {"runs": outs}
        if len(outs) > 1:
            print(format_ratios(outs))
        json_out = "results/bench/bench.json" if json_out == "default" else json_out
    if json_out:
        path = Path(json_out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2))
        print(f"wrote {path}")
    return 0
