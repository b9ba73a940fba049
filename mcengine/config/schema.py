"""The study config: what a YAML file under ``configs/`` may say (SPEC §7).

:class:`StudyConfig` *is* the :class:`~mcengine.params.Params` sections (``plant``,
``surface``, ``sensor``, ``controller``, ``task``, ``duration_s``; it subclasses
``Params`` so every default lives in :mod:`mcengine.params` only) plus what makes it a
study: ``study``, ``controllers``, ``grid``, ``zip``, ``seeds``, ``backend``,
``chunk_size``, ``out`` and the ``ray:`` section (:class:`RaySettings`, read only when
``backend: ray``).

Validation is complete before anything runs: unknown keys at any depth, wrong
types and impossible values are rejected by the pydantic models; the checks that
need the whole config (controller names and their DOF, grid/zip axis names and
every axis value validated as its leaf would be) run in :meth:`StudyConfig._check`
and raise :class:`ConfigError` with dotted key paths (``grid.sensor.noise_um[1]``).

Grid semantics: ``grid`` maps a dotted leaf path of ``Params`` to a non-empty list
and the study runs their cartesian product (axes in file order); ``zip`` maps
several paths to equally long lists that vary *together* as one more axis (placed
after the grid axes), e.g. ``surface.slip_x_um``/``surface.slip_y_um``. A path may
not be in both. ``grid: {}`` (or an empty ``grid:``) means a single point.

Design semantics: ``design`` (:class:`DesignConfig`) replaces ``grid``/``zip`` with the
rows of a SALib sampling design (sobol | morris | latin | dgsm) over numeric, non-structural
leaves; see :mod:`mcengine.config.design`.
"""

from __future__ import annotations

import difflib
import importlib.util
import math
import re
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, StrictInt, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo

from mcengine.config.design import DesignConfig, DesignParameter, extremes, n_levels, n_rows, power_of_two_issue
from mcengine.config.optimize import OptimizeSpec, optimize_issues
from mcengine.config.paths import (
    ISSUE_LIMIT,
    LEAVES,
    MAX_LISTED,
    PATH_LIMIT,
    SEED_MAX,
    ConfigError,
    Issue,
    Leaf,
    LeafContext,
    _Frozen,
    _is_model,
    _section_model,
    _strip_value_error,
    _unknown_axis_message,
    describe_field,
    describe_type,
    fmt_value,
    key_text,
    metric_name_issue,
    quote_text,
    shorten,
    validate_leaf,
)
from mcengine.control import registry
from mcengine.control.registry import BUILTINS
from mcengine.params import Params

__all__ = [
    "BoundarySpec",
    "Condition",
    "ConfigError",
    "Issue",
    "DesignConfig",
    "DesignParameter",
    "GradientSpec",
    "RaySettings",
    "SEED_MAX",
    "SeedRange",
    "check_seed",
    "StudyConfig",
    "LEAVES",
    "LeafContext",
    "key_text",
    "quote_text",
    "shorten",
    "issues_from_validation_error",
    # defined in mcengine.config.paths and mcengine.config.design
    "DesignParameter",
    "ISSUE_LIMIT",
    "MAX_LISTED",
    "PATH_LIMIT",
    "Leaf",
    "describe_field",
    "describe_type",
    "fmt_value",
    "validate_leaf",
]


# --------------------------------------------------------------------------- the models


def _seed_problem(value: Any, what: str) -> str | None:
    """Why ``value`` cannot be a seed (None: it can). Integers only: a float such as
    1e9 is refused rather than rounded, and true/false are not numbers."""
    if isinstance(value, bool) or not isinstance(value, int):
        return f"given {fmt_value(value)}: {what} must be a whole number (an integer, not {type(value).__name__})"
    if value < 0:
        return f"given {fmt_value(value)}: {what} must be >= 0"
    if value > SEED_MAX:
        return (
            f"given {value}: {what} must be <= {SEED_MAX} (2**32 - 1): episode noise is keyed by the seed's "
            f"32 bits, so seed {value} would repeat seed {value % 2**32}"
        )
    return None


def check_seed(value: Any, key: str = "seed") -> int:
    """``value`` as a seed an episode can use, or :class:`ConfigError` naming ``key``.

    For command-line seeds (``mcengine run --seed``) that bypass :class:`SeedRange`:
    the same rule, so ``run`` and ``sweep`` accept the same seeds (0 .. 2**32 - 1)."""
    why = _seed_problem(value, "a seed")
    if why is not None:
        raise ConfigError([Issue(key, why)])
    return value


class SeedRange(_Frozen):
    """Seeds ``start, start+1, ..., start+count-1``; each one fixes every random stream.

    Every seed used must lie in 0 .. :data:`SEED_MAX` (2**32 - 1): beyond it the noise
    would alias a smaller seed's (see :data:`SEED_MAX`)."""

    start: StrictInt = Field(0, ge=0, description="first seed (0 .. 2**32 - 1)")
    count: StrictInt = Field(1, ge=1, description="number of seeds (the last, start + count - 1, at most 2**32 - 1)")

    @field_validator("start", mode="after")
    @classmethod
    def _start_fits(cls, v: int) -> int:
        why = _seed_problem(v, "a seed")
        if why is not None:
            raise ValueError(why.split(": ", 1)[1])
        return v

    @property
    def values(self) -> range:
        return range(self.start, self.start + self.count)


# --------------------------------------------------------------------------- boundary search

_OPS = {">": float.__gt__, ">=": float.__ge__, "<": float.__lt__, "<=": float.__le__}
_STATUS_OPS = ("==", "!=")
_COND_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(==|!=|>=|<=|>|<)\s*(\S+)\s*$")


