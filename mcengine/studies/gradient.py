"""Local sensitivities by automatic differentiation: d(metric)/d(parameter) at a point.

``mcengine gradient CONFIG`` differentiates the smooth metrics (the RMS columns,
``reduce == "rms"``) of the batched rollout (:mod:`mcengine.rollout.batched`: MJX plant,
the batched QP differentiated at its answer by :mod:`mcengine.qp.implicit`, all inside one
``lax.scan``) with respect to the parameters of a
``gradient:`` section, at the config's point (its first grid point), for every seed of
``seeds`` at once, and checks every derivative against a central finite difference of
the same rollout. The pieces of the technique (the argument split, the secant, the
jitted forward / reverse functions) are :mod:`mcengine.studies.derivatives`'s, which also
differentiates a batch of episodes at different points (:func:`~mcengine.studies.derivatives.batch_jacobian`).

**How a parameter reaches the rollout.** The rollout is a function ``R(A)`` of its
argument pytree ``A = (model, ec, cc, carry, factors)``, which
:func:`mcengine.rollout.batched.prepare_group` builds from a :class:`Params` point
(MuJoCo's compiler for the MJX model, ``tick.episode_consts`` / ``family.consts`` /
``tick.initial`` for the rest). We build ``A`` at ``p``, ``p + h`` and ``p - h`` and
take the tangent of the construction as the central secant
``dA = (A(p + h) - A(p - h)) / 2h`` on its float leaves. For the leaves that are affine
in the parameter (noise standard deviations, KF variances, amplitudes, ...) this is the
exact derivative up to rounding; for leaves MuJoCo's C compiler derives nonlinearly
(e.g. ``body_invweight0`` from a mass, ``geom_solref`` from a stiffness) it is a
second-order finite difference of those leaves (error O(h^2)). The metric is then
differentiated *exactly* through the whole scan along ``dA``:
``dm/dp = J_R(A) dA``, where ``m = sqrt(sumsq/n) * scale`` of the final accumulator.

**Forward or reverse.** ``mode: auto`` picks forward mode (one ``jax.jvp`` along every
parameter's direction at once, vmapped: the primal once, each direction giving every seed's and
every output's derivative) when the parameter count P is at most seeds x outputs, else reverse
mode (one ``jax.vjp`` and a vmapped pull-back of the seeds x outputs unit cotangents, each
giving every parameter at once, contracted with the P tangents ``dA``, over the leaves each one
moves). Either passes the batched QP by its answer's own derivative at the active set
(:mod:`mcengine.qp.implicit`), not through the solver's loops. Forward mode needs no stored
trajectory (memory of one rollout's state and one tangent of it per parameter); reverse mode
stores the carry at the start of each of its √T checkpointed segments and one segment's
residuals (:func:`mcengine.rollout.batched.checkpointed`). MJX's pull-back is NaN on
``geom_solmix`` / ``geom_solimp`` (a 0 * inf in its mixing rule), so a parameter that moved
those leaves would get a NaN reverse-mode derivative, shown beside its FD (forward mode is
unaffected; ``auto`` picks forward whenever P <= seeds x outputs).

**The check.** The same compiled rollout is run at ``A(p +- h)`` and ``A(p +- 2h)``:
``fd = (m(p+h) - m(p-h)) / 2h`` and ``fd_2h`` likewise. A central difference's
truncation error is ``C h^2``, so ``|fd - fd_2h| / 3`` estimates the error of ``fd``
(``fd_err``); ``rel_diff = |derivative - fd| / |fd|`` is reported beside it. The FD is
the arbiter: a derivative far from it where ``fd_err`` is small points to a
non-smooth point (a contact or constraint switching inside the step).

**Step.** ``h = fd_step * |p|`` (``fd_step`` relative, default 1e-3), or
``h = fd_step`` in the parameter's own unit where ``p = 0``.

**Not differentiable, refused (exit 2):** peaks/maxima (``peak_*``: the derivative of a
max over ticks is the derivative of one tick, and jumps where the argmax moves),
ripple (max - min), counts, rates and time-above-budget (integer-valued: derivative 0
almost everywhere, the FD measures jumps), status; integer parameters and the keys
quantised to whole ticks (latencies, sensor rate); structural parameters (those that
change the compiled rollout: :func:`mcengine.rollout.batched.compile_key` differs at
``p`` and ``p(1 +- 2 fd_step)``) and parameters that change an integer leaf of the
rollout's arguments.
"""

