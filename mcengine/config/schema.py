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
"""

from __future__ import annotations

import difflib
import importlib.util
import json
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo

from mcengine.control.registry import CONTROLLERS
from mcengine.params import Params

__all__ = [
    "ConfigError",
    "Issue",
    "RaySettings",
    "SeedRange",
    "StudyConfig",
    "LEAVES",
    "issues_from_validation_error",
]

# --------------------------------------------------------------------------- errors


@dataclass(frozen=True)
class Issue:
    """One problem in a config: the dotted key path and a sentence about it."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"`{self.path}`: {self.message}" if self.path else self.message


class ConfigError(Exception):
    """A config that cannot run. ``str()`` is the message for the user (no traceback).

    Deliberately not a ``ValueError``: raised inside a pydantic validator it passes
    through unchanged, keeping its key paths.
    """

    def __init__(self, issues: Sequence[Issue] | str, source: str | None = None):
        self.issues: list[Issue] = [Issue("", issues)] if isinstance(issues, str) else list(issues)
        self.source = source
        super().__init__(str(self))

    def with_source(self, source: str | None) -> "ConfigError":
        return ConfigError(self.issues, source or self.source)

    def __str__(self) -> str:
        head = f"{self.source}: " if self.source else ""
        if len(self.issues) == 1:
            return f"{head}invalid config: {self.issues[0]}"
        lines = [f"{head}invalid config ({len(self.issues)} problems):"]
        lines += [f"  - {i}" for i in self.issues]
        return "\n".join(lines)


def fmt_value(v: Any, limit: int = 60) -> str:
    """A given value as the user would have typed it (YAML/JSON-ish), shortened."""
    try:
        s = json.dumps(v, allow_nan=True, default=repr)
    except (TypeError, ValueError):
        s = repr(v)
    s = s.replace("Infinity", "inf").replace("NaN", "nan")
    return s if len(s) <= limit else s[: limit - 3] + "..."


# --------------------------------------------------------------------------- leaves of Params


@dataclass(frozen=True)
class Leaf:
    """One settable value of :class:`Params`, e.g. ``sensor.noise_um``."""

    path: str
    section: str | None  # None for top-level leaves such as ``duration_s``
    name: str
    info: FieldInfo


def _is_model(ann: Any) -> bool:
    return isinstance(ann, type) and issubclass(ann, BaseModel)


def _leaves() -> dict[str, Leaf]:
    out: dict[str, Leaf] = {}
    for sec, finfo in Params.model_fields.items():
        if _is_model(finfo.annotation):
            for name, fi in finfo.annotation.model_fields.items():
                out[f"{sec}.{name}"] = Leaf(f"{sec}.{name}", sec, name, fi)
        else:
            out[sec] = Leaf(sec, None, sec, finfo)
    return out


LEAVES: dict[str, Leaf] = _leaves()
"""Every dotted path that may be a grid/zip axis (and an override)."""