@dataclass(frozen=True)
class Condition:
    """A parsed ``boundary.condition``: ``status != ok`` (or ``==``, any status name)
    or ``<metric> <op> <number>`` with op one of ``> >= < <=``."""

    lhs: str  # "status" or a metric column
    op: str
    rhs: str | float  # a status name or a threshold

    @property
    def on_status(self) -> bool:
        return self.lhs == "status"

    def __str__(self) -> str:
        return f"{self.lhs} {self.op} {self.rhs if isinstance(self.rhs, str) else format(self.rhs, 'g')}"


def _status_names() -> tuple[str, ...]:
    from mcengine.episode import STATUSES

    return STATUSES


def parse_condition(text: str) -> Condition:
    """``'status != ok'`` / ``'rms_e_contact_um > 20'`` -> :class:`Condition`; ValueError otherwise."""
    m = _COND_RE.match(text)
    usage = (
        "write `status != ok` (or `status == <status>`, statuses: "
        + ", ".join(_status_names())
        + ") or `<metric> <op> <number>` with op one of >, >=, <, <=, e.g. `rms_e_contact_um > 20`"
    )
    if m is None:
        raise ValueError(f"cannot parse condition {text!r}; {usage}")
    lhs, op, rhs = m.groups()
    if lhs == "status":
        if op not in _STATUS_OPS:
            raise ValueError(f"status is compared with == or !=, not {op!r}; {usage}")
        if rhs not in _status_names():
            raise ValueError(f"unknown status {rhs!r}; statuses: {', '.join(_status_names())}")
        return Condition(lhs, op, rhs)
    if op not in _OPS:
        raise ValueError(f"a metric is compared with >, >=, < or <=, not {op!r}; {usage}")
    try:
        value = float(rhs)
    except ValueError:
        raise ValueError(f"threshold {rhs!r} is not a number; {usage}") from None
    if not math.isfinite(value):
        raise ValueError(f"threshold {rhs!r} must be a finite number")
    return Condition(lhs, op, value)


class BoundarySpec(_Frozen):
    """``boundary:``: where ``condition`` flips along ``parameter`` inside ``bracket``, by
    batched k-section (``mcengine boundary``; see :mod:`mcengine.studies.boundary`)."""

    parameter: str = Field(description="dotted Params path of the numeric parameter searched along")
    bracket: tuple[float, float] = Field(description="[lo, hi], increasing; both ends valid values of `parameter`")
    condition: str = Field(
        description="`status != ok`, `status == <status>` or `<metric> <op> <number>` (op > >= < <=)"
    )
    tol: float = Field(1e-4, gt=0, description="stop when the bracket is narrower than this")
    k: StrictInt = Field(7, ge=1, description="interior points per open bracket per round (width shrinks by k+1)")
    max_rounds: StrictInt = Field(20, ge=1, description="at most this many k-section rounds after the end evaluation")
    seeds_rule: Literal["any", "all"] = Field(
        "any", description="with several seeds the condition holds at a point if it holds for any / all seeds"
    )
    on_fail: bool = Field(
        True,
        description="metric conditions: the value of the condition for an episode whose status is not ok "
        "(its metrics are NaN)",
    )

    @field_validator("condition")
    @classmethod
    def _parse(cls, v: str) -> str:
        parse_condition(v)
        return v

    @property
    def parsed(self) -> Condition:
        return parse_condition(self.condition)


class GradientSpec(_Frozen):
    """``gradient:``: d(output)/d(parameter) at the config's point by automatic
    differentiation of the batched rollout, checked by central differences
    (``mcengine gradient``; see :mod:`mcengine.studies.gradient`)."""

    parameters: list[str] = Field(min_length=1, description="dotted Params paths of float, non-structural keys")
    outputs: list[str] = Field(min_length=1, description="smooth metrics (the rms_* columns) of the controllers' DOF")
    fd_step: float = Field(
        1e-3, gt=0, le=0.1, description="relative central-difference step h / |p| (absolute where p = 0)"
    )
    mode: Literal["auto", "forward", "reverse"] = Field(
        "auto",
        description="forward (one jvp along every parameter at once), reverse (one vjp per seed x output), auto: "
        "forward when parameters <= seeds x outputs",
    )


RAY_INSTALL_HINT = 'pip install -e ".[ray]"'


class RaySettings(_Frozen):
    """``ray:`` -- how ``backend: ray`` runs the chunks (execution only, except ``inner_backend``).

    The driver plans and commits chunks as every backend does; each chunk runs on one of
    ``actors`` long-lived Ray actors, which calls ``run_episodes(specs, inner_backend)``.
    """

    address: str | None = Field(
        None,
        min_length=1,
        description="existing Ray cluster (e.g. 'auto', 'host:6379', 'ray://host:10001'); "
        "null: the RAY_ADDRESS environment variable, else a local Ray instance is started",
    )
    inner_backend: Literal["jax", "cpu"] = Field("jax", description="what each actor runs a chunk with")
    actors: int | None = Field(
        None,
        ge=1,
        strict=True,
        description="number of actors; null: one per GPU of the cluster, else one per cpus_per_actor CPUs",
    )
    cpus_per_actor: float = Field(1.0, gt=0, description="Ray CPUs reserved by each actor")
    gpus_per_actor: float | None = Field(
        None,
        ge=0,
        le=1,
        description="Ray GPUs per actor; null: 1 where the cluster has GPUs, else 0; "
        "below 1 actors share a GPU (JAX preallocation is then turned off)",
    )
    max_restarts: StrictInt = Field(3, ge=-1, description="restarts of a dead actor (-1: unlimited)")
    max_task_retries: StrictInt = Field(
        3, ge=-1, description="re-runs of a chunk whose actor died while running it (-1: unlimited)"
    )
    chunk_timeout_s: float | None = Field(
        None,
        gt=0,
        description="a chunk not returned this long after its actor started it is re-run on a fresh actor "
        "(an actor's first chunk gets 300 s more for its compile); null: no timeout",
    )
    actor_writes: bool = Field(
        True,
        description="actors write their parts into the output directory when they can read it (a shared "
        "filesystem) and the driver commits them; false: parts travel to the driver as bytes",
    )


