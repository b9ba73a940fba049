"""``mcengine run``: one episode per controller with its per-step trace and figures.

The episode is the first grid point (or design point; every grid point of a hover /
drift study, whose figure compares them) and the first seed of the config
(``--seed`` picks another), run on the config's backend through the same rollout as
``sweep`` (the batched path records with a flag, the CPU path appends per tick). The
trace table ``DIR/traces.parquet`` has one row per tick per controller (columns in
:data:`mcengine.analysis.figures.TRACE_COLUMNS`); the figure of the study's kind is
drawn beside it. :func:`trace_table` is also what the trace-vs-row test recomputes
metrics from.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mcengine.params import GRAVITY, Params

UM, MM_S, MN = 1e6, 1e3, 1e3
TRACES_FILE = "traces.parquet"


def window_labels(params: Params, t: np.ndarray) -> np.ndarray:
    """The task phase of each tick: approach / free / ramp / contact (pre / drift when the
    task hovers to the end), 'other' between them."""
    task = params.task
    spans = (
        [("pre", task.free_window_s), ("drift", task.drift_window_s)]
        if task.hover_only
        else [
            ("approach", task.approach_s),
            ("free", task.free_window_s),
            ("ramp", task.ramp_s),
            ("contact", task.contact_window_s),
        ]
    )
    out = np.full(t.shape, "other", dtype=object)
    for name, (a, b) in spans:
        out[(t >= a) & (t < b)] = name
    return out


def true_cardiac_rate(params: Params, t: np.ndarray) -> np.ndarray:
    """The true instantaneous cardiac rate, Hz (detune and the drift ramp), at each t."""
    s = params.surface
    f0 = s.f_c_hz * (1.0 + s.detune)
    if not s.drift:
        return np.full(t.shape, f0)
    t0, t1 = s.drift_window_s
    return f0 + (s.drift_to_hz - f0) * np.clip((t - t0) / (t1 - t0), 0.0, 1.0)


def trace_table(params: Params, controller: str, seed: int, status: str, trace: dict) -> pd.DataFrame:
    """The per-tick table of one episode from a rollout's raw record (either path)."""
    import jax
    import jax.numpy as jnp

    from mcengine.rollout import tick
    from mcengine.scenario.task import make_task, reference

    n = len(trace["p"])
    Ts = params.plant.timestep_s
    t = np.arange(n) * Ts
    p, v, s, sdot = (np.asarray(trace[k]) for k in ("p", "v", "s", "sdot"))
    with jax.enable_x64(True):
        task = make_task(params.task)
        sig = jax.vmap(lambda *a: tick.signals(task, *a))(
            jnp.asarray(t),
            jnp.asarray(p),
            jnp.asarray(v),
            jnp.asarray(s),
            jnp.asarray(sdot),
            jnp.asarray(trace["qfrc"]),
            jnp.asarray(trace["slack"]),
            jnp.asarray(trace["fallback"]),
        )
        r_ref = np.asarray(reference(task, jnp.asarray(t))[0])
    gravity = params.plant.tip_mass_kg * GRAVITY
    cols = {
        "controller": controller,
        "seed": seed,
        "tick": np.arange(n),
        "t_s": t,
        "window": window_labels(params, t),
        "r_ref_um": r_ref * UM,
        "r_um": (p[:, 0] - s[:, 0]) * UM,
        "e_um": np.asarray(sig.e) * UM,
        "edot_mm_s": np.asarray(sig.edot) * MM_S,
        "p_um": p[:, 0] * UM,
        "v_mm_s": v[:, 0] * MM_S,
        "d_um": s[:, 0] * UM,
        "d_hat_um": np.asarray(trace["d_hat"])[:, 0] * UM,
        "u_mN": (np.asarray(trace["u"])[:, 0] - gravity) * MN,
        "force_mN": np.asarray(sig.force) * MN,
        "status": status,
    }
    if params.plant.dof == 3:
        cols.update(
            {
                "e_x_um": -(p[:, 1] - s[:, 1]) * UM,
                "e_y_um": -(p[:, 2] - s[:, 2]) * UM,
                "e_lat_um": np.asarray(sig.e_lat) * UM,
                "shear_mm_s": np.asarray(sig.shear) * MM_S,
                "friction_mN": np.asarray(sig.friction) * MN,
                "slack_mm_s": np.asarray(trace["slack"]) * MM_S,
                "fallback": np.asarray(trace["fallback"], bool),
            }
        )
    if params.surface.drift or params.task.hover_only:
        cols.update(
            {
                "f_hat_hz": np.asarray(trace["f_hat"]),
                "f_true_hz": true_cardiac_rate(params, t),
                "sensor.rate_hz": params.sensor.rate_hz,
            }
        )
    return pd.DataFrame(cols)