def describe_type(ann: Any) -> str:
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is Literal:
        return "one of " + ", ".join(fmt_value(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        parts = [describe_type(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (", or null" if type(None) in args else "")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {describe_type(args[0])}s"
        if args and all(a is args[0] for a in args):
            return f"a list of {len(args)} {describe_type(args[0])}s"
        return f"a list of {len(args)} items"
    if origin is list:
        return f"a list of {describe_type(args[0])}s" if args else "a list"
    if origin is dict:
        return "a mapping"
    if ann is bool:
        return "true/false"
    if ann is int:
        return "integer"
    if ann is float:
        return "number"
    if ann is str:
        return "string"
    if _is_model(ann):
        return "a section with keys " + ", ".join(ann.model_fields)
    return getattr(ann, "__name__", str(ann))


_BOUNDS = ((annotated_types.Gt, "gt", ">"), (annotated_types.Ge, "ge", ">="), (annotated_types.Lt, "lt", "<"), (annotated_types.Le, "le", "<="))


def describe_field(info: FieldInfo, path: str | None = None) -> str:
    """'number >= 0 (surface sensor noise σ per axis; default 5.0)'."""
    ann = info.annotation
    args = typing.get_args(ann)
    nullable = typing.get_origin(ann) in (typing.Union, types.UnionType) and type(None) in args
    if nullable:
        rest = [a for a in args if a is not type(None)]
        ann = rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]
    text = describe_type(ann)
    bounds = []
    for m in info.metadata:
        for cls, attr, op in _BOUNDS:
            if isinstance(m, cls):
                bounds.append(f"{op} {fmt_value(getattr(m, attr))}")
        if isinstance(m, annotated_types.MinLen):
            bounds.append(f"with at least {m.min_length}")
    if bounds:
        text += " " + " and ".join(bounds)
    if path is not None and text.startswith("number"):
        text += ", finite" if path != "controller.f_max_mN" else ", inf allowed"
    if nullable:
        text += ", or null"
    extra = []
    if info.description:
        extra.append(info.description)
    if not info.is_required():
        extra.append(f"default {fmt_value(info.get_default(call_default_factory=True))}")
    return text + (f" ({'; '.join(extra)})" if extra else "")


# --------------------------------------------------------------------------- the models


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SeedRange(_Frozen):
    """Seeds ``start, start+1, ..., start+count-1``; each one fixes every random stream."""

    start: StrictInt = Field(0, ge=0, description="first seed")
    count: StrictInt = Field(1, ge=1, description="number of seeds")

    @property
    def values(self) -> range:
        return range(self.start, self.start + self.count)


RAY_INSTALL_HINT = 'pip install -e ".[ray]"'


class RaySettings(_Frozen):
    """``ray:`` -- how ``backend: ray`` runs the chunks (execution only, except ``inner_backend``).

    The driver plans and commits chunks as every backend does; each chunk runs on one of
    ``actors`` long-lived Ray actors, which calls ``run_episodes(specs, inner_backend)``.
    """

    address: str | None = Field(
        None, min_length=1, description="existing Ray cluster (e.g. 'auto', 'host:6379', 'ray://host:10001'); "
        "null: the RAY_ADDRESS environment variable, else a local Ray instance is started")
    inner_backend: Literal["jax", "cpu"] = Field("jax", description="what each actor runs a chunk with")
    actors: int | None = Field(
        None, ge=1, strict=True, description="number of actors; null: one per GPU of the cluster, else one per cpus_per_actor CPUs")
    cpus_per_actor: float = Field(1.0, gt=0, description="Ray CPUs reserved by each actor")
    gpus_per_actor: float | None = Field(
        None, ge=0, le=1, description="Ray GPUs per actor; null: 1 where the cluster has GPUs, else 0; "
        "below 1 actors share a GPU (JAX preallocation is then turned off)")
    max_restarts: StrictInt = Field(3, ge=-1, description="restarts of a dead actor (-1: unlimited)")
    max_task_retries: StrictInt = Field(
        3, ge=-1, description="re-runs of a chunk whose actor died while running it (-1: unlimited)")


def _loc_path(loc: Iterable[Any]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part == "[key]":
            continue
        else:
            out += f".{part}" if out else str(part)
    return out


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
    seeds: SeedRange = Field(default_factory=SeedRange)
    backend: Literal["jax", "cpu", "ray"] = Field("jax", description="jax (batched), cpu (reference), ray")
    chunk_size: StrictInt = Field(64, ge=1, description="episodes per Parquet part (execution only)")
    out: str | None = Field(None, description="output directory; default results/<study>/ (execution only)")
    ray: RaySettings = Field(default_factory=RaySettings, description="settings of backend=ray")

    @field_validator("grid", "zip", "ray", mode="before")
    @classmethod
    def _none_is_empty(cls, v: Any) -> Any:
        return {} if v is None else v

    @model_validator(mode="after")
    def _check(self) -> "StudyConfig":
        issues: list[Issue] = []
        base = self.base_params().model_dump()
        grid = self._check_axes("grid", self.grid, base, issues)
        zipped = self._check_axes("zip", self.zip, base, issues)
        lengths = {p: len(v) for p, v in self.zip.items()}
        if len(set(lengths.values())) > 1:
            issues.append(
                Issue("zip", "all zip lists must have the same length; given "
                      + ", ".join(f"{p}: {n}" for p, n in lengths.items()))
            )
        for p in self.zip:
            if p in self.grid:
                issues.append(Issue(f"zip.{p}", f"`{p}` is both a grid axis and a zip axis; put it in one of them"))
        issues += self._check_controllers(grid, zipped)
        if issues:
            raise ConfigError(issues)
        # Store each axis value as its leaf validated it (5 -> 5.0, [1, 2] -> (1.0, 2.0)).
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "zip", zipped)
        return self

    # -- helpers used by _check

    @staticmethod
    def _check_axes(kind: str, axes: Mapping[str, list[Any]], base: dict, issues: list[Issue]) -> dict[str, list[Any]]:
        validated: dict[str, list[Any]] = {}
        for path, values in axes.items():
            where = f"{kind}.{path}"
            leaf = LEAVES.get(path)
            if leaf is None:
                issues.append(Issue(where, _unknown_axis_message(path)))
                continue
            if not values:
                issues.append(Issue(where, f"empty list; give at least one value ({describe_field(leaf.info, path)})"))
                continue
            out = []
            for i, v in enumerate(values):
                try:
                    out.append(validate_leaf(base, leaf, v))
                except ValidationError as e:
                    why = "; ".join(_strip_value_error(x["msg"]) for x in e.errors())
                    issues.append(
                        Issue(f"{where}[{i}]", f"given {fmt_value(v)}: {why} (allowed: {describe_field(leaf.info, path)})")
                    )
                    out.append(v)
            if kind == "grid":  # a repeated grid value would only duplicate episodes
                seen: dict[str, int] = {}
                for i, v in enumerate(out):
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
            spec = CONTROLLERS.get(name)
            if spec is None:
                close = difflib.get_close_matches(name, CONTROLLERS, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                issues.append(Issue(where, f"unknown controller {name!r}{hint}; known: {', '.join(CONTROLLERS)}"))
                continue
            if name in seen:
                issues.append(Issue(where, f"controller {name!r} is listed twice"))
            seen.add(name)
            if not spec.implemented:
                ready = [n for n, s in CONTROLLERS.items() if s.implemented]
                issues.append(Issue(where, f"controller {name!r} is not implemented yet; available now: {', '.join(ready)}"))
            bad = sorted({d for d in dofs if d != spec.dof})
            if bad:
                same = [n for n, s in CONTROLLERS.items() if s.dof == bad[0]]
                issues.append(
                    Issue(
                        where,
                        f"controller {name!r} is a {spec.dof}-DOF controller but {dof_src} = {bad[0]}; "
                        f"{bad[0]}-DOF controllers: {', '.join(same)} (or set plant.dof: {spec.dof})",
                    )
                )
        issues += self._check_solver()
        issues += self._check_dtype()
        issues += self._check_ray()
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
        for where, values in (("dtype", [self.dtype]), ("grid.dtype", self.grid.get("dtype", [])),
                              ("zip.dtype", self.zip.get("dtype", []))):
            if "float32" in values:
                return [Issue(where, f"float32 is an option of backend=jax; the cpu reference path "
                              f"(MuJoCo C + OSQP, {self._backend_key()}) is float64 only")]
        return []

    def _check_solver(self) -> list[Issue]:
        """Each backend has its own QP solvers: OSQP on cpu (the reference), ADMM or the
        closed form on jax/ray; the closed form cannot express the 3-DOF shear rows."""
        solver = self.controller.solver
        if solver is None:
            return []
        allowed = ("osqp",) if self.numerics_backend == "cpu" else ("admm", "unconstrained")
        if solver not in allowed:
            return [Issue("controller.solver", f"{solver!r} is not a solver of {self._backend_key()}; "
                          f"allowed: {', '.join(allowed)} (or leave it unset)")]
        if solver == "unconstrained" and any(CONTROLLERS[c].lateral == "mpc" for c in self.controllers
                                             if c in CONTROLLERS):
            return [Issue("controller.solver", "'unconstrained' ignores the 3-DOF shear rows; "
                          "use admm for the coupled controllers")]
        return []

    # -- public helpers

    def base_params(self) -> Params:
        """The file's Params sections (defaults <- file), before any grid point."""
        return Params(**{k: getattr(self, k) for k in Params.model_fields})

    @property
    def axes(self) -> tuple[str, ...]:
        """Result columns for the grid: grid paths in file order, then zip paths."""
        return tuple(self.grid) + tuple(self.zip)


def validate_leaf(base: dict, leaf: Leaf, value: Any) -> Any:
    """Validate ``value`` as ``leaf`` in the context of ``base`` (a Params dump); return it typed."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    if leaf.section is None:
        data[leaf.name] = value
        return getattr(Params.model_validate(data), leaf.name)
    data[leaf.section][leaf.name] = value
    return getattr(getattr(Params.model_validate(data), leaf.section), leaf.name)


def _strip_value_error(msg: str) -> str:
    return msg.removeprefix("Value error, ")


def _unknown_axis_message(path: str) -> str:
    close = difflib.get_close_matches(path, LEAVES, n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else "."
    head, _, _ = path.partition(".")
    model = Params.model_fields.get(head)
    if model is not None and _is_model(model.annotation):
        if path == head:
            return f"`{path}` is a section, not a value; use one of its keys, e.g. {head}.{next(iter(model.annotation.model_fields))}"
        valid = ", ".join(f"{head}.{k}" for k in model.annotation.model_fields)
        return f"unknown grid axis `{path}`{hint} Valid axes in `{head}`: {valid}"
    sections = ", ".join(k for k, f in Params.model_fields.items() if _is_model(f.annotation))
    tops = ", ".join(k for k, f in Params.model_fields.items() if not _is_model(f.annotation))
    return f"unknown grid axis `{path}`{hint} An axis is `<section>.<key>` with section one of {sections}, or one of: {tops}"


# --------------------------------------------------------------------------- pydantic -> Issue


def _field_at(loc: Sequence[Any]) -> tuple[FieldInfo | None, type[BaseModel] | None]:
    """The FieldInfo at ``loc`` inside StudyConfig and the model that holds it."""
    model: type[BaseModel] | None = StudyConfig
    info: FieldInfo | None = None
    parent = None
    for part in loc:
        if not isinstance(part, str) or model is None:
            return (info, parent) if isinstance(part, int) else (None, None)
        info = model.model_fields.get(part)
        if info is None:
            return None, model
        parent = model
        model = info.annotation if _is_model(info.annotation) else None
    return info, parent


def _model_at(loc: Sequence[Any]) -> type[BaseModel] | None:
    """The section model at ``loc`` (StudyConfig itself for the top level)."""
    if not loc:
        return StudyConfig
    info, _ = _field_at(loc)
    return info.annotation if info is not None and _is_model(info.annotation) else None


def issues_from_validation_error(err: ValidationError) -> list[Issue]:
    """Turn pydantic's errors into one sentence per offending key path."""
    issues: list[Issue] = []
    for e in err.errors():
        loc = tuple(p for p in e["loc"] if p != "[key]")
        path = _loc_path(loc)
        typ = e["type"]
        given = e.get("input")
        if typ == "extra_forbidden":
            parent = _model_at(loc[:-1])
            name = str(loc[-1])
            valid = list(parent.model_fields) if parent is not None else []
            close = difflib.get_close_matches(name, valid, n=1)
            hint = f" (did you mean `{_loc_path(loc[:-1] + (close[0],))}`?)" if close else ""
            where = f"`{_loc_path(loc[:-1])}`" if loc[:-1] else "the top level"
            issues.append(Issue(path, f"unknown key{hint}; valid keys at {where}: {', '.join(valid)}"))
            continue
        info, _ = _field_at(loc)
        leaf_path = _loc_path(l for l in loc if isinstance(l, str))
        allowed = f" (allowed: {describe_field(info, leaf_path)})" if info is not None else ""
        if typ == "missing":
            if loc and isinstance(loc[-1], int):
                issues.append(Issue(_loc_path(loc[:-1]), f"too few items, item [{loc[-1]}] is missing{allowed}"))
            else:
                issues.append(Issue(path, f"required key is missing{allowed}"))
            continue
        if typ == "model_type" or typ == "model_attributes_type":
            model = _model_at(loc)
            keys = ", ".join(model.model_fields) if model is not None else ""
            issues.append(Issue(path, f"given {fmt_value(given)}: must be a mapping (section) with keys: {keys}"))
            continue
        issues.append(Issue(path, f"given {fmt_value(given)}: {_strip_value_error(e['msg'])}{allowed}"))
    return issues