def _loc_path(loc: Iterable[Any]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part == "[key]":
            continue
        else:
            out += f".{key_text(part)}" if out else key_text(part)
    return out


MAX_EPISODES = 1_000_000
"""Default ``max_episodes``. Episodes are built per chunk on demand, so the plan itself is small;
the bound is against a typo (``seeds.count: 1000000000``) running for months and growing the
results without end. The shipped configs plan at most about a thousand."""

MAX_POINTS = 100_000
"""Default ``max_points``: every grid/design point is validated as one :class:`Params` and kept
(about 12 kB and 0.3 ms each), so 10^5 points is about 1.2 GB and half a minute of planning,
which a 2-core machine still holds; a 10^7-point grid would not."""


class StudyConfig(Params):
    """A validated, frozen study: the Params sections plus grid, seeds and execution keys."""

    study: str = Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
        description="study name (letters, digits, '_', '-', '.'); default output dir results/<study>/",
    )
    controllers: list[str] = Field(min_length=1, description="controller names, see mcengine.control.registry")
    grid: dict[str, list[Any]] = Field(
        default_factory=dict, description="dotted Params path -> non-empty list; cartesian product"
    )
    zip: dict[str, list[Any]] = Field(
        default_factory=dict, description="dotted Params path -> list, equal lengths; varied together as one axis"
    )
    design: DesignConfig | None = Field(
        None, description="sampling design (sobol | morris | latin | dgsm); replaces grid/zip"
    )
    seeds: SeedRange = Field(default_factory=SeedRange)
    backend: Literal["jax", "cpu", "ray"] = Field("jax", description="jax (batched), cpu (reference), ray")
    chunk_size: Literal["auto"] | Annotated[int, Field(strict=True, ge=1)] = Field(
        "auto",
        description="episodes per Parquet part (execution only); auto: 64, or on a GPU with the jax backend "
        "up to 8192 (a small study is one chunk); a partial sweep resumes with its stored size",
    )
    devices: (
        Literal["all"] | Annotated[int, Field(strict=True, ge=1)] | list[Annotated[int, Field(strict=True, ge=0)]]
    ) = Field(
        "all",
        description="backend=jax: shard the batch over all local devices, the first N, or these device "
        "ids (execution only; results do not depend on it)",
    )
    out: str | None = Field(None, description="output directory; default results/<study>/ (execution only)")
    # exclude=True: not in model_dump, so the config hash (and the resume key) of every sweep
    # config is what it was before this section existed; a boundary config is never swept.
    boundary: BoundarySpec | None = Field(
        None, exclude=True, description="a boundary search (`mcengine boundary`), not a sweep"
    )
    gradient: GradientSpec | None = Field(
        None, exclude=True, description="local derivatives at the point (`mcengine gradient`), not a sweep"
    )
    optimize: OptimizeSpec | None = Field(
        None, exclude=True, description="robust tuning / calibration (`mcengine optimize`), not a sweep"
    )
    ray: RaySettings = Field(default_factory=RaySettings, description="settings of backend=ray")
    max_episodes: StrictInt = Field(
        MAX_EPISODES,
        ge=1,
        description="refuse a plan of more episodes (controllers x points x seeds) than this; "
        "raise it deliberately for a larger study (execution only)",
    )
    max_points: StrictInt = Field(
        MAX_POINTS,
        ge=1,
        description="refuse more grid/design points than this (each point's parameters are "
        "validated and held in memory, about 12 kB each); raise it deliberately (execution only)",
    )

    @field_validator("grid", "zip", "ray", mode="before")
    @classmethod
    def _none_is_empty(cls, v: Any) -> Any:
        return {} if v is None else v

    @model_validator(mode="after")
    def _check(self) -> StudyConfig:
        oversize = self._check_axis_lengths()
        if oversize:  # before validating each value of an axis (10^5 values take seconds)
            raise ConfigError(oversize)
        issues: list[Issue] = []
        base = self.base_params().model_dump()
        grid = self._check_axes("grid", self.grid, base, issues)
        zipped = self._check_axes("zip", self.zip, base, issues)
        lengths = {p: len(v) for p, v in self.zip.items()}
        if len(set(lengths.values())) > 1:
            issues.append(
                Issue(
                    "zip",
                    "all zip lists must have the same length; given "
                    + ", ".join(f"{p}: {n}" for p, n in lengths.items()),
                )
            )
        for p in self.zip:
            if p in self.grid:
                issues.append(Issue(f"zip.{p}", f"`{p}` is both a grid axis and a zip axis; put it in one of them"))
        issues += self._check_controllers(grid, zipped)
        if self.design is not None:
            issues += design_issues(self, base)

        if self.boundary is not None:
            issues += self._check_boundary(base, grid, zipped)
        if self.gradient is not None:
            issues += self._check_gradient_outputs()
        if self.optimize is not None:
            issues += optimize_issues(self, base, self._builtin_dofs() or {self.plant.dof})
        if not issues:  # the counts need valid axes and a valid design
            issues += self._check_seeds_and_size()
        if issues:
            raise ConfigError(issues)
        # Store each axis value as its leaf validated it (5 -> 5.0, [1, 2] -> (1.0, 2.0)).
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "zip", zipped)
        return self

    # -- the checks _check runs

    def _check_axis_lengths(self) -> list[Issue]:
        """The plan-size limits, from the axes' lengths alone: an axis longer than
        ``max_points``, or (without a design) a grid/zip whose count is over ``max_points`` or
        ``max_episodes``, is refused before any of its values is validated, naming the key
        and the count."""
        issues = [
            Issue(
                f"{kind}.{key_text(path)}",
                f"{len(values)} values, more than max_points = {self.max_points}: "
                "make the axis shorter, or raise max_points deliberately",
            )
            for kind, axes in (("grid", self.grid), ("zip", self.zip))
            for path, values in axes.items()
            if len(values) > self.max_points
        ]
        if issues or self.design is not None:
            return issues
        return self._check_seeds_and_size()

    @staticmethod
    def _check_axes(kind: str, axes: Mapping[str, list[Any]], base: dict, issues: list[Issue]) -> dict[str, list[Any]]:
        validated: dict[str, list[Any]] = {}
        context = LeafContext(base)
        for path, values in axes.items():
            where = f"{kind}.{key_text(path)}"
            leaf = LEAVES.get(path)
            if leaf is None:
                issues.append(Issue(where, _unknown_axis_message(path)))
                continue
            if not values:
                issues.append(Issue(where, f"empty list; give at least one value ({describe_field(leaf.info, path)})"))
                continue
            out = []
            bad: set[int] = set()
            for i, v in enumerate(values):
                try:
                    out.append(validate_leaf(context, leaf, v))
                except ValidationError as e:
                    why = "; ".join(_strip_value_error(x["msg"]) for x in e.errors())
                    issues.append(
                        Issue(
                            f"{where}[{i}]", f"given {fmt_value(v)}: {why} (allowed: {describe_field(leaf.info, path)})"
                        )
                    )
                    out.append(v)
                    bad.add(i)
            if kind == "grid":  # a repeated grid value would only duplicate episodes
                seen: dict[str, int] = {}
                for i, v in enumerate(out):
                    if i in bad:  # only validated values: they are small (a rejected one may be an alias bomb)
                        continue
                    key = fmt_value(v, limit=10**6)
                    if key in seen:
                        issues.append(Issue(f"{where}[{i}]", f"duplicate value {fmt_value(v)} (same as [{seen[key]}])"))
                    seen.setdefault(key, i)
            validated[path] = out
        return validated

    def _check_controllers(self, grid: Mapping[str, list[Any]], zipped: Mapping[str, list[Any]]) -> list[Issue]:
        issues: list[Issue] = []
        dofs = grid.get("plant.dof") or zipped.get("plant.dof") or [self.plant.dof]
        dof_src = "grid.plant.dof" if "plant.dof" in grid else "zip.plant.dof" if "plant.dof" in zipped else "plant.dof"
        seen: set[str] = set()
        for i, name in enumerate(self.controllers):
            where = f"controllers[{i}]"
            if name not in BUILTINS and ":" not in name:
                close = difflib.get_close_matches(name, BUILTINS, n=1)
                if close:
                    issues.append(
                        Issue(
                            where,
                            f"unknown controller {name!r} (did you mean {close[0]!r}?); known: {', '.join(BUILTINS)}",
                        )
                    )
                    continue
            builtin = BUILTINS.get(name)
            if builtin is not None:  # known without importing its family (nor JAX)
                supported: tuple[int, ...] = (builtin.dof,)
            else:
                try:  # a plug-in: imported and its shapes checked once (registry.get caches both)
                    supported = tuple(registry.get(name, dofs[0]).family.dofs)
                except registry.UnknownController as e:
                    issues.append(Issue(where, str(e)))
                    continue
            if name in seen:
                issues.append(Issue(where, f"controller {name!r} is listed twice"))
            seen.add(name)
            bad = sorted({d for d in dofs if d not in supported})
            if bad:
                same = [n for n, b in BUILTINS.items() if b.dof == bad[0]]
                issues.append(
                    Issue(
                        where,
                        f"controller {name!r} is a {'/'.join(map(str, supported))}-DOF controller but "
                        f"{dof_src} = {bad[0]}; {bad[0]}-DOF controllers: {', '.join(same)} "
                        f"(or set plant.dof: {supported[0]})",
                    )
                )
        issues += self._check_solver()
        issues += self._check_dtype()
        issues += self._check_ray()
        return issues

    def _builtin_dofs(self) -> set[int]:
        """The DOFs of the listed public controllers (known without importing them)."""
        return {BUILTINS[c].dof for c in self.controllers if c in BUILTINS}

    def plan_counts(self) -> tuple[int, int]:
        """``(points, episodes)`` of this config's plan, counted without building it: the
        grid's product (zip as one more axis) or the design's rows (SALib's count: sobol
        ``n (D + 2)`` or ``n (2 D + 2)``, morris ``n (D + 1)``, latin ``n``), times the
        controllers and the seeds (``noise: per_row``: one seed per row)."""
        if self.design is not None:
            points = n_rows(self.design)
        else:
            points = math.prod(len(v) for v in self.grid.values())
            if self.zip:
                points *= len(next(iter(self.zip.values())))
        per_row = self.design is not None and self.design.noise == "per_row"
        return points, len(self.controllers) * points * (1 if per_row else self.seeds.count)

    def _check_seeds_and_size(self) -> list[Issue]:
        """Every seed an episode would use fits the 32-bit key, and the plan is not larger than
        ``max_points`` / ``max_episodes`` (checked before anything is built: a typo must not
        grow memory until the machine kills the process)."""
        points, episodes = self.plan_counts()
        per_row = self.design is not None and self.design.noise == "per_row"
        issues: list[Issue] = []
        last = self.seeds.start + (points if per_row else self.seeds.count) - 1
        if last > SEED_MAX:
            if per_row:
                issues.append(
                    Issue(
                        "seeds.start",
                        f"given {self.seeds.start}: with design.noise: per_row row i runs "
                        f"seed seeds.start + i, and the last of the design's {points} rows would run seed "
                        f"{last} > {SEED_MAX} (2**32 - 1), which repeats seed {last % 2**32}'s noise; "
                        f"lower seeds.start to at most {SEED_MAX - points + 1}",
                    )
                )
            else:
                issues.append(
                    Issue(
                        "seeds.count",
                        f"given {self.seeds.count} with seeds.start = {self.seeds.start}: "
                        f"the last seed {last} exceeds {SEED_MAX} (2**32 - 1), where the noise would "
                        f"repeat seed {last % 2**32}'s; lower seeds.count or seeds.start",
                    )
                )
        if self.design is not None:
            where, what = "design.n", f"design.n = {self.design.n} gives {points} design rows"
        else:
            sizes = [(f"grid.{p}", len(v)) for p, v in self.grid.items()]
            sizes += [("zip", len(next(iter(self.zip.values()))))] if self.zip else []
            where = max(sizes, key=lambda x: x[1])[0] if sizes else "grid"
            if where.startswith("grid."):
                where = "grid"
            what = f"{points} grid points (" + " x ".join(f"{k}: {n}" for k, n in sizes) + ")" if sizes else ""
        if points > self.max_points:
            issues.append(
                Issue(
                    where,
                    f"{what}, more than max_points = {self.max_points}; each point is validated and "
                    "held in memory (about 12 kB): make the study smaller, or raise max_points "
                    "deliberately (e.g. max_points=1000000 needs about 12 GB)",
                )
            )
        elif episodes > self.max_episodes:
            seeds = 1 if per_row else self.seeds.count
            factors = {"controllers": len(self.controllers), where: points, "seeds.count": seeds}
            key = max(factors, key=lambda k: factors[k])
            issues.append(
                Issue(
                    key,
                    f"the plan has {len(self.controllers)} controller(s) x {points} point(s) x "
                    f"{seeds} seed(s) = {episodes} episodes, more than max_episodes = {self.max_episodes}; "
                    "make the study smaller, or raise max_episodes deliberately (a key of the config "
                    "or an override, e.g. max_episodes=100000000)",
                )
            )
        return issues

    @property
    def numerics_backend(self) -> Literal["jax", "cpu"]:
        """The path that computes the episodes: ``backend``, or ``ray.inner_backend`` under ray."""
        return self.ray.inner_backend if self.backend == "ray" else self.backend

    def _backend_key(self) -> str:
        """The key that chose the numerics (for messages)."""
        return f"ray.inner_backend={self.ray.inner_backend}" if self.backend == "ray" else f"backend={self.backend}"

    def _check_ray(self) -> list[Issue]:
        """backend=ray needs the optional dependency; found without importing it."""
        if self.backend == "ray" and importlib.util.find_spec("ray") is None:
            return [Issue("backend", f"backend=ray needs Ray, which is not installed: {RAY_INSTALL_HINT}")]
        return []

    def _check_dtype(self) -> list[Issue]:
        """float32 is an option of the batched path; the CPU reference is float64 only."""
        if self.numerics_backend != "cpu":
            return []
        for where, values in (
            ("dtype", [self.dtype]),
            ("grid.dtype", self.grid.get("dtype", [])),
            ("zip.dtype", self.zip.get("dtype", [])),
        ):
            if "float32" in values:
                return [
                    Issue(
                        where,
                        f"float32 is an option of backend=jax; the cpu reference path "
                        f"(MuJoCo C + OSQP, {self._backend_key()}) is float64 only",
                    )
                ]
        return []

    def _check_solver(self) -> list[Issue]:
        """Each backend has its own QP solvers: OSQP on cpu (the reference), ADMM or the
        closed form on jax/ray; the closed form cannot express the 3-DOF shear rows."""
        solver = self.controller.solver
        if solver is None:
            return []
        allowed = ("osqp",) if self.numerics_backend == "cpu" else ("admm", "unconstrained")
        if solver not in allowed:
            return [
                Issue(
                    "controller.solver",
                    f"{solver!r} is not a solver of {self._backend_key()}; "
                    f"allowed: {', '.join(allowed)} (or leave it unset)",
                )
            ]
        if solver == "unconstrained" and any(
            BUILTINS[c].family == "coupled" for c in self.controllers if c in BUILTINS
        ):
            return [
                Issue(
                    "controller.solver",
                    "'unconstrained' ignores the 3-DOF shear rows; use admm for the coupled controllers",
                )
            ]
        return []

    def _check_boundary(
        self, base: dict, grid: Mapping[str, list[Any]], zipped: Mapping[str, list[Any]]
    ) -> list[Issue]:
        b = self.boundary
        assert b is not None
        issues: list[Issue] = []
        where = "boundary.parameter"
        leaf = LEAVES.get(b.parameter)
        if leaf is None:
            msg = _unknown_axis_message(b.parameter).replace("unknown grid axis", "unknown parameter")
            return [Issue(where, msg)]
        ann = leaf.info.annotation
        if ann not in (float, int):
            issues.append(
                Issue(
                    where,
                    f"`{b.parameter}` is {describe_field(leaf.info, b.parameter)}; the boundary "
                    "parameter must be a number (a float key, e.g. plant.mass_ratio)",
                )
            )
        elif ann is int:
            issues.append(
                Issue(
                    where,
                    f"`{b.parameter}` is an integer key; k-section needs a continuous (float) "
                    "parameter: give the integer values as a grid axis instead",
                )
            )
        elif b.parameter in _TICK_KEYS:
            issues.append(
                Issue(
                    where,
                    f"`{b.parameter}` is quantised to whole {self.plant.timestep_s * 1e3:g} ms ticks, "
                    "so it has no continuous boundary; give its values as a grid axis instead",
                )
            )
        elif b.parameter == "plant.timestep_s":
            issues.append(
                Issue(
                    where,
                    "`plant.timestep_s` sets the tick, and latencies must be whole ticks of it, "
                    "so it has no continuous boundary; give its values as a grid axis instead",
                )
            )
        for kind, axes in (("grid", grid), ("zip", zipped)):
            if b.parameter in axes:
                issues.append(
                    Issue(
                        f"{kind}.{b.parameter}",
                        f"`{b.parameter}` is the boundary parameter; it cannot "
                        f"also be a {kind} axis (remove it from `{kind}`)",
                    )
                )
        if issues:
            return issues
        lo, hi = b.bracket
        for i, v in enumerate(b.bracket):
            try:
                validate_leaf(base, leaf, v)
            except ValidationError as e:
                why = "; ".join(_strip_value_error(x["msg"]) for x in e.errors())
                issues.append(
                    Issue(
                        f"boundary.bracket[{i}]",
                        f"given {fmt_value(v)}: {why} "
                        f"(allowed for {b.parameter}: {describe_field(leaf.info, b.parameter)})",
                    )
                )
        if not lo < hi:
            issues.append(
                Issue(
                    "boundary.bracket", f"given {fmt_value(list(b.bracket))}: must be increasing, [lo, hi] with lo < hi"
                )
            )
        elif not b.tol < hi - lo:
            issues.append(
                Issue(
                    "boundary.tol",
                    f"given {fmt_value(b.tol)}: must be smaller than the bracket width "
                    f"{hi - lo:g}, or nothing is searched",
                )
            )
        issues += self._check_condition(b.parsed, grid, zipped)
        return issues

    def _check_gradient_outputs(self) -> list[Issue]:
        """Each ``gradient.outputs`` name is a metric of the controllers' DOF (with "did you
        mean"); whether it is differentiable is :func:`mcengine.studies.gradient.check`'s."""
        dofs = self._builtin_dofs() or {self.plant.dof}
        return [
            issue
            for i, name in enumerate(self.gradient.outputs)
            if name not in ("status", "t_fail_s", "failed")
            for issue in [metric_name_issue(f"gradient.outputs[{i}]", name, dofs, self.task.hover_only)]
            if issue is not None
        ]

    def _check_condition(
        self, cond: Condition, grid: Mapping[str, list[Any]], zipped: Mapping[str, list[Any]]
    ) -> list[Issue]:
        if cond.on_status:
            return []
        from mcengine.metrics import WINDOWS

        dofs = self._builtin_dofs()
        unknown = metric_name_issue("boundary.condition", cond.lhs, dofs) if dofs else None
        if unknown is not None:
            return [unknown]
        durations = grid.get("duration_s") or zipped.get("duration_s") or [self.duration_s]
        for w in WINDOWS:
            if f"_{w}_" in cond.lhs:
                start = getattr(self.task, f"{w}_window_s")[0]
                if min(durations) <= start:
                    return [
                        Issue(
                            "boundary.condition",
                            f"{cond.lhs!r} is measured in the {w} window, which starts at "
                            f"task.{w}_window_s[0] = {start:g} s, but duration_s = {min(durations):g} s ends "
                            "before it (the metric would be NaN); lengthen duration_s or move the window",
                        )
                    ]
        return []

    # -- public methods

    def base_params(self) -> Params:
        """The file's Params sections (defaults <- file), before any grid point."""
        return Params(**{k: getattr(self, k) for k in Params.model_fields})

    @property
    def axes(self) -> tuple[str, ...]:
        """Result columns for the grid: grid paths in file order, then zip paths;
        for a design: design_row, design_block, then the sampled paths in file order."""
        if self.design is not None:
            return ("design_row", "design_block", *self.design.parameters)
        return tuple(self.grid) + tuple(self.zip)