def _episodes(config, seed: int | None):
    from mcengine.config.plan import make_plan
    from mcengine.episode import EpisodeSpec

    plan = make_plan(config)
    seed = plan.episodes[0].seed if seed is None else seed
    # A hover (drift) study's figure compares its grid points (the sensing rates): run them all.
    n_points = len(plan.points) if config.task.hover_only else 1
    pairs = [(c, j) for j in range(n_points) for c in config.controllers]
    return [EpisodeSpec(i, c, seed, plan.params[j], plan.points[j]) for i, (c, j) in enumerate(pairs)]


def run_traces(config, seed: int | None = None) -> tuple[list[dict], pd.DataFrame]:
    """Rows and the trace table of one episode per controller on the config's backend."""
    specs = _episodes(config, seed)
    if config.backend == "cpu":
        from mcengine.rollout.cpu import run_cpu

        rows = run_cpu([(s.params, s.controller, s.seed) for s in specs], record=True)
    else:
        from mcengine.rollout.batched import run_batch

        rows = run_batch(specs, record=True)
    table = pd.concat(
        [trace_table(s.params, s.controller, s.seed, r["status"], r.pop("trace")) for s, r in zip(specs, rows)],
        ignore_index=True,
    )
    return rows, table


def out_target(config, out_dir: str | Path | None = None):
    """``--out`` > ``results/<study>_run/`` (the config's ``out:`` key is the sweep's dataset, not used here)."""
    from mcengine.studies.common import out_target

    return out_target(config, out_dir, suffix="_run", use_config=False)


def main(config, out_dir: str | Path | None = None, seed: int | None = None, force: bool = False) -> int:
    """`mcengine run`: write the trace table and figure, print the metrics and the paths.

    Before any rollout: the seed, the plan, ``devices`` and the output directory (created
    and probe-written; another config's traces.parquet in it kept unless ``force``, while
    a rerun of the same config, with any ``--seed``, overwrites it)."""
    from mcengine.analysis import figures
    from mcengine.config.schema import check_seed
    from mcengine.results import outdir, provenance
    from mcengine.results.store import write_table
    from mcengine.studies import preflight

    if seed is not None:
        check_seed(seed, "--seed")  # the rule of `seeds:` (0 .. 2**32 - 1), so run and sweep accept the same seeds
    specs = _episodes(config, seed)
    target = out_target(config, out_dir)
    h = outdir.result_hash(config)
    preflight.check_runtime(config)
    outdir.check(target)
    outdir.check_owner(target.path / TRACES_FILE, h, force)
    with preflight.writing(config, target) as o:
        out = o.path
        rows, table = run_traces(config, seed)
        meta = {
            outdir.RESULT_HASH_KEY: h,
            "mcengine.config_hash": provenance.config_hash(config),
            "mcengine.config": provenance.config_json(config),
            "mcengine.seed": str(specs[0].seed),
        }
        paths = [write_table(table, out / TRACES_FILE, metadata=meta)]
        dof, hover = config.plant.dof, config.task.hover_only
        draw = figures.traces_drift if hover else (figures.traces_3dof if dof == 3 else figures.traces_1dof)
        paths.append(draw(table, out / "traces.png"))
    summary = pd.DataFrame(
        [
            {
                "controller": s.controller,
                **dict(s.point),
                **{k: r[k] for k in ("status", "t_fail_s")},
                **{k: v for k, v in r.items() if k.endswith(("_um", "_mm_s", "_mN"))},
            }
            for s, r in zip(specs, rows)
        ]
    )
    print(summary.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    for p in paths:
        print(p)
    return 0
