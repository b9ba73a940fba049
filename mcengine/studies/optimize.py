"""Robust tuning and calibration: optimise a statistic over a batch of closed-loop episodes.

``mcengine optimize CONFIG`` searches the ``optimize.variables`` at the config's point for
the lowest objective over a fixed set of scenario episodes of every listed controller
(``optimize.scenarios``: ``n`` sampled points of the scenario parameters, Latin hypercube
or scrambled Sobol' from scipy.stats.qmc, times every seed; drawn once, so every candidate
sees the same noise and the same plants: common random numbers, and the objective is a
deterministic function of the variables). Several ``controllers:`` run side by side: each
candidate's episodes are controllers x points x seeds, one batched rollout (method
``gradient``: one :func:`~mcengine.studies.derivatives.batch_jacobian` per controller,
each controller being its own compiled program).

**Objective.** A weighted sum of terms, each linear in the episode values at the current
point (:func:`stat_weights`): the mean, the empirical quantile (linear interpolation of
two order statistics), CVaR_alpha (the mean of the worst ``1 - alpha`` of the episodes,
the boundary episode weighted by its fraction) or the maximum (the argmax episode); or a
calibration loss of the scenario means against target values (``targets``: {metric:
value}, the mean over every episode; or a table {controller: {metric: value}}, each cell
the mean over its controller's episodes). A metric term's statistic and a constraint pool
every controller's episodes. A failed episode (status
!= ok) has no metrics; it counts at the worst value of the candidate's ok episodes (with
no derivative) and is the ``failed`` constraint's business.

**Constraints** ``stat <= max`` by a quadratic penalty ``penalty * sum max(0, g)^2`` on the
normalised violation ``g = stat / max - 1`` (``stat - max`` where ``max <= 0``; the failure
rate itself for ``failed``). A fixed penalty keeps the objective one stationary function of
the variables, which CMA-ES's ranking and Adam's moment estimates assume, and makes a
resumed run the same run; an augmented Lagrangian would move its multipliers between
iterations. The reported best point is the best *feasible* evaluated candidate (every
constraint met exactly), so the penalty's slight infeasibility at its minimum never
reaches ``best.yaml``.

**Methods.** ``gradient``: optax's Adam (step ``learning_rate`` decayed along a cosine to a
tenth of it over the iterations) on an unbounded variable ``z`` per variable,
``x = lo + (hi - lo) sigmoid(z)`` (in log space for ``log: true``); the derivatives of
every episode come from :func:`mcengine.studies.derivatives.batch_jacobian` (forward mode
through one batched rollout of all starts' episodes), chained through the statistics'
weights, the penalty and the transform on the host. The failure rate is piecewise
constant: its penalty has no derivative, it only decides feasibility. ``cmaes``: CMA-ES
(the ``cmaes`` package, ask/tell) in the unit box of the bounds, each generation's
population x scenarios as one batched rollout (:func:`mcengine.rollout.run_episodes`).

**Resume.** After every iteration the table of evaluated candidates and the optimiser's
state are written atomically (``iterations.parquet``, ``state.pkl``); a rerun of the same
config continues after the last completed iteration and ends with the same table.
"""

from __future__ import annotations

import math
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcengine.collector import while_paused
from mcengine.config.load import mapping_overrides
from mcengine.config.optimize import OptimizeSpec, cell_name
from mcengine.config.paths import LEAVES, with_param
from mcengine.config.schema import _TICK_KEYS, ConfigError, Issue, StudyConfig
from mcengine.episode import EpisodeSpec
from mcengine.memo import Bounded
from mcengine.params import Params
from mcengine.studies import common

__all__ = [
    "BEST_FILE",
    "FIGURE_FILE",
    "ITERATIONS_FILE",
    "RESCORE_FILE",
    "STATE_FILE",
    "check",
    "main",
    "run_optimize",
    "scenario_points",
    "stat_weights",
]

ITERATIONS_FILE = "iterations.parquet"
STATE_FILE = "state.pkl"
BEST_FILE = "best.yaml"
FIGURE_FILE = "convergence.png"
RESCORE_FILE = "rescore.parquet"

_note = common.note


def _spec(config: StudyConfig) -> OptimizeSpec:
    return common.section(config, "optimize", "variables, scenarios, objective, method")