from __future__ import annotations

import difflib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcengine import metrics
from mcengine.config.paths import with_param
from mcengine.config.schema import (
    _TICK_KEYS,
    LEAVES,
    ConfigError,
    GradientSpec,
    Issue,
    StudyConfig,
    _unknown_axis_message,
    describe_field,
    issues_from_validation_error,
)
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.studies import common
from mcengine.studies.derivatives import contract, directions, ints_differ, secants, step_of
from mcengine.studies.derivatives import diff_fns as _diff_fns
from mcengine.studies.derivatives import metric as _metric
from mcengine.studies.derivatives import param_value as _value
from mcengine.studies.derivatives import split as _split

__all__ = ["GRADIENT_FILE", "Problem", "check", "gradient_table", "main", "run_gradient", "step_of"]

GRADIENT_FILE = "gradient.parquet"

_WHY_NOT = {
    "peak_abs": "a peak is the max of |signal| over ticks: its derivative is that of one tick and jumps "
    "where the argmax tick moves",
    "max": "a maximum over ticks: its derivative is that of one tick and jumps where the argmax tick moves",
    "ripple": "a ripple is max - min over ticks: derivatives of two ticks that jump where they move",
    "time_above_budget": "a count of ticks above a budget is integer-valued (derivative 0 almost everywhere)",
    "count": "a count is integer-valued (derivative 0 almost everywhere)",
    "rate": "a rate of a boolean is piecewise constant (derivative 0 almost everywhere)",
}


# --------------------------------------------------------------------------- checks


def _spec(config: StudyConfig) -> GradientSpec:
    return common.section(config, "gradient", "parameters, outputs, fd_step")


