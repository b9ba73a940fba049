"""The ``optimize:`` section of a study config (``mcengine optimize``): robust tuning and
calibration by optimising a statistic over a batch of closed-loop episodes.

The models here check each key's type and range; :func:`optimize_issues` the keys that
need the whole study (paths, bounds as values of their key, the start inside the bounds,
metric names of the controllers' DOF). Whether a variable is structural or tick-quantised
needs the rollout and is checked by :func:`mcengine.studies.optimize.check`, also before
any compute. See :mod:`mcengine.studies.optimize` for what the run does.
"""

from __future__ import annotations

import difflib
import math
from typing import Literal

from pydantic import Field, StrictInt, ValidationError, field_validator, model_validator

from mcengine.config.design import Bounded, DesignParameter, extremes
from mcengine.config.paths import (
    LEAVES,
    SEED_MAX,
    Issue,
    _Frozen,
    _strip_value_error,
    _unknown_axis_message,
    describe_field,
    fmt_value,
    metric_name_issue,
    validate_leaf,
)

__all__ = [
    "Constraint",
    "FreshSpec",
    "ObjectiveTerm",
    "OptimizeSpec",
    "ScenarioSpec",
    "SeedBlock",
    "Variable",
    "cell_name",
    "optimize_issues",
]

STATS = ("mean", "quantile", "cvar", "max")


class Variable(Bounded):
    """One optimised key: inside ``bounds``; ``log``: searched in log space (bounds > 0)."""

    log: bool = Field(False, description="search log(value) (both bounds > 0)")

    @field_validator("bounds")
    @classmethod
    def _not_empty(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"bounds {list(v)} are empty or inverted; give [lo, hi] with lo < hi")
        return v

    @model_validator(mode="after")
    def _log_positive(self) -> Variable:
        if self.log and self.bounds[0] <= 0:
            raise ValueError(f"log: true needs bounds > 0, given lo = {self.bounds[0]:g}")
        return self


class SeedBlock(_Frozen):
    """Seeds ``start .. start + count - 1``."""

    start: StrictInt = Field(0, ge=0, le=SEED_MAX, description="first seed")
    count: StrictInt = Field(1, ge=1, le=10_000, description="number of seeds")

    @model_validator(mode="after")
    def _in_range(self) -> SeedBlock:
        if self.start + self.count - 1 > SEED_MAX:
            raise ValueError(f"seeds start + count - 1 must be <= {SEED_MAX}")
        return self


class ScenarioSpec(_Frozen):
    """What every candidate is evaluated over, drawn once (common random numbers): each
    of ``n`` sampled points of ``parameters`` with every seed of ``seeds``."""

    seeds: SeedBlock = Field(default_factory=SeedBlock, description="seeds run at every sampled point")
    n: StrictInt = Field(1, ge=1, le=10_000, description="sampled points of parameters")
    parameters: dict[str, DesignParameter] = Field(
        default_factory=dict, description="dotted Params path -> [lo, hi] or {bounds, step}; {}: the config's point"
    )
    method: Literal["latin", "sobol"] = Field(
        "latin", description="latin (scipy.stats.qmc Latin hypercube) or sobol (scrambled Sobol')"
    )
    seed: StrictInt = Field(0, ge=0, le=SEED_MAX, description="sampler seed (LHS / Sobol' scramble)")


class FreshSpec(_Frozen):
    """Out-of-sample scenarios: new seeds and a new sample of the scenario parameters, on
    which the start and the best point are re-scored at the end."""

    seeds: SeedBlock = Field(default_factory=lambda: SeedBlock(start=1000, count=1), description="fresh seeds")
    n: StrictInt | None = Field(None, ge=1, le=10_000, description="fresh sampled points; null: scenarios.n")
    seed: StrictInt = Field(1, ge=0, le=SEED_MAX, description="sampler seed of the fresh sample")


