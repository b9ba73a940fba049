"""``design: {method: dgsm}``: derivative-based global sensitivity measures by automatic
differentiation of the batched rollout.

:func:`run_dgsm` samples the design's ``n`` points of the box (``design.sample``: SALib's
Sobol' or Latin sampler, :func:`mcengine.config.design.design_points`), runs every
controller's points x seeds as **one batch** through
:func:`mcengine.studies.derivatives.batch_jacobian` (forward mode: one ``jax.jvp`` of the
whole batch along every parameter at once) and estimates, per (controller, output, parameter),

    nu_i = E[(df/dx_i)^2]  and the bound  nu_i (b_i - a_i)^2 / (pi^2 Var f) >= ST_i

with :func:`mcengine.analysis.dgsm.dgsm` (the bound holds for inputs uniform on
``[a_i, b_i]``, which the design samples). The response ``f`` of a point is what
``mcengine sensitivity`` analyses for a Sobol' design of the same problem: each output
averaged over the seeds of the point (``noise: common``; ``per_row``: its one seed), so
its derivative is the seed mean of the episodes' derivatives.

**What is refused (exit 2, before any compute).** Everything ``mcengine gradient`` refuses
(:func:`mcengine.studies.gradient.check`, its rules applied to ``design.parameters`` and
``design.outputs``): outputs other than the RMS columns, integer, non-numeric,
tick-quantised and structural parameters, ``dtype: float32``, ``controller.solver: osqp``;
and, for the design: a parameter with ``step`` (a derivative needs a continuous input),
``second_order``, ``n`` not a power of two with ``sample: sobol`` (or below 2), and a
bound at which the central difference's other side ``lo - h`` / ``hi + h`` is not a valid
value of its key.

**Failed episodes** (status != ok) have no derivative. ``on_fail: error`` (the default)
stops the run (exit 1 from the CLI, :class:`DGSMError`), naming the count, and writes
nothing. ``on_fail: worst`` or a number drops the points with a failed episode from
``nu`` and ``Var f``: substituting a constant would give those episodes derivative 0,
while the jump the substitution makes in ``f`` is where ``ST`` gets its share, so ``nu``
would be biased low and the bound would not hold; over the status-ok points only, ``nu``
and the bound are those of ``f`` restricted to the region where it is defined.
``fail_rate`` (failed episodes / episodes) is written beside the indices, ``n`` is the
number of points used.

**Output** (``--out DIR`` > ``out:`` > ``results/<study>/``): ``DIR/dgsm.parquet``, one row
per episode (controller, ``design_row``, ``design_block``, seed, the sampled values,
status, each output and ``d[<output>]/d[<parameter>]``), which ``pandas.read_parquet(DIR)``
reads; and ``DIR/_sensitivity/indices.parquet``, one row per (controller, output,
parameter) with ``nu, nu_conf, dgsm_bound, dgsm_bound_conf, var, fail_rate, n`` -- the
place ``mcengine sensitivity RESULTS_DIR`` writes a Sobol'/Morris design's indices to (a
``_`` name, skipped by readers of ``DIR``). Both carry the result hash; another config's
files there are refused unless ``force``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcengine.config.design import power_of_two_issue
from mcengine.config.schema import (
    _TICK_KEYS,
    ConfigError,
    GradientSpec,
    Issue,
    StudyConfig,
    issues_from_validation_error,
)
from mcengine.studies import common

__all__ = [
    "DGSMError",
    "INDICES_FILE",
    "POINTS_FILE",
    "check",
    "compute",
    "indices_table",
    "is_dgsm",
    "main",
    "run_dgsm",
    "summary_text",
]

POINTS_FILE = "dgsm.parquet"
INDICES_FILE = Path("_sensitivity") / "indices.parquet"
FD_STEP = 1e-3  # batch_jacobian's relative step for the leaves MuJoCo's compiler derives
CONF_LEVEL = 0.95

Jacobian = Callable[..., Any]  # (specs, parameters, outputs, fd_step) -> object with value, status, derivative


class DGSMError(RuntimeError):
    """The run produced what the design refuses to analyse (failed episodes under
    ``on_fail: error``, NaN derivatives of status-ok episodes). CLI exit 1."""


# --------------------------------------------------------------------------- checks


def _design(config: StudyConfig):
    d = config.design
    if d is None:
        raise ConfigError(
            [Issue("design", "this config has no `design:` section; a DGSM run needs `design: {method: dgsm, ...}`")]
        )
    if d.method != "dgsm":
        raise ConfigError(
            [
                Issue(
                    "design.method",
                    f"given {d.method!r}: this command runs method: dgsm designs; a {d.method} design is run "
                    "by `mcengine sweep CONFIG` and analysed by `mcengine sensitivity RESULTS_DIR`",
                )
            ]
        )
    return d


def _as_gradient(config: StudyConfig) -> StudyConfig:
    d = config.design
    spec = GradientSpec(parameters=list(d.parameters), outputs=list(d.outputs), fd_step=FD_STEP, mode="forward")
    return config.model_copy(update={"gradient": spec})


def _gradient_issues(config: StudyConfig) -> list[Issue]:
    """:func:`mcengine.studies.gradient.check`'s rules on the design's parameters and outputs,
    with their keys renamed to the design's."""
    from mcengine.studies import gradient

    names = list(config.design.parameters)
    out = []
    for issue in gradient.check(_as_gradient(config)):
        key, text = issue.path, issue.message.replace("gradient.fd_step", "its relative step 1e-3")
        if key.startswith("gradient.parameters["):
            key = f"design.parameters.{names[int(key[len('gradient.parameters[') : -1])]}"
        elif key.startswith("gradient.outputs["):
            key = "design.outputs[" + key[len("gradient.outputs[") :]
        out.append(Issue(key, text))
    return out