def check(config: StudyConfig) -> list[Issue]:
    """Every problem of the ``gradient:`` section at the config's point (dotted paths)."""
    from pydantic import ValidationError

    from mcengine.config.plan import make_plan
    from mcengine.control import registry
    from mcengine.studies.preflight import compile_key

    g = _spec(config)
    issues: list[Issue] = []
    if config.dtype != "float64":
        issues.append(
            Issue(
                "dtype",
                f"given {config.dtype!r}: derivatives and their finite-difference check need "
                "float64 (a float32 central difference at fd_step is rounding noise)",
            )
        )
    if config.controller.solver == "osqp":
        issues.append(
            Issue(
                "controller.solver",
                "osqp is the CPU reference solver and is not differentiable; "
                "gradients run through the batched path's admm (or unconstrained)",
            )
        )
        return issues  # the parameters' checks build the batched path's compile key, which refuses osqp
    params = make_plan(config).params[0]
    seen: set[str] = set()
    for i, path in enumerate(g.parameters):
        where = f"gradient.parameters[{i}]"
        if path in seen:
            issues.append(Issue(where, f"`{path}` is listed twice"))
            continue
        seen.add(path)
        leaf = LEAVES.get(path)
        if leaf is None:
            issues.append(Issue(where, _unknown_axis_message(path).replace("unknown grid axis", "unknown parameter")))
            continue
        ann = leaf.info.annotation
        if ann is int:
            issues.append(Issue(where, f"`{path}` is an integer key: it has no derivative"))
            continue
        if ann is not float:
            issues.append(Issue(where, f"`{path}` is {describe_field(leaf.info, path)}: not a number, no derivative"))
            continue
        if path in _TICK_KEYS or path == "plant.timestep_s":
            issues.append(
                Issue(
                    where,
                    f"`{path}` is quantised to whole ticks (or sets the tick): the rollout is "
                    "piecewise constant in it, no derivative",
                )
            )
            continue
        p = float(
            getattr(params, leaf.name) if leaf.section is None else getattr(getattr(params, leaf.section), leaf.name)
        )
        h = step_of(p, g.fd_step)
        bad = False
        for k in (-2, -1, 1, 2):
            try:
                q = with_param(params, {path: p + k * h})
            except ValidationError as err:
                why = "; ".join(str(e) for e in issues_from_validation_error(err))
                issues.append(
                    Issue(
                        where,
                        f"`{path}` = {p:g}: the difference point {p + k * h:g} (p {'+-'[k < 0]} "
                        f"{abs(k)}h, h = {h:g}) is invalid: {why}; a central difference needs both "
                        "sides (move the point inside the range, or lower gradient.fd_step)",
                    )
                )
                bad = True
                break
            key = compile_key()
            differ = [c for c in config.controllers if key(q, c) != key(params, c)]
            if differ:
                issues.append(
                    Issue(
                        where,
                        f"`{path}` is structural for {', '.join(differ)}: it changes the compiled "
                        "rollout (controller matrices, model layout, step count, ...), so the rollout is "
                        "not one differentiable function of it",
                    )
                )
                bad = True
                break
        if bad:
            continue

    hover = params.task.hover_only
    dofs = sorted({registry.get(c, params.plant.dof).dof for c in config.controllers})
    seen = set()
    for i, name in enumerate(g.outputs):
        where = f"gradient.outputs[{i}]"
        if name in seen:
            issues.append(Issue(where, f"output {name!r} is listed twice"))
            continue
        seen.add(name)
        if name in ("status", "t_fail_s", "failed"):
            issues.append(Issue(where, f"{name!r} is not differentiable: the status is discrete"))
            continue
        for dof in dofs:
            m = _metric(name, dof, hover)
            if m is None:
                cols = metrics.metric_columns(dof, hover)
                close = difflib.get_close_matches(name, cols, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                smooth = [c for c in cols if _metric(c, dof, hover).reduce == "rms"]
                issues.append(
                    Issue(
                        where,
                        f"{name!r} is not a metric of the {dof}-DOF controllers{hint}; "
                        f"differentiable {dof}-DOF metrics: {', '.join(smooth)}",
                    )
                )
                break
            if m.reduce != "rms":
                issues.append(
                    Issue(
                        where,
                        f"{name!r} is not differentiable: {_WHY_NOT[m.reduce]}; differentiable "
                        "metrics are the RMS columns (rms_*)",
                    )
                )
                break
            if m.window != "all":
                start = getattr(params.task, f"{m.window}_window_s")[0]
                if params.duration_s <= start:
                    issues.append(
                        Issue(
                            where,
                            f"{name!r} is measured in the {m.window} window, which starts at "
                            f"task.{m.window}_window_s[0] = {start:g} s, after duration_s = "
                            f"{params.duration_s:g} s",
                        )
                    )
                    break
    return issues


# --------------------------------------------------------------------------- the derivatives


@dataclass(frozen=True)
class Problem:
    """One controller at one point: what to differentiate."""

    controller: str
    params: Params
    seeds: tuple[int, ...]
    parameters: tuple[str, ...]
    outputs: tuple[str, ...]
    fd_step: float = 1e-3
    mode: str = "auto"


def _prepare(problem: Problem, params: Params):
    from mcengine.rollout.batched import prepare_group

    specs = [EpisodeSpec(i, problem.controller, s, params, {}) for i, s in enumerate(problem.seeds)]
    prep = prepare_group(specs, params)
    if [s.seed for s in prep.specs] != list(problem.seeds):
        raise RuntimeError("prepare_group reordered the seeds of one point")
    return prep


def _metric_key(problem: Problem) -> tuple:
    p = problem.params
    return tuple(problem.outputs), p.plant.dof, p.task.hover_only


def _check_ints(problem: Problem, path: str, ints0, ints1, sign: str):
    if ints_differ(ints0, ints1):
        raise ConfigError(
            [
                Issue(
                    f"gradient.parameters[{problem.parameters.index(path)}]",
                    f"`{path}` changes an integer argument of the rollout at p {sign} h (a tick "
                    "count, an index, a seed): it is piecewise constant there, no derivative",
                )
            ]
        )


def differentiate(problem: Problem, quiet: bool = True) -> dict[str, Any]:
    """Derivatives of every (parameter, output), per seed, and their central FD checks.

    Returns a dict of arrays: ``value`` (B, M) at p, ``derivative`` (P, B, M),
    ``fd`` and ``fd_2h`` (P, B, M), ``p`` and ``h`` (P,), ``mode``."""
    from mcengine.rollout.precision import float64

    return float64(_differentiate)(problem, quiet)


_note = common.note


def _differentiate(problem: Problem, quiet: bool) -> dict[str, Any]:
    t0 = time.perf_counter()
    base = _prepare(problem, problem.params)
    flt0, ints0, layout = _split(base.args)
    rollout = base.fn.fn  # the jitted scan (float64 here)
    primal, forward, reverse = _diff_fns(rollout, _metric_key(problem), layout)
    P, B, M = len(problem.parameters), len(problem.seeds), len(problem.outputs)
    ps = np.array([_value(problem.params, x) for x in problem.parameters])
    hs = np.array([step_of(p, problem.fd_step) for p in ps])
    # tangents of the construction (central secant of the argument pytree) and the FD values
    tangents, fd, fd2 = [], np.zeros((P, B, M)), np.zeros((P, B, M))
    y0, st0 = (np.asarray(a) for a in primal(flt0, ints0))
    bad = [(problem.params, y0, st0)]
    for j, path in enumerate(problem.parameters):
        ys = {}
        for k in (-2, -1, 1, 2):
            prep = _prepare(problem, with_param(problem.params, {path: ps[j] + k * hs[j]}))
            flt, ints, lay = _split(prep.args)
            if lay != layout:
                raise ConfigError(
                    [
                        Issue(
                            f"gradient.parameters[{j}]",
                            f"`{path}` changes the rollout's argument layout: structural, no derivative",
                        )
                    ]
                )
            _check_ints(problem, path, ints0, ints, "+-"[k < 0])
            y, st = (np.asarray(a) for a in primal(flt, ints))
            ys[k] = y
            bad.append((path, k, st))
            if k == -1:
                flt_m = flt
            if k == 1:
                tangents.append(secants(flt, flt_m, 2 * hs[j]))
        fd[j] = (ys[1] - ys[-1]) / (2 * hs[j])
        fd2[j] = (ys[2] - ys[-2]) / (4 * hs[j])
    failed = [b for b in bad[1:] if np.any(b[2] != 0)]
    if np.any(st0 != 0) or failed:
        raise RuntimeError(
            "an episode failed (status != ok) at the point or at a difference point "
            f"{[(b[0], b[1]) for b in failed]}: the metrics are not differentiable through a failure"
        )
    _note(
        f"values and finite differences: {(2 * 2 * P + 1)} batched rollouts of {B} seeds in "
        f"{time.perf_counter() - t0:.1f} s",
        quiet,
    )
    t1 = time.perf_counter()
    mode = problem.mode
    if mode == "auto":
        mode = "forward" if P <= B * M else "reverse"
    der = np.zeros((P, B, M))
    if mode == "forward":  # every parameter's direction in one pass
        y, st, dy = forward(flt0, ints0, directions(tangents))
        der[:] = np.asarray(dy)
    else:
        y, st, g = reverse(flt0, ints0)
        for j, dflt in enumerate(tangents):
            der[j] = contract(g, dflt, B, M)
    _note(f"{mode}-mode derivatives in {time.perf_counter() - t1:.1f} s", quiet)
    return {"value": y0, "derivative": der, "fd": fd, "fd_2h": fd2, "p": ps, "h": hs, "mode": mode}


def gradient_table(problem: Problem, res: dict[str, Any]) -> pd.DataFrame:
    """One row per (parameter, output): the seed-mean derivative beside its FD check."""
    rows = []
    for j, path in enumerate(problem.parameters):
        for m, out in enumerate(problem.outputs):
            d = res["derivative"][j, :, m]
            fd = res["fd"][j, :, m]
            fd2 = res["fd_2h"][j, :, m]
            dm, fdm = float(d.mean()), float(fd.mean())
            rows.append(
                {
                    "controller": problem.controller,
                    "parameter": path,
                    "output": out,
                    "p": float(res["p"][j]),
                    "h": float(res["h"][j]),
                    "value": float(res["value"][:, m].mean()),
                    "derivative": dm,
                    "fd": fdm,
                    "fd_2h": float(fd2.mean()),
                    "fd_err": abs(fdm - float(fd2.mean())) / 3.0,
                    "rel_diff": abs(dm - fdm) / abs(fdm) if fdm != 0 else (0.0 if dm == 0 else float("inf")),
                    "seed_mean": dm,
                    "seed_std": float(d.std(ddof=1)) if len(d) > 1 else float("nan"),
                    "seeds": len(d),
                    "per_seed": [float(x) for x in d],
                    "per_seed_fd": [float(x) for x in fd],
                    "mode": res["mode"],
                }
            )
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- driver


def problems(config: StudyConfig) -> list[Problem]:
    from mcengine.config.plan import make_plan

    g = _spec(config)
    params = make_plan(config).params[0]
    return [
        Problem(c, params, tuple(config.seeds.values), tuple(g.parameters), tuple(g.outputs), g.fd_step, g.mode)
        for c in config.controllers
    ]


def default_out_dir(config: StudyConfig, out: str | Path | None = None) -> Path:
    """``out`` argument > ``out:`` config key > ``results/<study>/`` (an empty one is refused)."""
    return out_target(config, out).path


def out_target(config: StudyConfig, out: str | Path | None = None):
    """The output directory and how it was named (:func:`mcengine.studies.common.out_target`)."""
    return common.out_target(config, out)


def result_attrs(config: StudyConfig, wall_s: float) -> dict[str, Any]:
    """What gradient.parquet carries (``pd.read_parquet(f).attrs``): the resolved config with
    its ``gradient`` section, the result hash (so a rerun of another config into the
    directory is refused, :func:`mcengine.results.outdir.check_owner`), provenance."""
    import json

    from mcengine.results import outdir, provenance

    cfg = json.loads(provenance.config_json(config))
    cfg["gradient"] = _spec(config).model_dump(mode="python")  # left out of the dump (and the hash) of a sweep
    return {
        "mcengine.config": cfg,
        "mcengine.config_hash": provenance.config_hash(config),
        outdir.RESULT_HASH_KEY: outdir.result_hash(config, "gradient"),
        "mcengine.provenance": {
            **provenance.collect(config.backend, config),
            "finished_at": provenance.now(),
            "wall_s": wall_s,
        },
    }


def run_gradient(
    config: StudyConfig, out: str | Path | None = None, quiet: bool = False, force: bool = False
) -> pd.DataFrame:
    """Check (exit-2 errors before any compute: the ``gradient:`` section, ``devices``, the
    output directory, created and probe-written now, and another config's gradient.parquet
    in it unless ``force``), differentiate, print, write gradient.parquet."""
    from mcengine.results import outdir
    from mcengine.results.store import write_table
    from mcengine.studies import preflight

    _spec(config)
    issues = check(config)
    if issues:
        raise ConfigError(issues)
    target = out_target(config, out)
    preflight.check_runtime(config)
    outdir.check(target)
    outdir.check_owner(target.path / GRADIENT_FILE, outdir.result_hash(config, "gradient"), force)
    with preflight.writing(config, target) as o:
        t0 = time.perf_counter()
        frames = []
        for pb in problems(config):
            _note(
                f"{pb.controller}: d({', '.join(pb.outputs)}) / d({', '.join(pb.parameters)}) over "
                f"{len(pb.seeds)} seeds",
                quiet,
            )
            frames.append(gradient_table(pb, differentiate(pb, quiet)))
        df = pd.concat(frames, ignore_index=True)
        df.insert(0, "study", config.study)
        df.attrs = result_attrs(config, time.perf_counter() - t0)
        path = write_table(df, o.path / GRADIENT_FILE)
    print(summary_text(df))
    print(f"wrote {path}")
    return df


def summary_text(df: pd.DataFrame) -> str:
    cols = [
        "controller",
        "parameter",
        "output",
        "p",
        "value",
        "derivative",
        "fd",
        "fd_err",
        "rel_diff",
        "seed_mean",
        "seed_std",
    ]
    return common.table_text(df, cols)


def main(config: StudyConfig, out_dir: str | Path | None = None, quiet: bool = False, force: bool = False) -> int:
    run_gradient(config, out_dir, quiet, force)
    return 0
