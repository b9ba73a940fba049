"""``mcengine bench --workload optimize``: what one step of ``mcengine optimize`` costs.

Measured with the optimiser's own evaluation functions (:mod:`mcengine.studies.optimize`)
on the robust-tuning problem of ``configs/optimize_robust.yaml`` (1-DOF ``preview_mpc``,
scenarios sampled over mass, contact stiffness, detune and sensor noise, one seed each),
with three variables (the exosystem KF's process noise, measurement σ and initial σ):

1. **Gradient step vs rollout.** ``size`` scenario episodes (default 1 000) of
   ``duration_s`` (default 3 s): the objective alone (one batched rollout, as a CMA-ES
   candidate is scored) and the objective with its gradient (method ``gradient``: forward
   mode, :func:`mcengine.studies.derivatives.batch_jacobian`). Each is called twice; the
   second call is timed (compiled, set-up included), and the ratio is gradient / rollout.
   Then the step's set-ups are timed on their own (``setups_s``: the point's and the two
   shifted points' of each variable, the host work whose secants give the directions).
2. **A CMA-ES generation.** ``population`` candidates (default 32) × ``scenarios``
   (default 64) episodes scored in one :func:`~mcengine.studies.optimize` evaluation: the
   number of compiled rollout structures it runs (1: one batched call) and its time.
3. **Reverse-mode memory.** XLA's buffer sizes (``memory_analysis``) of the compiled
   rollout, its forward-mode and its reverse-mode derivative, for ``memory_episodes``
   episodes (default 4) of the same duration: what reverse mode stores per control step
   (with the MPC's closed-form gain: :data:`MEMORY_SOLVER`), with the plain scan and with
   the checkpointed one (segments of about √T ticks), and each reverse form's time.
"""

from __future__ import annotations

import time

import numpy as np

VARIABLES = {
    "controller.kf_q_um": {"bounds": [0.01, 1.0], "log": True},
    "controller.kf_r_um": {"bounds": [1.0, 25.0], "log": True},
    "controller.kf_p0_um": {"bounds": [5.0, 2000.0], "log": True},
}
# The memory item runs the MPC's closed-form gain (``controller.solver: unconstrained``: the
# same plant, observers and scan, no QP), as its figures of 2026-12-24 were measured before
# reverse mode could pass the batched QP (:mod:`mcengine.qp.implicit`).
MEMORY_SOLVER = "unconstrained"
SCENARIO_PARAMETERS = {
    "plant.mass_ratio": [0.6, 1.4],
    "plant.k_env_ratio": [0.5, 1.5],
    "surface.detune": [-0.05, 0.05],
    "sensor.noise_um": [1.0, 10.0],
}


def _config(duration_s: float, n: int, method: str, population: int | None = None, solver: str | None = None):
    from mcengine.config.load import validate_config

    opt = {
        "variables": VARIABLES,
        "scenarios": {
            "seeds": {"start": 0, "count": 1},
            "n": n,
            "method": "latin",
            "seed": 0,
            "parameters": SCENARIO_PARAMETERS,
        },
        "objective": [{"metric": "rms_e_contact_um", "stat": "cvar", "alpha": 0.9}],
        "constraints": [{"metric": "failed", "max": 0}],
        "method": method,
    }
    if population:
        opt["population"] = population
    raw = {
        "study": "bench_optimize",
        "plant": {"dof": 1},
        "controllers": ["preview_mpc"],
        "duration_s": duration_s,
        "task": {"contact_window_s": [duration_s - 0.5, duration_s]},
        "backend": "jax",
        "optimize": opt,
    }
    if solver:
        raw["controller"] = {"solver": solver}
    return validate_config(raw)


def _problem(config):
    """``(o, box, scenarios, x0)`` of an optimize config, as ``mcengine optimize`` builds
    them (x0: the config's point, where every variable starts)."""
    from mcengine.studies import optimize as opt

    o = config.optimize
    box = opt.Box(o)
    x0 = np.array([opt._value(opt._base(config), p) for p in box.paths])
    return o, box, opt._scenarios(o), x0


def _rollout_programs() -> int:
    from mcengine.rollout import batched

    return batched._compiled.cache_info().misses