def check(config: StudyConfig) -> list[Issue]:
    """Every problem of a dgsm design (dotted keys), before any compute (see the module text)."""
    from pydantic import ValidationError

    from mcengine.config.paths import with_param
    from mcengine.studies.derivatives import step_of

    d = _design(config)
    issues: list[Issue] = []
    if d.dgsm_sample == "sobol":
        why = power_of_two_issue(
            d.n,
            2,
            "sample: sobol needs a power of two >= 2 (the scrambled Sobol' sequence's balance)",
            "; or use sample: latin",
        )
        if why:
            issues.append(Issue("design.n", why))
    if d.dgsm_sample == "latin" and d.n < 2:
        issues.append(Issue("design.n", f"given {d.n}: the variance of f needs at least 2 points"))
    if d.second_order:
        issues.append(Issue("design.second_order", "second-order indices are a sobol option, not dgsm"))
    for path, p in d.parameters.items():
        if path in _TICK_KEYS or path == "plant.timestep_s":
            issues.append(
                Issue(
                    f"design.parameters.{path}",
                    f"`{path}` is quantised to whole ticks (or sets the tick): the rollout is piecewise "
                    "constant in it, no derivative",
                )
            )
        elif p.step is not None:
            issues.append(
                Issue(
                    f"design.parameters.{path}.step",
                    f"`{path}` is quantised to levels (step {p.step:g}): it has no derivative; DGSM needs "
                    "continuous inputs uniform on [lo, hi] (give [lo, hi] without step, or leave it out)",
                )
            )
    if config.controller.solver == "osqp":  # before the structure checks, which build the batched solver
        issues.append(
            Issue(
                "controller.solver",
                "osqp is the CPU reference solver and is not differentiable; derivatives run through "
                "the batched path's admm (or unconstrained)",
            )
        )
    if issues:
        return issues
    issues += _gradient_issues(config)
    if issues:
        return issues
    base = config.base_params()
    for path, p in d.parameters.items():
        lo, hi = p.bounds
        for end, v in (("lo", lo - step_of(lo, FD_STEP)), ("hi", hi + step_of(hi, FD_STEP))):
            try:
                with_param(base, {path: v})
            except ValidationError as err:
                why = "; ".join(str(e) for e in issues_from_validation_error(err))
                issues.append(
                    Issue(
                        f"design.parameters.{path}",
                        f"{end} = {p.bounds[0 if end == 'lo' else 1]:g}: the derivative's central difference "
                        f"reaches {v:g} there (relative step 1e-3), which is invalid: {why}; move the bound "
                        "inside the key's range",
                    )
                )
                break
    return issues


# --------------------------------------------------------------------------- compute


def _status_names() -> dict[int, str]:
    from mcengine.rollout.tick import STATUS_NAMES

    return STATUS_NAMES