# --------------------------------------------------------------------------- checks


def _is_floaty(path: str) -> bool:
    import types
    import typing

    ann = LEAVES[path].info.annotation
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(ann) if a is not type(None)]
        ann = rest[0] if len(rest) == 1 else None
    return ann is float


def check(config: StudyConfig) -> list[Issue]:
    """What the schema cannot see (dotted paths): one controller, dtype and solver for
    derivatives, tick-quantised variables, structural variables and scenario parameters,
    smooth metrics for ``method: gradient``."""
    from mcengine import metrics
    from mcengine.config.plan import make_plan
    from mcengine.studies.derivatives import metric
    from mcengine.studies.preflight import compile_key

    o = _spec(config)
    issues: list[Issue] = []
    if config.backend == "ray":
        issues.append(Issue("backend", "optimize runs on jax (batched) or cpu, not ray"))
    grad = o.method == "gradient"
    if grad and config.dtype != "float64":
        issues.append(Issue("dtype", f"given {config.dtype!r}: method gradient needs float64 derivatives"))
    if grad and config.controller.solver == "osqp":
        issues.append(Issue("controller.solver", "osqp is not differentiable; method gradient runs admm"))
    if grad and config.backend != "jax":
        issues.append(Issue("backend", "method gradient differentiates the batched rollout: backend jax"))
    if issues:
        return issues
    params = make_plan(config).params[0]
    key = compile_key()
    k0 = {c: key(params, c) for c in config.controllers}
    for kind, items in (("variables", o.variables), ("scenarios.parameters", o.scenarios.parameters)):
        for path, v in items.items():
            where = f"optimize.{kind}.{path}"
            if not _is_floaty(path):
                issues.append(Issue(where, f"`{path}` is not a float key"))
                continue
            lo, hi = v.bounds
            values = (lo, hi, 0.5 * (lo + hi))
            if path in _TICK_KEYS and kind == "scenarios.parameters":
                # a scenario parameter is drawn, never differentiated: a quantised one (a true
                # latency) is a scenario like any other, drawn on its levels (`step`)
                if v.step is None:
                    issues.append(
                        Issue(
                            where,
                            f"`{path}` is quantised to whole ticks: give it a `step` of whole ticks, "
                            f"e.g. {{bounds: [{lo:g}, {hi:g}], step: 1.0}}",
                        )
                    )
                    continue
                n = _levels(lo, hi, v.step)
                values = tuple(lo + k * v.step for k in sorted({0, 1, n - 1}) if k < n)
            elif path in _TICK_KEYS or path == "plant.timestep_s":
                issues.append(Issue(where, f"`{path}` is quantised to whole ticks: the rollout is piecewise constant"))
                continue
            for x in values:
                try:
                    q = with_param(params, {path: x})
                except Exception as err:  # noqa: BLE001 - a cross-section check (reported, not raised)
                    issues.append(Issue(where, f"`{path}` = {x:g} is invalid at the config's point: {err}"))
                    break
                changed = [c for c in config.controllers if key(q, c) != k0[c]]
                if changed:
                    controller = changed[0]
                    issues.append(
                        Issue(
                            where,
                            f"`{path}` is structural for {controller}: it changes the compiled rollout "
                            "(controller matrices, model layout, ...), so every value would compile its own "
                            "program and (method gradient) has no derivative",
                        )
                    )
                    break
    if grad:
        dof, hover = params.plant.dof, params.task.hover_only
        names = [(f"optimize.objective[{i}].metric", t.metric) for i, t in enumerate(o.objective) if t.metric]
        names += [
            (f"optimize.objective[{i}].targets.{cell_name(c, m)}", m)
            for i, t in enumerate(o.objective)
            for c, m, _ in t.cells
        ]
        for where, name in names:
            m = metric(name, dof, hover)
            if m is not None and m.reduce != "rms":
                issues.append(
                    Issue(where, f"{name!r} is not smooth ({m.reduce}): method gradient needs an rms_* metric")
                )
    windows = {m.name: m.window for m in metrics.METRICS}
    named = [(f"optimize.objective[{i}].metric", t.metric) for i, t in enumerate(o.objective) if t.metric]
    named += [(f"optimize.constraints[{i}].metric", c.metric) for i, c in enumerate(o.constraints)]
    for where, name in named:
        w = windows.get(name, "all")
        if w != "all" and params.duration_s <= getattr(params.task, f"{w}_window_s")[0]:
            issues.append(Issue(where, f"{name!r} is measured in the {w} window, which starts after duration_s"))
    return issues


