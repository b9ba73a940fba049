"""``mcengine bench --workload sobol``: a sampling design costs what a grid costs.

Two measurements, both on the batched JAX path (1-DOF ``preview_mpc``):

1. **Preparation of a large design.** A Sobol' design over four continuous parameters
   of the true plant (mass, contact stiffness, contact damping, tissue mass) with about
   ``prep_rows`` rows: the time to expand it into episodes (SALib sample + one validated
   ``Params`` per row, :func:`mcengine.config.plan.make_plan`) and to prepare the batch
   (:func:`mcengine.rollout.batched.prepare_group`: the rows share one compiled model
   whose mass/contact fields are batched, :mod:`mcengine.plant.fields`, and one
   initial-carry computation), without running it.
2. **Run cost per episode**, design vs grid: the design's first ``size`` rows against a
   grid of the same size (one axis, ``plant.mass_ratio`` at ``size`` values: as many
   distinct plants), each set-up, compiled and run as in ``mcengine bench``.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from mcengine.config.load import validate_config
from mcengine.config.plan import make_plan

PARAMETERS = {
    "plant.mass_ratio": [0.7, 1.4],
    "plant.k_env_ratio": [0.5, 2.0],
    "plant.contact_damping_ratio": [0.5, 1.5],
    "plant.tissue_mass_kg": [0.3, 0.7],
}


def _config(duration_s: float, dtype: str, n: int | None = None, grid: list[float] | None = None):
    raw = {
        "study": "bench_sobol",
        "controllers": ["preview_mpc"],
        "backend": "jax",
        "duration_s": duration_s,
        "dtype": dtype,
        "seeds": {"start": 0, "count": 1},
    }
    if n is not None:
        raw["design"] = {
            "method": "sobol",
            "n": n,
            "seed": 7,
            "parameters": PARAMETERS,
            "outputs": ["fallback_rate"],
        }  # an all-episode window: valid at any duration_s
    else:
        raw["grid"] = {"plant.mass_ratio": grid}
    return validate_config(raw)


def _sobol_n(rows: int, at_least: bool = False) -> int:
    """The power-of-two base sample count whose design has about (``at_least``: at
    least) ``rows`` rows."""
    x = np.log2(max(rows / (len(PARAMETERS) + 2), 4))
    return 1 << max(2, int(np.ceil(x)) if at_least else round(x))


def _one_group(specs):
    from mcengine.rollout import batched

    assert len(batched.groups(specs)) == 1, "a design over plant fields is one compiled structure"
    return list(specs)


def _prepare(specs) -> float:
    """Seconds to prepare the batch of ``specs`` (arguments ready, nothing run)."""
    from mcengine.rollout import batched

    t0 = time.perf_counter()
    group = _one_group(specs)
    jax.block_until_ready(batched.prepare_group(group, group[0].params).args)
    return time.perf_counter() - t0


def _run(specs) -> dict:
    from mcengine.bench.timing import time_group

    t = time_group(_one_group(specs))
    return {
        "episodes": len(specs),
        "setup_s": t.setup_s,
        "compile_s": t.compile_s,
        "run_s": t.run_s,
        "episodes_per_s": len(specs) / t.run_s,
        "ok": sum(r["status"] == "ok" for r in t.rows),
    }


def run(sizes: list[int], prep_rows: int, duration_s: float, dtype: str = "float64") -> dict:
    from mcengine.bench.timing import device_info

    out = {
        "workload": f"sobol (preview_mpc, Sobol' design over {', '.join(PARAMETERS)})",
        "duration_s": duration_s,
        "dtype": dtype,
        "device": device_info(),
        "prep": None,
        "results": [],
    }
    if prep_rows > 0:
        n = _sobol_n(prep_rows)
        t0 = time.perf_counter()
        plan = make_plan(_config(duration_s, dtype, n=n))
        plan_s = time.perf_counter() - t0
        prep_s = _prepare(plan.episodes)
        out["prep"] = {
            "design_n": n,
            "rows": plan.n_episodes,
            "plan_s": plan_s,
            "prepare_s": prep_s,
            "us_per_row": (plan_s + prep_s) / plan.n_episodes * 1e6,
        }
    for size in sizes:
        n = _sobol_n(size, at_least=True)
        design = list(make_plan(_config(duration_s, dtype, n=n)).episodes)[:size]
        grid = list(make_plan(_config(duration_s, dtype, grid=list(np.linspace(0.7, 1.4, size)))).episodes)
        for kind, specs in (("grid", grid), ("design", design)):
            out["results"].append({"kind": kind, **_run(specs)})
    return out


def format_table(out: dict) -> str:
    d = out["device"]
    lines = [
        f"mcengine bench: {out['workload']}, {out['duration_s']} s episodes, {out['dtype']}, "
        f"device {d['jax_backend']}:{d['device_kind']} (jax {d['jax']})"
    ]
    p = out["prep"]
    if p:
        lines.append(
            f"prepare a {p['rows']}-row design (n = {p['design_n']}): plan {p['plan_s']:.1f} s + batch "
            f"set-up {p['prepare_s']:.1f} s = {p['us_per_row']:.0f} us per row (no per-row compile)"
        )
    lines.append(
        f"{'kind':8s} {'episodes':>9s} {'setup s':>8s} {'compile s':>10s} {'run s':>9s} {'episodes/s':>11s} {'ok':>9s}"
    )
    for r in out["results"]:
        lines.append(
            f"{r['kind']:8s} {r['episodes']:9d} {r['setup_s']:8.2f} {r['compile_s']:10.1f} {r['run_s']:9.2f} "
            f"{r['episodes_per_s']:11.2f} {r['ok']:>4d}/{r['episodes']}"
        )
    runs = out["results"]
    for g, s in zip(runs[::2], runs[1::2]):
        lines.append(f"design / grid run time per episode at {g['episodes']}: {s['run_s'] / g['run_s']:.3f}")
    return "\n".join(lines)
