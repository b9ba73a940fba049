"""Dotted parameter paths (the leaves of :class:`~mcengine.params.Params`), setting them,
and the config error type: the pieces every config module shares.

:data:`LEAVES` names every settable value (``sensor.noise_um``, ``duration_s``);
:func:`with_param` gives the :class:`Params` of a base with some of them set, validated
as a whole, which grid points, design rows, boundary brackets and finite-difference
points all use. :class:`ConfigError` is one config's list of :class:`Issue` (dotted key
path and a sentence). This module imports no other config module, so the schema, the
plan and the design checks can all import it.
"""

from __future__ import annotations

import difflib
import json
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import annotated_types
from pydantic import BaseModel, ConfigDict, ValidationError
from pydantic.fields import FieldInfo

from mcengine.params import Params

__all__ = [
    "ConfigError",
    "Issue",
    "LEAVES",
    "Leaf",
    "LeafContext",
    "SEED_MAX",
    "describe_field",
    "fmt_value",
    "key_text",
    "quote_text",
    "shorten",
    "validate_leaf",
    "with_param",
    "metric_name_issue",
]

# --------------------------------------------------------------------------- errors


MAX_LISTED = 10
"""At most this many problems are listed in a :class:`ConfigError`'s message ("... and N more")."""

ISSUE_LIMIT = 1000
"""Characters of one problem's sentence in a message (a longer one is cut with "...")."""

PATH_LIMIT = 120
"""Characters of a key path in a message (a user's key may be any length)."""

MESSAGE_BUDGET = 3500
"""Characters of the listed problems together; past it the rest are counted, not listed."""


def shorten(text: str, limit: int) -> str:
    """``text`` cut to at most ``limit`` characters, ending in "..." where it was cut."""
    return text if len(text) <= limit else text[: max(limit - 3, 0)] + "..."