# --------------------------------------------------------------------------- scenarios


def _levels(lo: float, hi: float, step: float) -> int:
    """How many levels ``lo + k * step`` a quantised parameter has within its bounds."""
    return int(math.floor((hi - lo) / step + 1e-9)) + 1


def scenario_points(parameters, n: int, method: str, seed: int) -> list[dict[str, float]]:
    """``n`` points of ``parameters`` ({path: DesignParameter}) from scipy.stats.qmc (Latin
    hypercube or scrambled Sobol'), mapped to the bounds (``step``: quantised to its levels,
    as :mod:`mcengine.config.design` does); no parameters: one empty point."""
    from scipy.stats import qmc

    if not parameters:
        return [{}]
    d = len(parameters)
    sampler = qmc.LatinHypercube(d=d, seed=seed) if method == "latin" else qmc.Sobol(d=d, scramble=True, seed=seed)
    u = sampler.random(n)
    out = []
    for row in u:
        pt = {}
        for x, (path, p) in zip(row, parameters.items()):
            lo, hi = p.bounds
            if p.step is None:
                pt[path] = float(lo + x * (hi - lo))
            else:
                levels = _levels(lo, hi, p.step)
                pt[path] = float(lo + min(math.floor(x * levels), levels - 1) * p.step)
        out.append(pt)
    return out


@dataclass(frozen=True)
class Scenarios:
    points: tuple[dict[str, float], ...]
    seeds: tuple[int, ...]
    # the points' sections as validated for earlier candidates (with_param's ``kept``): a
    # candidate that leaves a point's section as it was shares that instance, and with it
    # the set-up values kept for it (mcengine.memo)
    sections: Bounded = field(default_factory=lambda: Bounded(1 << 15), compare=False, repr=False)

    @property
    def size(self) -> int:
        return len(self.points) * len(self.seeds)


def _scenarios(o: OptimizeSpec, fresh: bool = False) -> Scenarios:
    s = o.scenarios
    if not fresh:
        pts = scenario_points(s.parameters, s.n, s.method, s.seed)
        seeds = range(s.seeds.start, s.seeds.start + s.seeds.count)
    else:
        f = o.fresh
        pts = scenario_points(s.parameters, f.n or s.n, s.method, f.seed)
        seeds = range(f.seeds.start, f.seeds.start + f.seeds.count)
    return Scenarios(tuple(pts), tuple(seeds))


@while_paused
def candidate_specs(base: Params, controllers, x: dict[str, float], sc: Scenarios, first_id: int = 0):
    """The episodes of candidate ``x`` ({variable: value}) over ``sc`` for each of
    ``controllers`` (a name or a sequence): controller-major, then points, seeds inside."""
    params = with_param(base, x)
    pts = [with_param(params, pt, sc.sections) if pt else params for pt in sc.points]
    specs = []
    for controller in [controllers] if isinstance(controllers, str) else controllers:
        for p in pts:
            for seed in sc.seeds:
                specs.append(EpisodeSpec(first_id + len(specs), controller, seed, p, {}))
    return specs


# --------------------------------------------------------------------------- statistics


def stat_weights(values: np.ndarray, stat: str, level: float | None) -> np.ndarray:
    """Weights ``w`` (sum 1) with ``stat(values) = w @ values`` at these values; ``w`` is
    the statistic's (sub)gradient with respect to the values."""
    v = np.asarray(values, float)
    E = len(v)
    w = np.zeros(E)
    if stat == "mean":
        w[:] = 1.0 / E
    elif stat == "max":
        w[int(np.argmax(v))] = 1.0
    elif stat == "quantile":  # numpy's default (linear) quantile
        order = np.argsort(v, kind="stable")
        pos = level * (E - 1)
        i = int(math.floor(pos))
        f = pos - i
        w[order[i]] += 1 - f
        if f > 0:
            w[order[i + 1]] += f
    elif stat == "cvar":  # the mean of the worst (1 - level) E episodes, the boundary one by its fraction
        order = np.argsort(-v, kind="stable")
        mass = (1 - level) * E
        for i in order:
            take = min(1.0, mass)
            if take <= 0:
                break
            w[i] = take
            mass -= take
        w /= w.sum()
    else:
        raise ValueError(f"unknown stat {stat!r}")
    return w