def _twice(fn) -> tuple[float, float]:
    """(first call's seconds, second call's seconds)."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    fn()
    return first, time.perf_counter() - t0


def step_costs(size: int, duration_s: float) -> dict:
    """Item 1 of the module text."""
    from mcengine.studies import optimize as opt

    config = _config(duration_s, size, "gradient")
    o, box, sc, x0 = _problem(config)
    z0 = box.z_of_x(x0)
    objective = {}

    def rollout():
        objective["rollout"] = opt._evaluate_rows(config, o, [x0], box, sc)[0].objective

    def gradient():
        s = opt._evaluate_jacobian(config, o, [x0], box, sc, [z0])[0]
        objective["gradient"] = s.objective
        objective["grad_norm"] = float(np.linalg.norm(s.grad_x))

    r_first, r_s = _twice(rollout)
    g_first, g_s = _twice(gradient)
    return {**_step(r_first, r_s, g_first, g_s, sc, box, objective), "setups_s": _setups_s(config, box, sc, x0, o)}


def _setups_s(config, box, sc, x0, o) -> float:
    """Seconds of the set-ups one gradient step makes (the first controller's episodes, as
    :func:`mcengine.studies.derivatives.batch_jacobian` makes them)."""
    from mcengine.studies import derivatives
    from mcengine.studies import optimize as opt

    specs = opt.candidate_specs(opt._base(config), list(config.controllers)[:1], box.point(x0), sc, 0)
    t0 = time.perf_counter()
    derivatives.prepare(specs)
    for path in box.paths:
        for k in (1, -1):
            derivatives.prepare(derivatives.shifted(specs, path, k, o.fd_step))
    return time.perf_counter() - t0


def _step(r_first, r_s, g_first, g_s, sc, box, objective) -> dict:
    return {
        "episodes": sc.size,
        "variables": len(box.paths),
        "rollout_first_s": r_first,
        "rollout_s": r_s,
        "gradient_first_s": g_first,
        "gradient_s": g_s,
        "ratio": g_s / r_s,
        "objective": objective["rollout"],
        "objective_in_gradient_step": objective["gradient"],
        "grad_norm": objective["grad_norm"],
    }


def generation_cost(population: int, scenarios: int, duration_s: float) -> dict:
    """Item 2 of the module text."""
    from mcengine.rollout import batched
    from mcengine.studies import optimize as opt

    config = _config(duration_s, scenarios, "cmaes", population)
    o, box, sc, _ = _problem(config)
    rng = np.random.default_rng(0)
    xs = [box.x_of_y(y) for y in rng.uniform(0.2, 0.8, size=(population, len(box.paths)))]
    specs = []
    for x in xs:
        specs += opt.candidate_specs(opt._base(config), list(config.controllers), box.point(x), sc, len(specs))
    before = _rollout_programs()
    first, again = _twice(lambda: opt._evaluate_rows(config, o, xs, box, sc))
    return {
        "candidates": population,
        "scenarios": sc.size,
        "episodes": len(specs),
        "structures": len(batched.groups(specs)),
        "rollout_programs_compiled": _rollout_programs() - before,
        "first_s": first,
        "generation_s": again,
    }


def memory(episodes: int, duration_s: float, timed: bool = True) -> dict:
    """Item 3 of the module text: bytes of XLA's buffers (arguments, outputs, temporaries)
    of the rollout, its forward mode and its reverse mode, the latter both with the plain
    scan (every tick's residuals stored) and checkpointed (segments of about √T ticks,
    :func:`mcengine.rollout.batched.checkpointed`; what ``mcengine gradient`` runs).
    ``timed``: also each reverse form's second call (seconds) and how far apart the two
    gradients are (the largest difference over the largest magnitude, every finite leaf)."""
    from mcengine.rollout import batched
    from mcengine.rollout.precision import float64
    from mcengine.studies import derivatives as d
    from mcengine.studies import optimize as opt

    config = _config(duration_s, episodes, "gradient", solver=MEMORY_SOLVER)
    _, box, sc, x0 = _problem(config)
    specs = opt.candidate_specs(opt._base(config), "preview_mpc", box.point(x0), sc)

    def run():
        base = d.prepare(specs)
        flt, ints, layout = d.split(base.args)
        p0 = specs[0].params
        key = (("rms_e_contact_um",), p0.plant.dof, p0.task.hover_only)
        primal, forward, reverse = d.diff_fns(base.fn.fn, key, layout, None)
        reverse_ck = d.diff_fns(base.fn.fn, key, layout, "auto")[2]
        steps = int(round(duration_s / p0.plant.timestep_s))
        out = {"episodes": len(specs), "steps": steps, "segment": batched.segment_length(steps)}
        grads = {}
        for name, fn, args in (
            ("rollout", primal, (flt, ints)),
            ("forward", forward, (flt, ints, d.directions([flt]))),  # one direction
            ("reverse", reverse, (flt, ints)),
            ("reverse_checkpointed", reverse_ck, (flt, ints)),
        ):
            t0 = time.perf_counter()
            exe = fn.lower(*args).compile()
            m = exe.memory_analysis()
            out[f"{name}_compile_s"] = time.perf_counter() - t0
            out[f"{name}_temp_bytes"] = int(m.temp_size_in_bytes)
            out[f"{name}_bytes"] = int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
            if timed and name.startswith("reverse"):
                _, out[f"{name}_s"] = _twice(lambda: grads.__setitem__(name, _ready(exe(*args))[2]))
        for name in ("reverse", "reverse_checkpointed"):
            extra = out[f"{name}_temp_bytes"] - out["rollout_temp_bytes"]
            out[f"{name}_bytes_per_step_episode"] = extra / out["steps"] / out["episodes"]
        if timed:
            out["checkpoint_time_ratio"] = out["reverse_checkpointed_s"] / out["reverse_s"]
            out["checkpoint_max_rel_diff"] = _rel_diff(grads["reverse"], grads["reverse_checkpointed"])
        return out

    return float64(run)()


def _ready(tree):
    import jax

    return jax.block_until_ready(tree)


def _rel_diff(a, b) -> float:
    """max |a - b| / max |a| over the finite entries of two lists of leaves (the pull-back is
    NaN on a few model leaves no parameter reaches: the same entries in both)."""
    num = den = 0.0
    for x, y in zip(a, b):
        x, y = np.asarray(x), np.asarray(y)
        ok = np.isfinite(x) & np.isfinite(y)
        if np.any(np.isfinite(x) != np.isfinite(y)):
            return float("inf")
        if ok.any():
            num, den = max(num, float(np.abs(x - y)[ok].max())), max(den, float(np.abs(x)[ok].max()))
    return num / den if den else num


def run(
    sizes: list[int], duration_s: float, population: int = 32, scenarios: int = 64, memory_episodes: int = 4
) -> dict:
    from mcengine.bench.timing import device_info

    out = {
        "workload": "optimize (preview_mpc, robust tuning of 3 KF variables over sampled plants)",
        "duration_s": duration_s,
        "dtype": "float64",
        "device": device_info(),
        "steps": [step_costs(n, duration_s) for n in sizes],
        "generation": generation_cost(population, scenarios, duration_s) if population > 0 else None,
        "memory": memory(memory_episodes, duration_s) if memory_episodes > 0 else None,
    }
    return out


def format_table(out: dict) -> str:
    dev = out["device"]
    lines = [
        f"mcengine bench: {out['workload']}, {out['duration_s']} s episodes, {out['dtype']}, "
        f"device {dev['jax_backend']}:{dev['device_kind']} (jax {dev['jax']})",
        f"{'episodes':>9s} {'vars':>5s} {'rollout s':>10s} {'gradient s':>11s} {'ratio':>6s} "
        f"{'(first calls: rollout / gradient s)':>36s} {'set-ups s':>9s}",
    ]
    for r in out["steps"]:
        lines.append(
            f"{r['episodes']:9d} {r['variables']:5d} {r['rollout_s']:10.2f} {r['gradient_s']:11.2f} "
            f"{r['ratio']:6.2f} {r['rollout_first_s']:17.1f} / {r['gradient_first_s']:.1f} {r['setups_s']:9.2f}"
        )
    g = out["generation"]
    if g:
        lines.append(
            f"CMA-ES generation: {g['candidates']} candidates x {g['scenarios']} scenarios = {g['episodes']} "
            f"episodes in {g['structures']} batched rollout(s), {g['rollout_programs_compiled']} program(s) "
            f"compiled; {g['generation_s']:.2f} s (first {g['first_s']:.1f} s)"
        )
    m = out["memory"]
    if m:
        lines.append(
            f"memory, {m['episodes']} episodes x {m['steps']} steps (XLA temporaries): rollout "
            f"{m['rollout_temp_bytes'] / 1e6:.2f} MB, forward {m['forward_temp_bytes'] / 1e6:.2f} MB, reverse "
            f"{m['reverse_temp_bytes'] / 1e6:.1f} MB ({m['reverse_bytes_per_step_episode'] / 1e3:.1f} kB "
            f"per step and episode), reverse checkpointed ({m['segment']}-step segments) "
            f"{m['reverse_checkpointed_temp_bytes'] / 1e6:.2f} MB "
            f"({m['reverse_checkpointed_bytes_per_step_episode'] / 1e3:.2f} kB)"
        )
        if "reverse_s" in m:
            lines.append(
                f"reverse step: {m['reverse_s']:.2f} s plain, {m['reverse_checkpointed_s']:.2f} s checkpointed "
                f"({m['checkpoint_time_ratio']:.2f}x; gradients apart by {m['checkpoint_max_rel_diff']:.1e} "
                f"of their largest); compiles {m['reverse_compile_s']:.0f} s / "
                f"{m['reverse_checkpointed_compile_s']:.0f} s"
            )
    return "\n".join(lines)