def quote_text(text: str, limit: int = 80) -> str:
    """``text`` quoted (as ``repr``) for a message, at most about ``limit`` characters of it:
    an override of a thousand values is named by its start and its length."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def key_text(key: Any) -> str:
    """One key of a path as a message shows it: as written, or quoted (``''``, ``'count '``)
    where it is empty, has surrounding spaces, a backtick or characters that do not print."""
    s = str(key)
    if not s or s != s.strip() or "`" in s or not s.isprintable():
        return repr(s).replace("`", "\\x60")
    return s


def _path_text(path: str) -> str:
    """A whole key path for a message: never empty, never with a backtick, bounded."""
    if not path or path[:1].isspace() or "`" in path or not path.isprintable():
        path = key_text(path)
    return shorten(path, PATH_LIMIT)


@dataclass(frozen=True)
class Issue:
    """One problem in a config: the dotted key path and a sentence about it."""

    path: str
    message: str

    def __str__(self) -> str:
        message = shorten(self.message, ISSUE_LIMIT)
        return f"`{_path_text(self.path)}`: {message}" if self.path else message


class ConfigError(Exception):
    """A config that cannot run. ``str()`` is the message for the user (no traceback).

    Deliberately not a ``ValueError``: raised inside a pydantic validator it passes
    through unchanged, keeping its key paths.

    ``issues`` holds every problem found; the message lists the first :data:`MAX_LISTED`
    (within :data:`MESSAGE_BUDGET` characters) and counts the rest, so a list of a
    thousand bad values gives a message of a few lines, not megabytes.
    """

    def __init__(self, issues: Sequence[Issue] | str, source: str | None = None):
        self.issues: list[Issue] = [Issue("", issues)] if isinstance(issues, str) else list(issues)
        self.source = source
        super().__init__(str(self))

    def with_source(self, source: str | None) -> ConfigError:
        return ConfigError(self.issues, source or self.source)

    def __str__(self) -> str:
        head = f"{self.source}: " if self.source else ""
        if len(self.issues) == 1:
            return f"{head}invalid config: {self.issues[0]}"
        lines = [f"{head}invalid config ({len(self.issues)} problems):"]
        size = 0
        for n, issue in enumerate(self.issues):
            line = f"  - {issue}"
            if n and (n >= MAX_LISTED or size + len(line) > MESSAGE_BUDGET):
                lines.append(f"  ... and {len(self.issues) - n} more")
                break
            lines.append(line)
            size += len(line)
        return "\n".join(lines)


class _Full(Exception):
    """Raised inside :func:`fmt_value` once enough text was written."""


def _scalar_text(x: Any) -> str:
    try:
        return json.dumps(x, allow_nan=True)
    except (TypeError, ValueError):
        return json.dumps(repr(x))


def fmt_value(v: Any, limit: int = 60) -> str:
    """A given value as the user would have typed it (YAML/JSON-ish), shortened.

    Written piece by piece and abandoned once past the limit: a YAML alias bomb (a few
    lines of ``&a [*b, *b, ...]`` that expand to billions of items) or a cyclic
    value must still give a short message promptly, so this never serialises the
    whole value first (``json.dumps`` would)."""
    budget = 3 * limit + 16  # "Infinity" -> "inf" shortens afterwards
    parts: list[str] = []
    size = 0

    def emit(text: str) -> None:
        nonlocal size
        parts.append(text)
        size += len(text)
        if size > budget:
            raise _Full

    def walk(x: Any, depth: int) -> None:
        if depth > 32:
            emit("...")
        elif isinstance(x, Mapping):
            emit("{")
            for i, (k, item) in enumerate(x.items()):
                emit(", " if i else "")
                key = _scalar_text(k)
                emit(key if key.startswith('"') else json.dumps(key))
                emit(": ")
                walk(item, depth + 1)
            emit("}")
        elif isinstance(x, (list, tuple)):
            emit("[")
            for i, item in enumerate(x):
                emit(", " if i else "")
                walk(item, depth + 1)
            emit("]")
        else:
            emit(_scalar_text(x))

    cut = False
    try:
        walk(v, 0)
    except _Full:
        cut = True
    s = "".join(parts).replace("Infinity", "inf").replace("NaN", "nan")
    if cut or len(s) > limit:
        return s[: limit - 3] + "..."
    return s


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


def _section_model(ann: Any) -> type[BaseModel] | None:
    """The model of a section annotated ``Model`` or ``Model | None`` (the optional ``design:``,
    ``boundary:``)."""
    if _is_model(ann):
        return ann
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        models = [a for a in typing.get_args(ann) if _is_model(a)]
        if len(models) == 1 and type(None) in typing.get_args(ann):
            return models[0]
    return None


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


def _list_of(item: str) -> str:
    return f"a list of {item}s" if " " not in item else f"a list, each {item}"


def describe_type(ann: Any) -> str:
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is Annotated:  # e.g. Annotated[int, Field(ge=1)]: the type and its bounds
        bounds = [
            f"{op} {fmt_value(getattr(m, attr))}"
            for fi in args[1:]
            for m in (fi.metadata if isinstance(fi, FieldInfo) else [fi])
            for cls, attr, op in _BOUNDS
            if isinstance(m, cls)
        ]
        return describe_type(args[0]) + (" " + " and ".join(bounds) if bounds else "")
    if origin is Literal:
        return "one of " + ", ".join(fmt_value(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        parts = [describe_type(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (", or null" if type(None) in args else "")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _list_of(describe_type(args[0]))
        if args and all(a is args[0] for a in args):
            return f"a list of {len(args)} {describe_type(args[0])}s"
        return f"a list of {len(args)} items"
    if origin is list:
        return _list_of(describe_type(args[0])) if args else "a list"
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


_BOUNDS = (
    (annotated_types.Gt, "gt", ">"),
    (annotated_types.Ge, "ge", ">="),
    (annotated_types.Lt, "lt", "<"),
    (annotated_types.Le, "le", "<="),
)


def describe_field(info: FieldInfo, path: str | None = None) -> str:
    """'number >= 0 (surface sensor noise σ per axis; default 5.0)'."""
    ann = info.annotation
    args = typing.get_args(ann)
    nullable = typing.get_origin(ann) in (typing.Union, types.UnionType) and type(None) in args
    if nullable:
        rest = [a for a in args if a is not type(None)]
        ann = rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]  # noqa: UP007 - built at run time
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


class _Frozen(BaseModel):
    """A frozen config section that rejects unknown keys."""

    model_config = ConfigDict(frozen=True, extra="forbid")


SEED_MAX = 2**32 - 1
"""The largest seed an episode can use. The episode key is ``jax.random.fold_in(PRNGKey(ROOT),
seed)`` (:func:`mcengine.rollout.tick.episode_key`), which keeps the seed's low 32 bits:
seed ``2**32`` would repeat seed 0's noise bit for bit, so larger seeds are refused."""


# --------------------------------------------------------------------------- setting leaves