def compute(
    config: StudyConfig, quiet: bool = True, jacobian: Jacobian | None = None
) -> tuple[pd.DataFrame, dict[str, dict[str, np.ndarray]]]:
    """Run every controller's points x seeds as one batch: the per-episode table and, per
    controller, the per-point arrays ``x`` (N, P), ``value`` (N, M), ``derivative`` (N, P, M),
    ``ok`` (N,) and ``fail_rate`` (failed episodes / episodes)."""
    from mcengine.config.plan import make_plan

    if jacobian is None:
        from mcengine.studies.derivatives import batch_jacobian as jacobian
    d = config.design
    names, outputs = list(d.parameters), list(d.outputs)
    plan = make_plan(config)
    n_points = len(plan.points)
    per = plan.n_episodes // (len(config.controllers) * n_points)  # seeds per point
    status_names = _status_names()
    frames, arrays = [], {}
    for c, controller in enumerate(config.controllers):
        specs = [plan.episode(i) for i in range(c * n_points * per, (c + 1) * n_points * per)]
        t0 = time.perf_counter()
        jac = jacobian(specs, names, outputs, FD_STEP)
        common.note(
            f"{controller}: d({', '.join(outputs)}) / d({', '.join(names)}) at {n_points} points x {per} seeds "
            f"({len(specs)} episodes, one batch, forward mode) in {time.perf_counter() - t0:.1f} s",
            quiet,
        )
        value = np.asarray(jac.value, dtype=float)  # (E, M)
        status = np.asarray(jac.status).astype(int)  # (E,)
        der = np.asarray(jac.derivative, dtype=float)  # (P, E, M)
        ok_ep = status == 0
        bad = ok_ep[:, None] & ~(np.isfinite(value) & np.isfinite(der).all(axis=0))
        if bad.any():
            e, m = np.argwhere(bad)[0]
            raise DGSMError(
                f"{controller}: output {outputs[m]!r} or its derivative is NaN/inf in {int(bad.any(axis=1).sum())} "
                f"status-ok episodes (first: design row {specs[e].point['design_row']}, seed {specs[e].seed})"
            )
        n_fail = int((~ok_ep).sum())
        if n_fail and d.on_fail == "error":
            raise DGSMError(
                f"{controller}: {n_fail} of {len(specs)} episodes have status != ok and design.on_fail is 'error'; "
                "a failed episode has no derivative: rerun with design.on_fail: worst (or a number) to leave "
                "the points with a failure out of nu and Var f (fail_rate then says how many), or narrow the bounds"
            )
        rows = {
            "controller": controller,
            "design_row": [s.point["design_row"] for s in specs],
            "design_block": [s.point["design_block"] for s in specs],
            "seed": [s.seed for s in specs],
        }
        for name in names:
            rows[name] = [s.point[name] for s in specs]
        rows["status"] = [status_names.get(int(s), str(int(s))) for s in status]
        for m, out in enumerate(outputs):
            rows[out] = value[:, m]
        for m, out in enumerate(outputs):
            for j, name in enumerate(names):
                rows[f"d[{out}]/d[{name}]"] = der[j, :, m]
        frames.append(pd.DataFrame(rows))
        # per point: the seed mean (episodes are points x seeds, seeds innermost)
        ok = ok_ep.reshape(n_points, per).all(axis=1)
        v = np.where(ok_ep[:, None], value, 0.0).reshape(n_points, per, -1).mean(axis=1)
        dd = np.where(ok_ep[None, :, None], der, 0.0).reshape(len(names), n_points, per, -1).mean(axis=2)
        x = np.array([[p[name] for name in names] for p in plan.points], dtype=float)
        arrays[controller] = {
            "x": x,
            "value": v,
            "derivative": np.moveaxis(dd, 0, 1),  # (N, P, M)
            "ok": ok,
            "fail_rate": n_fail / len(specs),
        }
    return pd.concat(frames, ignore_index=True), arrays


def indices_table(
    config: StudyConfig, arrays: dict[str, dict[str, np.ndarray]], bootstrap: int = 100, seed: int = 1
) -> pd.DataFrame:
    """One row per (controller, output, parameter): nu, nu_conf, dgsm_bound, dgsm_bound_conf,
    var, fail_rate, n (:func:`mcengine.analysis.dgsm.dgsm` on the status-ok points)."""
    from mcengine.analysis.dgsm import dgsm

    d = config.design
    names, outputs = list(d.parameters), list(d.outputs)
    bounds = np.array([p.bounds for p in d.parameters.values()], dtype=float)
    rows = []
    for controller, a in arrays.items():
        ok = a["ok"]
        for m, out in enumerate(outputs):
            n = int(ok.sum())
            res = None
            if n >= 2:
                res = dgsm(a["derivative"][ok, :, m], a["value"][ok, m], bounds, bootstrap, seed, CONF_LEVEL)
            for j, name in enumerate(names):
                rows.append(
                    {
                        "controller": controller,
                        "output": out,
                        "parameter": name,
                        "nu": math.nan if res is None else float(res.nu[j]),
                        "nu_conf": math.nan if res is None else float(res.nu_conf[j]),
                        "dgsm_bound": math.nan if res is None else float(res.bound[j]),
                        "dgsm_bound_conf": math.nan if res is None else float(res.bound_conf[j]),
                        "var": math.nan if res is None else res.var,
                        "fail_rate": a["fail_rate"],
                        "n": n,
                    }
                )
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- text


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.3g}"