@dataclass
class Score:
    objective: float
    terms: dict[str, float]
    constraints: dict[str, float]
    feasible: bool
    grad_x: np.ndarray | None  # d objective / d variable (None: not computed)
    cells: dict[str, float] = None  # target cell -> its scenario mean (cell_name)


def _filled(values: np.ndarray, ok: np.ndarray, deriv: np.ndarray | None):
    """Failed episodes at the worst ok value, with no derivative."""
    v = np.array(values, float)
    worst = np.nanmax(v[ok]) if ok.any() else np.nan
    v[~ok] = worst
    d = None
    if deriv is not None:
        d = np.where(ok[None, :], np.nan_to_num(deriv), 0.0)
    return v, d


def score(
    o: OptimizeSpec,
    values: dict[str, np.ndarray],
    ok: np.ndarray,
    deriv: dict[str, np.ndarray] | None = None,
    controllers: np.ndarray | None = None,
) -> Score:
    """Objective, its terms, the constraints and (``deriv``: {metric: (P, E)}) its gradient.
    ``controllers``: each episode's controller (a target table's cell is the mean over its
    controller's episodes); None: one controller."""
    P = None if deriv is None else next(iter(deriv.values())).shape[0]
    grad = None if P is None else np.zeros(P)
    total, terms, cons, cells = 0.0, {}, {}, {}

    def vd(name, controller=None):
        sel = slice(None) if controller is None else np.asarray(controllers) == controller
        if controller is not None and not sel.any():
            raise ValueError(f"no episode of controller {controller!r} among the candidate's episodes")
        d = None if deriv is None or name not in deriv else deriv[name][:, sel]
        return _filled(values[name][sel], ok[sel], d)

    for t in o.objective:
        if t.metric is not None:
            v, d = vd(t.metric)
            w = stat_weights(v, t.stat, t.level)
            val = float(w @ v)
            if grad is not None and d is not None:
                grad += t.weight * (d @ w)
        else:
            val = 0.0
            for ctrl, name, target in t.cells:
                v, d = vd(name, ctrl)
                m = float(v.mean())
                cells[cell_name(ctrl, name)] = m
                if t.loss == "sq_log_ratio":
                    r = math.log(m / target)
                    val += r * r
                    dm = 2 * r / m
                else:
                    r = (m - target) / target
                    val += r * r
                    dm = 2 * r / target
                if grad is not None and d is not None:
                    grad += t.weight * dm * d.mean(axis=1)
        terms[t.name] = val
        total += t.weight * val
    feasible = True
    for c in o.constraints:
        if c.metric == "failed":
            val, dval = float(1.0 - ok.mean()), None
        else:
            v, d = vd(c.metric)
            w = stat_weights(v, c.stat, c.level)
            val = float(w @ v)
            dval = None if d is None else d @ w
        cons[c.name] = val
        if c.max > 0:
            g, scale = val / c.max - 1.0, 1.0 / c.max
        else:
            g, scale = val - c.max, 1.0
        if not val <= c.max:
            feasible = False
        if g > 0:
            total += o.penalty * g * g
            if grad is not None and dval is not None:
                grad += o.penalty * 2 * g * scale * dval
    if not math.isfinite(total):
        total, feasible = math.inf, False
    return Score(total, terms, cons, feasible, grad, cells)


# --------------------------------------------------------------------------- variables and transforms