class ObjectiveTerm(_Frozen):
    """A statistic of one metric over the candidate's scenario episodes (``metric``), or a
    calibration loss of scenario means against target values (``targets``); times ``weight``."""

    metric: str | None = Field(None, description="metric column (rms_* for method: gradient)")
    stat: Literal["mean", "quantile", "cvar", "max"] = Field("mean", description="mean | quantile | cvar | max")
    q: float | None = Field(None, gt=0, lt=1, description="quantile level (stat: quantile); default 0.9")
    alpha: float | None = Field(None, gt=0, lt=1, description="CVaR level (stat: cvar): mean of the worst 1 - alpha")
    targets: dict[str, float | dict[str, float]] | None = Field(
        None,
        description="metric -> target value of its scenario mean; several controllers: controller -> metric -> value",
    )
    loss: Literal["sq_log_ratio", "rel_error"] = Field(
        "sq_log_ratio", description="targets: sum of log(mean / target)^2, or of ((mean - target) / target)^2"
    )
    weight: float = Field(1.0, gt=0, allow_inf_nan=False, description="the term's weight in the objective")

    @model_validator(mode="after")
    def _one_kind(self) -> ObjectiveTerm:
        if (self.metric is None) == (self.targets is None):
            raise ValueError("give either metric (a statistic) or targets (a calibration loss), not both or neither")
        if self.targets is not None:
            if not self.targets:
                raise ValueError("targets must name at least one metric")
            tables = [isinstance(v, dict) for v in self.targets.values()]
            if any(tables) and not all(tables):
                raise ValueError(
                    "targets is either {metric: value} (one controller) or {controller: {metric: value}}, not a mix"
                )
            if any(not v for v in self.targets.values() if isinstance(v, dict)):
                empty = [k for k, v in self.targets.items() if isinstance(v, dict) and not v]
                raise ValueError(f"targets.{empty[0]} must name at least one metric")
            bad = [f"{c}.{m}" if c else m for c, m, v in self.cells if not (math.isfinite(v) and v > 0)]
            if bad:
                raise ValueError(f"target values must be finite and > 0 (given for {', '.join(bad)})")
        _level_issue(self.stat, self.q, self.alpha)
        return self

    @property
    def level(self) -> float | None:
        return _level(self.stat, self.q, self.alpha)

    @property
    def by_controller(self) -> bool:
        """``targets`` is a table {controller: {metric: value}}."""
        return self.targets is not None and isinstance(next(iter(self.targets.values())), dict)

    @property
    def cells(self) -> list[tuple[str | None, str, float]]:
        """The target cells ``(controller, metric, value)``; controller None: the flat form
        (the mean over every episode of the candidate)."""
        if self.targets is None:
            return []
        if self.by_controller:
            return [(c, m, v) for c, row in self.targets.items() for m, v in row.items()]
        return [(None, m, v) for m, v in self.targets.items()]

    @property
    def name(self) -> str:
        if self.targets is not None:  # the metrics, or the table's controllers
            return f"{self.loss}({','.join(self.targets)})"
        return _stat_name(self.metric, self.stat, self.level)


def cell_name(controller: str | None, metric: str) -> str:
    """A target cell's name: ``metric``, or ``controller.metric`` in the table form."""
    return metric if controller is None else f"{controller}.{metric}"


class Constraint(_Frozen):
    """``stat`` of ``metric`` over the scenario episodes must stay <= ``max``; ``metric:
    failed`` is the failure rate (``stat: mean``)."""

    metric: str = Field(description="metric column, or failed (the failure rate)")
    stat: Literal["mean", "quantile", "cvar", "max"] = Field("mean", description="mean | quantile | cvar | max")
    q: float | None = Field(None, gt=0, lt=1, description="quantile level (stat: quantile); default 0.9")
    alpha: float | None = Field(None, gt=0, lt=1, description="CVaR level (stat: cvar); default 0.9")
    max: float = Field(allow_inf_nan=False, description="upper limit of the statistic")

    @model_validator(mode="after")
    def _levels(self) -> Constraint:
        _level_issue(self.stat, self.q, self.alpha)
        if self.metric == "failed" and self.stat != "mean":
            raise ValueError("metric failed (the failure rate) takes stat: mean")
        if self.metric == "failed" and not 0 <= self.max < 1:
            raise ValueError("the failure rate's max must be in [0, 1)")
        return self

    @property
    def level(self) -> float | None:
        return _level(self.stat, self.q, self.alpha)

    @property
    def name(self) -> str:
        return "failed" if self.metric == "failed" else _stat_name(self.metric, self.stat, self.level)