def summary_text(ind: pd.DataFrame, config: StudyConfig, bootstrap: int) -> str:
    d = config.design
    lines = [
        f"dgsm design, n = {d.n} points ({d.dgsm_sample}), noise {d.noise}, on_fail {d.on_fail}; "
        f"nu = E[(df/dx)^2] by forward-mode autodiff, bound = nu (b - a)^2 / (pi^2 Var f) >= ST; "
        f"± = {int(CONF_LEVEL * 100)} % bootstrap normal-approximation half-width ({bootstrap} resamples)"
    ]
    for (controller, output), g in ind.groupby(["controller", "output"], sort=False):
        g = g.set_index("parameter")
        head = (
            f"\n{controller} / {output}  (Var f {_fmt(g['var'].iloc[0])}, n {int(g['n'].iloc[0])}, "
            f"failure rate {g['fail_rate'].iloc[0]:.3g})"
        )
        lines.append(head)
        table = pd.DataFrame(index=g.index)
        table["nu"] = [f"{_fmt(v)} ± {_fmt(e)}" for v, e in zip(g["nu"], g["nu_conf"])]
        table["bound on ST"] = [f"{_fmt(v)} ± {_fmt(e)}" for v, e in zip(g["dgsm_bound"], g["dgsm_bound_conf"])]
        lines.append(table.to_string())
    return "\n".join(lines)


# --------------------------------------------------------------------------- command


def result_attrs(config: StudyConfig, wall_s: float) -> dict[str, Any]:
    import json

    from mcengine.results import outdir, provenance

    return {
        "mcengine.config": json.loads(provenance.config_json(config)),
        "mcengine.config_hash": provenance.config_hash(config),
        outdir.RESULT_HASH_KEY: outdir.result_hash(config),
        "mcengine.provenance": {
            **provenance.collect(config.backend, config),
            "finished_at": provenance.now(),
            "wall_s": wall_s,
        },
    }


def run_dgsm(
    config: StudyConfig,
    out: str | Path | None = None,
    quiet: bool = False,
    force: bool = False,
    *,
    bootstrap: int = 100,
    seed: int = 1,
    jacobian: Jacobian | None = None,
) -> pd.DataFrame:
    """Check (exit-2 ConfigError before any compute: the design, ``devices``, the output
    directory, and another config's results in it unless ``force``), differentiate every
    controller's points x seeds in one batch, write ``dgsm.parquet`` and
    ``_sensitivity/indices.parquet``, print the table; return the indices.
    ``jacobian``: a stand-in for :func:`mcengine.studies.derivatives.batch_jacobian`
    (same signature and result fields), for tests."""
    from mcengine.results import outdir
    from mcengine.results.store import write_table
    from mcengine.studies import preflight

    _design(config)
    if bootstrap < 2:
        raise ConfigError([Issue("--bootstrap", f"given {bootstrap}; the half-widths need at least 2 resamples")])
    issues = check(config)
    if issues:
        raise ConfigError(issues)
    target = common.out_target(config, out)
    preflight.check_runtime(config)
    outdir.check(target)
    digest = outdir.result_hash(config)
    for name in (POINTS_FILE, INDICES_FILE):
        outdir.check_owner(target.path / name, digest, force)
    with preflight.writing(config, target) as o:
        t0 = time.perf_counter()
        points, arrays = compute(config, quiet, jacobian)
        ind = indices_table(config, arrays, bootstrap, seed)
        points.insert(0, "study", config.study)
        attrs = result_attrs(config, time.perf_counter() - t0)
        points.attrs = attrs
        ind.attrs = {**attrs, "mcengine.dgsm": {"bootstrap": bootstrap, "seed": seed, "conf_level": CONF_LEVEL}}
        (o.path / INDICES_FILE).parent.mkdir(exist_ok=True)
        write_table(points, o.path / POINTS_FILE)
        write_table(ind, o.path / INDICES_FILE)
    print(summary_text(ind, config, bootstrap), flush=True)
    common.note(f"wrote {o.path / POINTS_FILE} and {o.path / INDICES_FILE}", quiet)
    return ind


def main(
    config: StudyConfig,
    out_dir: str | Path | None = None,
    quiet: bool = False,
    force: bool = False,
    bootstrap: int = 100,
    seed: int = 1,
) -> int:
    run_dgsm(config, out_dir, quiet, force, bootstrap=bootstrap, seed=seed)
    return 0


def is_dgsm(config: StudyConfig) -> bool:
    """Whether ``config`` is a dgsm design (what ``mcengine sensitivity CONFIG`` runs)."""
    return config.design is not None and config.design.method == "dgsm"