class Box:
    """The variables' bounds: ``x = lo + (hi - lo) y`` for the unit-box coordinate ``y``
    (in log space for ``log``), ``y = sigmoid(z)`` for the unbounded ``z``."""

    def __init__(self, o: OptimizeSpec):
        self.paths = list(o.variables)
        self.log = np.array([v.log for v in o.variables.values()])
        lo = np.array([v.bounds[0] for v in o.variables.values()], float)
        hi = np.array([v.bounds[1] for v in o.variables.values()], float)
        self.a = np.where(self.log, np.log(np.where(self.log, lo, 1.0)), lo)
        self.b = np.where(self.log, np.log(np.where(self.log, hi, 1.0)), hi)

    def x_of_y(self, y):
        u = self.a + (self.b - self.a) * np.asarray(y, float)
        return np.where(self.log, np.exp(u), u)

    def y_of_x(self, x):
        x = np.asarray(x, float)
        u = np.where(self.log, np.log(np.where(self.log, x, 1.0)), x)
        return (u - self.a) / (self.b - self.a)

    def x_of_z(self, z):
        return self.x_of_y(1.0 / (1.0 + np.exp(-np.asarray(z, float))))

    def z_of_x(self, x):
        y = np.clip(self.y_of_x(x), 1e-12, 1 - 1e-12)
        return np.log(y / (1 - y))

    def dx_dz(self, z):
        y = 1.0 / (1.0 + np.exp(-np.asarray(z, float)))
        du = (self.b - self.a) * y * (1 - y)
        return np.where(self.log, self.x_of_z(z) * du, du)

    def point(self, x) -> dict[str, float]:
        return {p: float(v) for p, v in zip(self.paths, x)}


# --------------------------------------------------------------------------- evaluation


def _metric_names(o: OptimizeSpec) -> list[str]:
    names = [t.metric for t in o.objective if t.metric] + [m for t in o.objective for _, m, _ in t.cells]
    names += [c.metric for c in o.constraints if c.metric != "failed"]
    return list(dict.fromkeys(names))


def _evaluate_rows(config, o, xs: list[np.ndarray], box: Box, sc: Scenarios) -> list[Score]:
    """Scores of candidates ``xs``, all their episodes in one :func:`run_episodes` call."""
    base, controllers = _base(config), list(config.controllers)
    specs = []
    for x in xs:
        specs += candidate_specs(base, controllers, box.point(x), sc, len(specs))
    with _shapes(config, o, base, sc):
        rows = common.default_runner(specs, config.backend)
    names = _metric_names(o)
    E = len(controllers) * sc.size
    ctrl = np.array([s.controller for s in specs[:E]])
    out = []
    for i in range(len(xs)):
        part = rows[i * E : (i + 1) * E]
        ok = np.array([r["status"] == "ok" for r in part])
        values = {n: np.array([r[n] if r.get(n) is not None else np.nan for r in part], float) for n in names}
        out.append(score(o, values, ok, controllers=ctrl))
    return out


def _population(o: OptimizeSpec) -> int:
    """CMA-ES's population: ``optimize.population``, else the usual 4 + floor(3 ln d) (the
    ``cmaes`` package's own default), given to it explicitly so the batch shapes agree."""
    return o.population or 4 + math.floor(3 * math.log(len(o.variables)))


def _shapes(config, o: OptimizeSpec, base: Params, sc: Scenarios):
    """method cmaes on jax: every batch padded to a generation's shape per controller (the
    population's episodes, a Shared set per candidate and point), so the rescoring of two
    candidates runs the generations' compiled programs instead of compiling its own."""
    import contextlib

    if o.method != "cmaes" or config.backend != "jax":
        return contextlib.nullcontext()
    from mcengine.rollout import batched

    pop = _population(o)
    shape = batched.BatchShape(rows=pop * sc.size, shared=pop * len(sc.points))
    try:
        shapes = {batched.compile_key(base, c): shape for c in config.controllers}
    except Exception:  # noqa: BLE001 - a point the runner rejects reports itself there
        return contextlib.nullcontext()
    return batched.options(shapes=shapes)