_TICK_KEYS = ("sensor.latency_ms", "controller.latency_ms", "sensor.rate_hz")
"""Keys that :class:`Params` requires to be whole ticks (no continuum to bisect)."""


# --------------------------------------------------------------------------- design checks


def _numeric_type(leaf) -> type | None:
    """float or int for a numeric leaf (``float | None`` counts as float), else None."""
    import types
    import typing

    ann = leaf.info.annotation
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(ann) if a is not type(None)]
        ann = rest[0] if len(rest) == 1 else None
    return ann if ann in (float, int) else None


def design_issues(config: StudyConfig, base: dict) -> list[Issue]:
    """Every problem of ``config.design`` in the context of the whole study (dotted paths).

    Whether a sampled key changes the compiled rollout (a structural key) needs the
    rollout: :func:`mcengine.studies.preflight.check_runtime` checks it, before any compute."""
    d = config.design
    assert d is not None
    issues: list[Issue] = []
    if config.grid or config.zip:
        given = ", ".join([f"grid.{k}" for k in config.grid] + [f"zip.{k}" for k in config.zip])
        issues.append(
            Issue(
                "design",
                f"a design replaces grid: and zip: (its rows are the points); remove {given} "
                "or sample them as design.parameters",
            )
        )
    if d.method == "sobol":
        why = power_of_two_issue(
            d.n,
            4,
            "sobol needs a power of two >= 4 (the Sobol' sequence's balance properties, and the n/4, "
            "n/2 convergence prefixes)",
        )
        if why:
            issues.append(Issue("design.n", why))
    if d.method == "morris" and d.n < 2:
        issues.append(Issue("design.n", f"given {d.n}: morris needs at least 2 trajectories"))
    if d.method == "latin" and d.n < 2:
        issues.append(Issue("design.n", f"given {d.n}: a Latin hypercube needs at least 2 rows"))
    if d.second_order and d.method != "sobol":
        issues.append(Issue("design.second_order", f"second-order indices are a sobol option, not {d.method}"))
    if d.method == "sobol" and d.second_order and len(d.parameters) < 2:
        issues.append(Issue("design.second_order", "second-order indices need at least 2 parameters"))
    if d.noise == "per_row" and config.seeds.count != 1:
        issues.append(
            Issue(
                "seeds.count",
                f"given {config.seeds.count}: with design.noise: per_row, row i runs seed "
                "seeds.start + i, so seeds.count must be 1 (use noise: common to run every seed on every row)",
            )
        )

    for path, p in d.parameters.items():
        where = f"design.parameters.{path}"
        leaf = LEAVES.get(path)
        if leaf is None:
            issues.append(Issue(where, _unknown_axis_message(path).replace("grid axis", "design parameter")))
            continue
        kind = _numeric_type(leaf)
        if kind is None:
            issues.append(
                Issue(
                    where,
                    f"`{path}` is not a numeric key ({describe_field(leaf.info, path)}); "
                    "a design samples numbers only (use a separate study per choice)",
                )
            )
            continue
        lo, hi = p.bounds
        if not lo < hi:
            issues.append(
                Issue(where, f"bounds {fmt_value([lo, hi])} are empty or inverted; give [lo, hi] with lo < hi")
            )
            continue
        if kind is int and p.step is None:
            issues.append(Issue(where, f"`{path}` is an integer key; give {{bounds: [lo, hi], step: 1}}"))
            continue
        if p.step is not None and p.step > hi - lo:
            issues.append(
                Issue(f"{where}.step", f"step {fmt_value(p.step)} is larger than hi - lo = {fmt_value(hi - lo)}")
            )
            continue
        if p.step is not None and d.method == "morris" and n_levels(lo, hi, p.step) < d.levels:
            issues.append(
                Issue(
                    f"{where}.step",
                    f"gives {n_levels(lo, hi, p.step)} levels, fewer than design.levels = "
                    f"{d.levels}: some Morris steps would not move it (use a smaller step or fewer levels)",
                )
            )
            continue
        for name, v in zip(("lo", "hi"), extremes(p)):
            try:
                validate_leaf(base, leaf, int(round(v)) if kind is int else v)
            except ValidationError as e:
                why = "; ".join(_strip_value_error(x["msg"]) for x in e.errors())
                issues.append(
                    Issue(
                        where,
                        f"{name} = {fmt_value(v)} is not a valid value: {why} "
                        f"(allowed: {describe_field(leaf.info, path)})",
                    )
                )
    dofs = config._builtin_dofs() or {config.plant.dof}
    seen: set[str] = set()
    for i, name in enumerate(d.outputs):
        if name in seen:
            issues.append(Issue(f"design.outputs[{i}]", f"output {name!r} is listed twice"))
        seen.add(name)
        if name == "failed":
            issues.append(
                Issue(f"design.outputs[{i}]", "`failed` (the failure indicator) is always analysed; do not list it")
            )
            continue
        unknown = metric_name_issue(f"design.outputs[{i}]", name, dofs)
        if unknown is not None:
            issues.append(unknown)
        else:
            issues += _window_issues(config, i, name)
    return issues