def _level(stat: str, q: float | None, alpha: float | None) -> float | None:
    if stat == "quantile":
        return 0.9 if q is None else q
    if stat == "cvar":
        return 0.9 if alpha is None else alpha
    return None


def _level_issue(stat: str, q: float | None, alpha: float | None) -> None:
    if q is not None and stat != "quantile":
        raise ValueError(f"q is the level of stat: quantile, not of stat: {stat}")
    if alpha is not None and stat != "cvar":
        raise ValueError(f"alpha is the level of stat: cvar, not of stat: {stat}")


def _stat_name(metric: str, stat: str, level: float | None) -> str:
    return f"{stat}({metric})" if level is None else f"{stat}{level:g}({metric})"


class OptimizeSpec(_Frozen):
    """``optimize:``: variables, the scenarios every candidate runs, the objective and
    constraints, the method (``mcengine optimize``; :mod:`mcengine.studies.optimize`)."""

    variables: dict[str, Variable] = Field(min_length=1, description="dotted Params path -> {bounds, log}")
    scenarios: ScenarioSpec = Field(default_factory=ScenarioSpec, description="the episodes of every candidate")
    objective: list[ObjectiveTerm] = Field(min_length=1, description="weighted terms, summed")
    constraints: list[Constraint] = Field(default_factory=list, description="statistic <= max each")
    method: Literal["gradient", "cmaes"] = Field(
        "gradient", description="gradient (optax Adam on batch_jacobian's derivatives) or cmaes (CMA-ES)"
    )
    iterations: StrictInt = Field(20, ge=1, le=10_000, description="method: gradient: Adam steps")
    learning_rate: float = Field(0.1, gt=0, allow_inf_nan=False, description="Adam's step size (unbounded space)")
    starts: StrictInt = Field(1, ge=1, le=64, description="gradient: starts run side by side (the first: the config)")
    generations: StrictInt = Field(10, ge=1, le=10_000, description="method: cmaes: generations")
    population: StrictInt | None = Field(
        None, ge=4, le=4096, description="cmaes population (>= 4: two parents at least); null: 4 + 3 ln(d)"
    )
    sigma0: float = Field(0.25, gt=0, le=1, description="cmaes initial step, in the unit box of the bounds")
    seed: StrictInt = Field(0, ge=0, le=SEED_MAX, description="the method's seed (CMA-ES sampling, extra starts)")
    penalty: float = Field(
        1000.0, gt=0, allow_inf_nan=False, description="quadratic penalty weight of the constraints' violations"
    )
    fd_step: float = Field(1e-3, gt=0, le=0.1, description="gradient: relative step of the tangent's secant")
    fresh: FreshSpec | None = Field(None, description="out-of-sample rescoring of start and best; null: none")


# --------------------------------------------------------------------------- cross-checks


def _controller_dof(name: str, default: int) -> int:
    """A public controller's DOF (known without importing it); else the plant's."""
    from mcengine.control.registry import BUILTINS

    return BUILTINS[name].dof if name in BUILTINS else default


def _float_key(leaf) -> bool:
    """A float key (``float | None`` counts: the number where it is set)."""
    import types
    import typing

    ann = leaf.info.annotation
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(ann) if a is not type(None)]
        ann = rest[0] if len(rest) == 1 else None
    return ann is float


def _leaf_issues(where: str, path: str, bounds, base: dict, what: str) -> list[Issue]:
    leaf = LEAVES.get(path)
    if leaf is None:
        return [Issue(where, _unknown_axis_message(path).replace("grid axis", what))]
    if not _float_key(leaf):
        kind = describe_field(leaf.info, path)
        return [Issue(where, f"`{path}` is {kind}: not a float key (a {what} is a float key)")]
    out = []
    for name, v in zip(("lo", "hi"), bounds):
        try:
            validate_leaf(base, leaf, v)
        except ValidationError as e:
            why = "; ".join(_strip_value_error(x["msg"]) for x in e.errors())
            out.append(
                Issue(
                    where,
                    f"{name} = {fmt_value(v)} is not a valid value: {why} (allowed: {describe_field(leaf.info, path)})",
                )
            )
    return out