def _evaluate_jacobian(config, o, xs: list[np.ndarray], box: Box, sc: Scenarios, zs) -> list[Score]:
    """Scores and gradients (d objective / d z) of candidates ``xs``, one batch_jacobian."""
    from mcengine.studies.derivatives import batch_jacobian

    base, controllers = _base(config), list(config.controllers)
    specs = []
    for x in xs:
        specs += candidate_specs(base, controllers, box.point(x), sc, len(specs))
    names = _metric_names(o)
    # one batch_jacobian per controller (each controller's episodes share one compiled rollout)
    E, P, M = len(specs), len(box.paths), len(names)
    value, status, derivative = np.zeros((E, M)), np.zeros(E, dtype=int), np.zeros((P, E, M))
    ctrl_all = np.array([s.controller for s in specs])
    for c in controllers:
        idx = np.flatnonzero(ctrl_all == c)
        jac = batch_jacobian([specs[j] for j in idx], box.paths, names, o.fd_step)
        value[idx], status[idx], derivative[:, idx] = jac.value, jac.status, jac.derivative
    n = len(controllers) * sc.size
    out = []
    for i, z in enumerate(zs):
        sl = slice(i * n, (i + 1) * n)
        ok = status[sl] == 0
        values = {nm: value[sl, m] for m, nm in enumerate(names)}
        deriv = {nm: derivative[:, sl, m] for m, nm in enumerate(names)}
        s = score(o, values, ok, deriv, controllers=ctrl_all[sl])
        s.grad_x = s.grad_x * box.dx_dz(z)  # chain rule to the unbounded variable
        out.append(s)
    return out


_BASE: list = [None, None]  # (config, its point): the last config's, built once per run


def _base(config: StudyConfig) -> Params:
    """The config's point (its Params; the start of every variable)."""
    from mcengine.config.plan import make_plan

    if _BASE[0] is not config:
        _BASE[:] = [config, make_plan(config).params[0]]
    return _BASE[1]


def _row(iteration: int, candidate: int, box: Box, x, s: Score, wall: float) -> dict[str, Any]:
    row = {"iteration": iteration, "candidate": candidate}
    row.update(box.point(x))
    row["objective"] = s.objective
    row.update({f"term:{k}": v for k, v in s.terms.items()})
    row.update({f"constraint:{k}": v for k, v in s.constraints.items()})
    row.update({f"cell:{k}": v for k, v in (s.cells or {}).items()})
    row["feasible"] = s.feasible
    row["grad_norm"] = float(np.linalg.norm(s.grad_x)) if s.grad_x is not None else float("nan")
    row["wall_s"] = wall
    return row


# --------------------------------------------------------------------------- the methods


def _save_state(path: Path, state: dict) -> None:
    from mcengine.results.store import atomic_write

    atomic_write(path, pickle.dumps(state, protocol=4))


def _gradient_run(config, o, box, sc, state, save, quiet, stop_after):
    import jax
    import jax.numpy as jnp
    import optax

    # Adam, its step decayed along a cosine to a tenth over the iterations: large steps first,
    # then steps small enough to settle where the (fixed-scenario) objective is lowest
    opt = optax.adam(optax.cosine_decay_schedule(o.learning_rate, o.iterations, alpha=0.1))
    update = jax.jit(opt.update)  # one compiled step (eager, each of its small ops dispatches on its own)
    if state is None:
        x0 = np.array([_value(_base(config), p) for p in box.paths])
        rng = np.random.default_rng(o.seed)
        zs = [box.z_of_x(x0)] + [box.z_of_x(box.x_of_y(rng.uniform(0.05, 0.95, len(x0)))) for _ in range(o.starts - 1)]
        z = np.stack(zs)
        state = {"iteration": 0, "z": z, "opt": opt.init(jnp.asarray(z)), "rows": []}
    while state["iteration"] < o.iterations:
        k = state["iteration"]
        t0 = time.perf_counter()
        z = state["z"]
        xs = [box.x_of_z(zi) for zi in z]
        scores = _evaluate_jacobian(config, o, xs, box, sc, list(z))
        wall = time.perf_counter() - t0
        rows = [_row(k, i, box, x, s, wall) for i, (x, s) in enumerate(zip(xs, scores))]
        g = np.stack([s.grad_x for s in scores])
        updates, opt_state = update(jnp.asarray(g), state["opt"], jnp.asarray(z))
        z_new = np.asarray(optax.apply_updates(jnp.asarray(z), updates))
        state = {"iteration": k + 1, "z": z_new, "opt": opt_state, "rows": state["rows"] + rows}
        save(state)
        best = min(rows, key=lambda r: r["objective"])
        _note(f"iteration {k}: objective {best['objective']:.6g} ({wall:.1f} s)", quiet)
        if stop_after is not None and state["iteration"] >= stop_after:
            break
    return state