def _window_issues(config: StudyConfig, i: int, name: str) -> list[Issue]:
    """An output measured in a window that starts at or after the episode's end is NaN on
    every row (no tick in the window), so the analysis would have nothing to analyse; the
    boundary and gradient commands refuse such a metric the same way. With ``duration_s``
    sampled, its lower bound is the shortest episode."""
    from mcengine.metrics import METRICS

    windows = {m.window for m in METRICS if m.name == name} - {"all"}
    sampled = config.design.parameters.get("duration_s")
    shortest, which = (
        (sampled.bounds[0], "the lower bound of design.parameters.duration_s")
        if sampled is not None
        else (config.duration_s, "duration_s")
    )
    for w in sorted(windows):
        start = getattr(config.task, f"{w}_window_s")[0]
        if shortest <= start:
            return [
                Issue(
                    f"design.outputs[{i}]",
                    f"{name!r} is measured in the {w} window, which starts at "
                    f"task.{w}_window_s[0] = {start:g} s, but {which} = {shortest:g} s ends the episode "
                    "before it (the output would be NaN on every row); lengthen duration_s or move the window",
                )
            ]
    return []


# --------------------------------------------------------------------------- pydantic -> Issue


@dataclass(frozen=True)
class _Where:
    """Where a pydantic error points, in the user's terms (see :func:`_resolve`)."""

    loc: tuple[Any, ...]  # the user's key path: no union-member tags, no "[key]"
    info: FieldInfo | None  # the field the path ends at (or indexes into), if any
    container: type[BaseModel] | None  # the model the last part is a key of
    model: type[BaseModel] | None  # the section model the path ends at, if any
    union_at: int | None  # len(loc) where pydantic tried the members of a union
    key_error: bool  # the error is about a mapping key itself (e.g. not a string)