def _assign(point: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """``point``'s leaves split into top-level values and {section: {key: value}}; keys
    that are not leaves (``design_row``, ``design_block``) are left out."""
    top: dict[str, Any] = {}
    sections: dict[str, dict[str, Any]] = {}
    for path, value in point.items():
        leaf = LEAVES.get(path)
        if leaf is None:
            continue
        if leaf.section is None:
            top[leaf.name] = value
        else:
            sections.setdefault(leaf.section, {})[leaf.name] = value
    return top, sections


def with_param(base: Params | Mapping[str, Any], point: Mapping[str, Any], kept: dict | None = None) -> Params:
    """The :class:`Params` of ``base`` with ``point``'s leaves ({dotted path: value}) set,
    as ``Params.model_validate(base <- point)`` gives it; keys of ``point`` that are not
    leaves are ignored. ``ValidationError`` with the full key paths for an invalid result.

    ``base`` is a Params dump (validated whole, with ``point`` set) or a validated
    :class:`Params` (also a :class:`~mcengine.config.schema.StudyConfig`): then only the
    sections ``point`` touches are validated again, the others are the base's instances
    (pydantic does not validate those again), with ``Params``' own validator (the
    cross-section checks) run as always. Same result and errors, in about a quarter of the
    time: what an axis of 10^5 values needs. Touches no file.

    ``kept``: a dict the caller keeps across calls that set the same values on bases
    sharing a section instance (a derivative's shifted points): each such section is
    validated once and its instance shared, as the untouched sections are."""
    top, sections = _assign(point)
    if not isinstance(base, BaseModel):
        data = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
        for section, values in sections.items():
            data[section].update(values)
        return Params.model_validate({**data, **top})
    data = {k: getattr(base, k) for k in Params.model_fields}
    try:
        for section, values in sections.items():
            current = data[section]
            key = (section, id(current), tuple(values.items())) if kept is not None else None
            hit = kept.get(key) if key is not None and _hashable(key) else None
            if hit is not None and hit[0] is current:
                data[section] = hit[1]
                continue
            data[section] = type(current).model_validate({**current.model_dump(), **values})
            if key is not None and _hashable(key):
                kept[key] = (current, data[section])  # holds `current`: its id is not reused
    except ValidationError:  # raise it again with its whole path (sensor.noise_um, not noise_um)
        dump = {k: v.model_dump() if isinstance(v, BaseModel) else v for k, v in data.items()}
        return with_param({**dump, **{k: getattr(base, k).model_dump() for k in sections}}, point)
    return Params.model_validate({**data, **top})


def _hashable(x) -> bool:
    try:
        hash(x)
    except TypeError:
        return False
    return True


class LeafContext:
    """A valid base point (a Params dump) for validating many leaf values against it quickly
    (:func:`with_param` on its validated :class:`Params`)."""

    def __init__(self, base: dict):
        self.base = base
        self.base_params = Params.model_validate(base)

    def params(self, point: Mapping[str, Any]) -> Params:
        """:func:`with_param` of the base and ``point``."""
        return with_param(self.base_params, point)

    def validate(self, leaf: Leaf, value: Any) -> Any:
        return leaf_value(self.params({leaf.path: value}), leaf)


def leaf_value(params: Params, leaf: Leaf) -> Any:
    """The value of ``leaf`` in ``params``."""
    return getattr(params, leaf.name) if leaf.section is None else getattr(getattr(params, leaf.section), leaf.name)


def validate_leaf(base: dict | LeafContext, leaf: Leaf, value: Any) -> Any:
    """Validate ``value`` as ``leaf`` in the context of ``base`` (a Params dump, or a
    :class:`LeafContext` of one for many values); return it typed."""
    if isinstance(base, LeafContext):
        return base.validate(leaf, value)
    return leaf_value(with_param(base, {leaf.path: value}), leaf)


def _strip_value_error(msg: str) -> str:
    return msg.removeprefix("Value error, ")


def _unknown_axis_message(path: str) -> str:
    close = difflib.get_close_matches(path, LEAVES, n=3, cutoff=0.6) if len(path) <= PATH_LIMIT else []
    shown = shorten(key_text(path), PATH_LIMIT)
    hint = f"; did you mean {', '.join(close)}?" if close else "."
    head, _, _ = path.partition(".")
    model = Params.model_fields.get(head)
    if model is not None and _is_model(model.annotation):
        if path == head:
            first = next(iter(model.annotation.model_fields))
            return f"`{path}` is a section, not a value; use one of its keys, e.g. {head}.{first}"
        valid = ", ".join(f"{head}.{k}" for k in model.annotation.model_fields)
        return f"unknown grid axis `{shown}`{hint} Valid axes in `{head}`: {valid}"
    sections = ", ".join(k for k, f in Params.model_fields.items() if _is_model(f.annotation))
    tops = ", ".join(k for k, f in Params.model_fields.items() if not _is_model(f.annotation))
    return (
        f"unknown grid axis `{shown}`{hint} An axis is `<section>.<key>` with section one of {sections}, "
        f"or one of: {tops}"
    )


def metric_name_issue(where: str, name: str, dofs: Iterable[int], hover: bool = False) -> Issue | None:
    """None where ``name`` is a metric column of every DOF in ``dofs`` (``hover``: of the
    hover task), else the :class:`Issue` naming ``where``, with the closest metric name
    ("did you mean") and the metrics there are."""
    from mcengine.metrics import metric_columns

    ds = sorted(set(dofs))
    allowed = [m for m in metric_columns(ds[0], hover) if all(m in metric_columns(x, hover) for x in ds)]
    if name in allowed:
        return None
    close = difflib.get_close_matches(name, allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    label = "/".join(map(str, ds))
    return Issue(
        where,
        f"{name!r} is not a metric of the {label}-DOF controllers{hint}; {label}-DOF metrics: {', '.join(allowed)}",
    )