def _cmaes_run(config, o, box, sc, state, save, quiet, stop_after):
    from cmaes import CMA

    d = len(box.paths)
    if state is None:
        x0 = np.array([_value(_base(config), p) for p in box.paths])
        bounds = np.tile([0.0, 1.0], (d, 1))
        cma = CMA(mean=box.y_of_x(x0), sigma=o.sigma0, bounds=bounds, seed=o.seed, population_size=_population(o))
        state = {"iteration": 0, "cma": cma, "rows": []}
    while state["iteration"] < o.generations:
        k = state["iteration"]
        cma = state["cma"]
        t0 = time.perf_counter()
        # each generation's draws from (seed, generation) alone: a pickled CMA does not carry
        # its random state, and a resumed run must draw what the uninterrupted one drew
        cma.reseed_rng(o.seed + 1_000_003 * k)
        ys = [cma.ask() for _ in range(cma.population_size)]
        xs = [box.x_of_y(y) for y in ys]
        scores = _evaluate_rows(config, o, xs, box, sc)
        wall = time.perf_counter() - t0
        cma.tell([(y, s.objective if math.isfinite(s.objective) else 1e300) for y, s in zip(ys, scores)])
        rows = [_row(k, i, box, x, s, wall) for i, (x, s) in enumerate(zip(xs, scores))]
        state = {"iteration": k + 1, "cma": cma, "rows": state["rows"] + rows}
        save(state)
        best = min(rows, key=lambda r: r["objective"])
        _note(f"generation {k}: best objective {best['objective']:.6g} ({wall:.1f} s)", quiet)
        if stop_after is not None and state["iteration"] >= stop_after:
            break
    return state


def _value(params: Params, path: str) -> float:
    from mcengine.studies.derivatives import param_value

    return param_value(params, path)


# --------------------------------------------------------------------------- driver


def result_attrs(config: StudyConfig, wall_s: float) -> dict[str, Any]:
    import json

    from mcengine.results import outdir, provenance

    cfg = json.loads(provenance.config_json(config))
    cfg["optimize"] = _spec(config).model_dump(mode="python")
    return {
        "mcengine.config": cfg,
        outdir.RESULT_HASH_KEY: outdir.result_hash(config, "optimize"),
        "mcengine.provenance": {"finished_at": provenance.now(), "wall_s": wall_s},
    }


def _best(df: pd.DataFrame) -> pd.Series | None:
    feas = df[df.feasible & np.isfinite(df.objective)]
    if feas.empty:
        return None
    return feas.loc[feas.objective.idxmin()]


def best_overlay(box: Box, x) -> dict[str, Any]:
    """The nested-section YAML mapping of a point ({controller: {kf_q_um: ...}})."""
    out: dict[str, Any] = {}
    for path, v in box.point(x).items():
        leaf = LEAVES[path]
        if leaf.section is None:
            out[path] = v
        else:
            out.setdefault(leaf.section, {})[leaf.name] = v
    return out


def overrides_of(overlay: dict[str, Any]) -> list[str]:
    """``KEY=VALUE`` overrides of a nested overlay (what ``mcengine sweep CONFIG`` takes)."""
    return mapping_overrides(overlay)