def _unwrap(ann: Any) -> Any:
    while typing.get_origin(ann) is Annotated:
        ann = typing.get_args(ann)[0]
    return ann


def _members(ann: Any) -> list[Any] | None:
    """The non-None members of a union annotation, or None if it is not one."""
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        return [a for a in typing.get_args(ann) if a is not type(None)]
    return None


def _resolve(loc: Sequence[Any]) -> _Where:
    """Follow a pydantic ``loc`` through StudyConfig's annotations.

    Pydantic inserts the tag of the member it tried into the loc of a union
    (``devices.literal['all']``, ``devices.list[constrained-int]``); those are dropped,
    since a user never wrote them. ``X | None`` adds no tag. Mapping values (``grid``'s
    lists, ``design.parameters``' entries) are followed so the model of a
    ``design.parameters.<path>`` entry is known."""
    ann: Any = StudyConfig
    info: FieldInfo | None = None
    container: type[BaseModel] | None = None
    clean: list[Any] = []
    union_at: int | None = None
    key_error = False
    for part in loc:
        if part == "[key]":
            key_error = True
            continue
        ann = _unwrap(ann)
        members = _members(ann)
        if members is not None and len(members) >= 2 and isinstance(part, str):
            union_at = len(clean) if union_at is None else union_at
            ann = Any  # which member it was is not followed further
            continue
        if members is not None:
            ann = _unwrap(members[0]) if members else Any
        container = None
        if _is_model(ann) and isinstance(part, str):
            container = ann
            info = ann.model_fields.get(part)
            ann = info.annotation if info is not None else Any
        elif typing.get_origin(ann) is dict and isinstance(part, str):
            args = typing.get_args(ann)
            ann = args[1] if args else Any
            info = None  # a user's key (a grid axis, a sampled path), not a field
        elif typing.get_origin(ann) in (list, tuple) and isinstance(part, int):
            args = typing.get_args(ann)
            if typing.get_origin(ann) is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
                ann = args[part] if part < len(args) else Any
            else:
                ann = args[0] if args else Any
        else:
            ann = Any
            if not isinstance(part, int):
                info = None
        clean.append(part)
    return _Where(tuple(clean), info, container, _section_model(_unwrap(ann)), union_at, key_error)