def optimize_issues(config, base: dict, dofs: set[int]) -> list[Issue]:
    """Every problem of ``config.optimize`` that needs the whole study (dotted paths)."""
    o: OptimizeSpec = config.optimize
    hover = config.task.hover_only
    issues: list[Issue] = []
    if config.grid or config.zip or config.design is not None:
        issues.append(
            Issue(
                "optimize",
                "an optimisation runs at the config's point over optimize.scenarios; remove grid:, zip: "
                "and design: (sample scenario parameters as optimize.scenarios.parameters)",
            )
        )
    for path, v in o.variables.items():
        where = f"optimize.variables.{path}"
        found = _leaf_issues(where, path, v.bounds, base, "variable")
        issues += found
        if found:
            continue
        leaf = LEAVES[path]
        start = base[leaf.name] if leaf.section is None else base[leaf.section][leaf.name]
        if start is None:
            issues.append(Issue(where, f"`{path}` is null at the config's point: set a start value inside the bounds"))
        elif not v.bounds[0] < float(start) < v.bounds[1]:
            issues.append(
                Issue(
                    where,
                    f"the start {fmt_value(start)} (the config's value of `{path}`) is not inside the bounds "
                    f"{fmt_value(list(v.bounds))}; set `{path}` inside them or widen them",
                )
            )
    for path, p in o.scenarios.parameters.items():
        where = f"optimize.scenarios.parameters.{path}"
        if path in o.variables:
            issues.append(Issue(where, f"`{path}` is both a variable and a scenario parameter"))
            continue
        if LEAVES.get(path) is None or not _float_key(LEAVES[path]):
            issues += _leaf_issues(where, path, p.bounds, base, "scenario parameter")
            continue
        if not p.bounds[0] < p.bounds[1]:
            issues.append(Issue(where, f"bounds {fmt_value(list(p.bounds))} are empty or inverted"))
            continue
        issues += _leaf_issues(where, path, extremes(p), base, "scenario parameter")
    if o.scenarios.method == "sobol" and o.scenarios.n & (o.scenarios.n - 1):
        issues.append(Issue("optimize.scenarios.n", f"given {o.scenarios.n}: sobol needs a power of two"))
    if o.fresh is not None and o.fresh.n is not None and o.scenarios.method == "sobol" and o.fresh.n & (o.fresh.n - 1):
        issues.append(Issue("optimize.fresh.n", f"given {o.fresh.n}: sobol needs a power of two"))
    for i, t in enumerate(o.objective):
        if t.metric is not None:
            bad = metric_name_issue(f"optimize.objective[{i}].metric", t.metric, dofs, hover)
            issues += [bad] if bad else []
        elif not t.by_controller:
            if len(config.controllers) > 1:
                issues.append(
                    Issue(
                        f"optimize.objective[{i}].targets",
                        f"{len(config.controllers)} controllers: give the targets by controller, "
                        "{controller: {metric: value}}",
                    )
                )
            for name in t.targets:
                bad = metric_name_issue(f"optimize.objective[{i}].targets.{name}", name, dofs, hover)
                issues += [bad] if bad else []
        else:
            for ctrl, row in t.targets.items():
                where = f"optimize.objective[{i}].targets.{ctrl}"
                if ctrl not in config.controllers:
                    close = difflib.get_close_matches(ctrl, config.controllers, n=1)
                    hint = f" (did you mean {close[0]!r}?)" if close else ""
                    issues.append(
                        Issue(
                            where,
                            f"{ctrl!r} is not a controller of this config{hint}; controllers: "
                            f"{', '.join(config.controllers)}",
                        )
                    )
                    continue
                own = {_controller_dof(ctrl, config.plant.dof)}
                for name in row:
                    bad = metric_name_issue(f"{where}.{name}", name, own, hover)
                    issues += [bad] if bad else []
    for i, c in enumerate(o.constraints):
        if c.metric != "failed":
            bad = metric_name_issue(f"optimize.constraints[{i}].metric", c.metric, dofs, hover)
            issues += [bad] if bad else []
    return issues