def run_optimize(
    config: StudyConfig,
    out: str | Path | None = None,
    quiet: bool = False,
    force: bool = False,
    stop_after: int | None = None,
) -> pd.DataFrame:
    """Check (exit-2 errors before any compute), optimise (resuming a run of the same
    config in the directory), write the outputs, print a summary. ``stop_after``: stop
    after that many completed iterations in this call (the state stays resumable)."""
    import yaml

    from mcengine.results import outdir
    from mcengine.results.store import write_table
    from mcengine.studies import preflight

    o = _spec(config)
    issues = check(config)
    if issues:
        raise ConfigError(issues)
    target = common.out_target(config, out)
    preflight.check_runtime(config)
    outdir.check(target)
    rhash = outdir.result_hash(config, "optimize")
    outdir.check_owner(target.path / ITERATIONS_FILE, rhash, force)
    box = Box(o)
    sc = _scenarios(o)
    with preflight.writing(config, target) as od:
        t0 = time.perf_counter()
        state_path = od.path / STATE_FILE
        state = None
        if state_path.exists():
            stored = pickle.loads(state_path.read_bytes())
            if stored.get("hash") == rhash:
                state = stored["state"]
                _note(f"resuming after iteration {state['iteration']} ({state_path})", quiet)

        def save(st):
            _save_state(state_path, {"hash": rhash, "state": st})
            df = pd.DataFrame(st["rows"])
            df.attrs = result_attrs(config, time.perf_counter() - t0)
            write_table(df, od.path / ITERATIONS_FILE)

        _note(
            f"{o.method}: {len(box.paths)} variables, {sc.size * len(config.controllers)} scenario episodes per "
            f"candidate ({len(config.controllers)} controllers x {len(sc.points)} points x {len(sc.seeds)} seeds)",
            quiet,
        )
        run = _gradient_run if o.method == "gradient" else _cmaes_run
        state = run(config, o, box, sc, state, save, quiet, stop_after)
        df = pd.DataFrame(state["rows"])
        df.insert(0, "study", config.study)
        df.attrs = result_attrs(config, time.perf_counter() - t0)
        write_table(df, od.path / ITERATIONS_FILE)
        done = state["iteration"] >= (o.iterations if o.method == "gradient" else o.generations)
        if not done:
            _note(f"stopped after iteration {state['iteration']}; rerun to continue", quiet)
            return df
        x0 = np.array([_value(_base(config), p) for p in box.paths])
        best = _best(df)
        xb = x0 if best is None else np.array([best[p] for p in box.paths])
        overlay = best_overlay(box, xb)
        head = (
            f"# mcengine optimize {config.study}: the best feasible point"
            + (" (none feasible: the start)" if best is None else f" (iteration {int(best.iteration)})")
            + "\n# apply: mcengine sweep CONFIG "
            + " ".join(overrides_of(overlay))
            + "\n"
        )
        from mcengine.results.store import atomic_write

        atomic_write(od.path / BEST_FILE, (head + yaml.safe_dump(overlay, sort_keys=False)).encode())
        rescore = _rescore(config, o, box, x0, xb, sc)
        rescore.attrs = result_attrs(config, time.perf_counter() - t0)
        write_table(rescore, od.path / RESCORE_FILE)
        from mcengine.analysis.convergence import convergence_figure

        limits = {c.name: c.max for c in o.constraints}
        convergence_figure(df, od.path / FIGURE_FILE, o.method, config.study, limits)
    print(summary_text(df, rescore, best is not None))
    print(f"wrote {od.path / ITERATIONS_FILE}, {BEST_FILE}, {RESCORE_FILE}, {FIGURE_FILE}")
    return df


def _rescore(config, o, box, x0, xb, sc) -> pd.DataFrame:
    sets = [("in_sample", sc)] + ([("fresh", _scenarios(o, fresh=True))] if o.fresh is not None else [])
    rows = []
    for name, s in sets:
        for label, x, sco in zip(("start", "best"), (x0, xb), _evaluate_rows(config, o, [x0, xb], box, s)):
            row = {"point": label, "scenarios": name, "episodes": s.size * len(config.controllers), **box.point(x)}
            row["objective"] = sco.objective
            row.update({f"term:{k}": v for k, v in sco.terms.items()})
            row.update({f"constraint:{k}": v for k, v in sco.constraints.items()})
            row.update({f"cell:{k}": v for k, v in (sco.cells or {}).items()})
            row["feasible"] = sco.feasible
            rows.append(row)
    return pd.DataFrame(rows)


def summary_text(df: pd.DataFrame, rescore: pd.DataFrame, found: bool) -> str:
    cols = [c for c in rescore.columns if c not in ("feasible",)]
    head = f"{len(df)} candidates evaluated; " + ("best feasible point:" if found else "no feasible candidate")
    text = common.table_text(rescore, cols, head=head)
    for scen in rescore.scenarios.unique():
        r = rescore[rescore.scenarios == scen].set_index("point").objective
        if r["start"] != 0 and math.isfinite(r["start"]):
            text += (
                f"\n{scen}: objective {r['start']:.6g} -> {r['best']:.6g} ({100 * (r['best'] / r['start'] - 1):+.1f} %)"
            )
    return text


def main(config: StudyConfig, out_dir: str | Path | None = None, quiet: bool = False, force: bool = False) -> int:
    run_optimize(config, out_dir, quiet, force)
    return 0