def _field_at(loc: Sequence[Any]) -> tuple[FieldInfo | None, type[BaseModel] | None]:
    """The FieldInfo at ``loc`` inside StudyConfig and the model that holds it."""
    w = _resolve(loc)
    return w.info, w.container


def _model_at(loc: Sequence[Any]) -> type[BaseModel] | None:
    """The section model at ``loc`` (StudyConfig itself for the top level)."""
    return _resolve(loc).model if loc else StudyConfig


_MISMATCH = ("literal_error", "is_instance_of", "enum", "none_required", "union_tag_invalid")


def _is_mismatch(typ: str) -> bool:
    """A union member that did not even have the right type (as opposed to a member of the
    right type whose value is out of range, which is the informative error)."""
    return typ in _MISMATCH or typ.endswith(("_type", "_parsing"))


_PATH_PREFIX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*): (.+)$", re.S)


def _top_level_issue(msg: str) -> Issue:
    """A model validator's error (loc ``()``): its message names the key (``sensor.rate_hz: ...``)
    by convention; the input is the whole config, so it is never dumped."""
    m = _PATH_PREFIX.match(msg)
    if m and (m.group(1) in LEAVES or m.group(1) in StudyConfig.model_fields):
        return Issue(m.group(1), m.group(2))
    return Issue("", msg)


def issues_from_validation_error(err: ValidationError) -> list[Issue]:
    """Turn pydantic's errors into one sentence per offending key path.

    Union members are judged together: where one member had the right type (``devices: 0``
    is an integer, just too small) only its error is reported; where none did, one sentence
    lists what each would have needed. Given values are shortened (:func:`fmt_value`)."""
    resolved = [(e, _resolve(e["loc"])) for e in err.errors()]
    groups: dict[tuple[Any, ...], list[tuple[dict, _Where]]] = {}
    for e, w in resolved:
        if w.union_at is not None:
            groups.setdefault(w.loc[: w.union_at], []).append((e, w))
    issues: list[Issue] = []
    done: set[tuple[Any, ...]] = set()
    for e, w in resolved:
        if w.union_at is not None:
            root = w.loc[: w.union_at]
            group = groups[root]
            telling = [(x, y) for x, y in group if len(y.loc) > y.union_at or not _is_mismatch(x["type"])]
            if telling:
                if (e, w) in telling:
                    issues.append(_issue(e, w))
                continue
            if root in done:
                continue
            done.add(root)
            rw = _resolve(root)
            allowed = f" (allowed: {describe_field(rw.info, _loc_path(root))})" if rw.info is not None else ""
            wanted = "; or ".join(dict.fromkeys(_strip_value_error(x["msg"]) for x, _ in group))
            issues.append(Issue(_loc_path(root), f"given {fmt_value(e.get('input'))}: {wanted}{allowed}"))
            continue
        issues.append(_issue(e, w))
    return issues


def _issue(e: dict, w: _Where) -> Issue:
    """One pydantic error (not a union's) as an Issue."""
    loc = w.loc
    path = _loc_path(loc)
    typ = e["type"]
    given = e.get("input")
    if not loc:
        return _top_level_issue(_strip_value_error(e["msg"]))
    if w.key_error or typ == "invalid_key":
        where = _loc_path(loc[:-1])
        key = str(loc[-1])
        return Issue(
            f"{where}.{key}" if where else key,
            f"the key {fmt_value(loc[-1])} must be a string ({_strip_value_error(e['msg'])}); quote it in the YAML",
        )
    if typ == "extra_forbidden":
        parent = _model_at(loc[:-1])
        name = str(loc[-1])
        valid = list(parent.model_fields) if parent is not None else []
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" (did you mean `{_loc_path(loc[:-1] + (close[0],))}`?)" if close else ""
        where = f"`{_loc_path(loc[:-1])}`" if loc[:-1] else "the top level"
        what = "unknown key" + (" (an empty key)" if name == "" else "")
        if not valid:
            return Issue(path, f"{what}: {where} takes no keys")
        return Issue(path, f"{what}{hint}; valid keys at {where}: {', '.join(valid)}")
    leaf_path = _loc_path(x for x in loc if isinstance(x, str))
    allowed = f" (allowed: {describe_field(w.info, leaf_path)})" if w.info is not None else ""
    if typ == "missing":
        if isinstance(loc[-1], int):
            return Issue(_loc_path(loc[:-1]), f"too few items, item [{loc[-1]}] is missing{allowed}")
        return Issue(path, f"required key is missing{allowed}")
    if typ in ("model_type", "model_attributes_type") and w.model is not None:
        keys = ", ".join(w.model.model_fields)
        return Issue(path, f"given {fmt_value(given)}: must be a mapping (section) with keys: {keys}")
    return Issue(path, f"given {fmt_value(given)}: {_strip_value_error(e['msg'])}{allowed}")
