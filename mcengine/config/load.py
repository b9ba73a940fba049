"""YAML file + ``KEY=VALUE`` overrides -> :class:`StudyConfig`, or one :class:`ConfigError`.

Order: the file is read with ``yaml.safe_load`` semantics (plus: a key repeated in
one mapping is an error, not silently the last one), then each override is applied
to the raw mapping, then everything is validated at once. Errors name the dotted
key path; where the offending value came from an override, the message says so.

Recorded traces: a relative ``surface.trace`` written in the config *file* (also as a
``grid``/``zip`` value of ``surface.trace``) is relative to the file's directory, so a
config and its trace can be moved or shared together and the study does not depend on
where it is started from; one given in an *override* on the command line is relative
to the current directory, as any path typed in a shell is. Either way the resolved
config holds the absolute path, and the config hash covers the trace's contents
(:func:`mcengine.results.provenance.config_hash`), not its path.

Override syntax: ``KEY=VALUE`` where KEY is a dotted config path and VALUE is parsed
as YAML (``5`` int, ``1.5`` float, ``cpu`` string, ``[5, 10]`` list, ``null``,
``.inf``). ``grid.<path>`` / ``zip.<path>`` set one axis (its path may itself
contain dots: ``grid.sensor.noise_um=[5,10]``), and so do ``design.parameters.<path>``
(``design.parameters.plant.mass_ratio=[0.5,1.5]``). Note that PyYAML reads ``1e-3``
as a string; the models convert numeric strings, so that still works.
"""

from __future__ import annotations

import copy
import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from mcengine.config.schema import (
    ISSUE_LIMIT,
    ConfigError,
    Issue,
    StudyConfig,
    fmt_value,
    issues_from_validation_error,
    quote_text,
    shorten,
)

__all__ = [
    "ConfigError",
    "load_config",
    "load_yaml",
    "mapping_overrides",
    "profile_overrides",
    "apply_overrides",
    "validate_config",
    "resolve_trace_paths",
    "trace_issues",
]

_AXIS_KEYS = ("grid", "zip")


_SafeBase = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
"""libyaml's parser where PyYAML was built with it (about 7x faster on a long override
list), else the pure-Python one. Construction is Python-side in both, with the same safe
constructors, so the duplicate-key check and the tag message below hold for either."""


class _StrictLoader(_SafeBase):  # type: ignore[misc, valid-type]
    """A safe loader that rejects a key given twice in one mapping (with its line)."""


class _PyStrictLoader(yaml.SafeLoader):
    """The same on the pure-Python parser, whose syntax errors are more telling (the
    character found, the alias's name, the column in a one-line override): used to
    explain a text the fast loader refused (see :func:`_parse_yaml`)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode) -> dict:
    loader.flatten_mapping(node)
    first_line: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            if key in first_line:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"duplicate key {shorten(repr(key), 80)} (first given on line {first_line[key] + 1})",
                    key_node.start_mark,
                )
            first_line[key] = key_node.start_mark.line
        except TypeError:  # unhashable key: let construct_mapping report it
            break
    return loader.construct_mapping(node, deep=True)


for _loader in {_StrictLoader, _PyStrictLoader}:
    _loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


_TAG_PREFIX = "tag:yaml.org,2002:"


def _yaml_error_text(err: yaml.YAMLError) -> str:
    """One sentence for a YAML problem. A rejected tag and a repeated key are valid YAML
    syntax that this loader refuses, so they are not called syntax errors."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    if isinstance(err, yaml.constructor.ConstructorError) and problem.startswith("duplicate key"):
        return f"{problem}{at}: give each key once (YAML would silently keep only the last)"
    tag = re.match(r"could not determine a constructor for the tag '([^']*)'", problem)
    if isinstance(err, yaml.constructor.ConstructorError) and tag:
        name = tag.group(1)
        name = "!!" + name[len(_TAG_PREFIX) :] if name.startswith(_TAG_PREFIX) else name
        return (
            f"unsupported YAML tag {shorten(repr(name), 80)}{at}: a config holds plain values only "
            "(mappings, lists, strings, numbers, true/false, null); tags that build objects are not read"
        )
    context, cmark = getattr(err, "context", None), getattr(err, "context_mark", None)
    if context and cmark is not None and (mark is None or cmark.line != mark.line or cmark.column != mark.column):
        context += f" started at line {cmark.line + 1}, column {cmark.column + 1}"
    return f"YAML syntax error{at}: {problem}" + (f" ({context})" if context else "")


_EXPLAIN_LIMIT = 16_000
"""Texts up to this many characters that libyaml's parser refuses are read again by the
pure-Python one for its message (well under a second at this size); longer ones keep
libyaml's. A constructor's error (a repeated key, a tag) is the same from either."""


def _parse_yaml(text: str) -> Any:
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a (C)SafeLoader subclass
    except yaml.constructor.ConstructorError:
        raise
    except yaml.YAMLError:
        if _StrictLoader.__mro__[1] is yaml.SafeLoader or len(text) > _EXPLAIN_LIMIT:
            raise
    return yaml.load(text, Loader=_PyStrictLoader)  # raises its own, more telling error (or reads it)


def load_yaml(path: str | Path) -> dict[str, Any]:
    """The raw mapping of a config file (no validation yet)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file {p}: {err}") from None
    try:
        raw = _parse_yaml(text)
    except yaml.YAMLError as err:
        raise ConfigError(_yaml_error_text(err), source=str(p)) from None
    if raw is None:
        raise ConfigError("the file is empty; a config needs at least `study:` and `controllers:`", source=str(p))
    if not isinstance(raw, dict):
        raise ConfigError(
            f"the top level must be a mapping of keys (study:, controllers:, ...), given {type(raw).__name__}",
            source=str(p),
        )
    return raw


def _split_override(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(
            [
                Issue(
                    "",
                    f"override {quote_text(text)} is not KEY=VALUE with a dotted KEY, "
                    "e.g. seeds.count=30 or grid.sensor.noise_um=[5,10]",
                )
            ]
        )
    return key, value


def apply_overrides(raw: dict[str, Any], overrides: Iterable[str]) -> tuple[dict[str, Any], dict[str, str]]:
    """Apply ``KEY=VALUE`` strings to a copy of ``raw``; also return {key path: override text}."""
    data = copy.deepcopy(raw)
    origin: dict[str, str] = {}
    for text in overrides:
        key, value_text = _split_override(text)
        try:
            value = _parse_yaml(value_text)
        except yaml.YAMLError as err:
            raise ConfigError([Issue(key, f"override {quote_text(text)}: {_yaml_error_text(err)}")]) from None
        parts = key.split(".")
        if parts[0] in _AXIS_KEYS and len(parts) > 1:  # the axis name is itself a dotted path
            parts = [parts[0], ".".join(parts[1:])]
        elif parts[:2] == ["design", "parameters"] and len(parts) > 2:  # so is a sampled parameter's
            parts = [*parts[:2], ".".join(parts[2:])]
        node: Any = data
        for depth, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                prefix = ".".join(parts[: depth + 1])
                raise ConfigError(
                    [
                        Issue(
                            key,
                            f"cannot set it: `{prefix}` is a value ({fmt_value(nxt)}), not a section "
                            f"(override {quote_text(text)})",
                        )
                    ]
                )
            node = nxt
        node[parts[-1]] = value
        origin[".".join(parts)] = text
    return data, origin


def _mention_override(issue: Issue, origin: dict[str, str]) -> Issue:
    """``issue`` with the override it came from named (its text cut to a bounded length;
    the sentence cut first, so the note survives)."""
    for key, text in origin.items():
        if issue.path == key or issue.path.startswith((key + ".", key + "[")):
            note = f" [from override {quote_text(text)}]"
            return Issue(issue.path, shorten(issue.message, ISSUE_LIMIT - len(note)) + note)
    return issue


def validate_config(
    raw: dict[str, Any], source: str | None = None, origin: dict[str, str] | None = None
) -> StudyConfig:
    """Validate a raw mapping; raise one ConfigError listing every problem found."""
    origin = origin or {}
    try:
        config = StudyConfig.model_validate(raw)
        issues = trace_issues(config)
        if not issues:
            return config
    except ValidationError as err:
        issues = issues_from_validation_error(err)
    except ConfigError as err:
        issues = err.issues
    raise ConfigError([_mention_override(i, origin) for i in issues], source=source)


def trace_issues(config: StudyConfig) -> list[Issue]:
    """Every recorded trace the config names (``surface.trace``, the values of a
    ``grid``/``zip`` axis ``surface.trace``) read and checked, once per file: I/O at the
    edge, so building :class:`~mcengine.params.Params` touches no file. The reasons are
    :func:`mcengine.scenario.recorded.load_trace`'s, under the key that names the file."""
    from mcengine.scenario.recorded import load_trace

    where: dict[str, list[str]] = {}
    if config.surface.trace is not None:
        where.setdefault(config.surface.trace, []).append(_TRACE)
    for kind, axes in (("grid", config.grid), ("zip", config.zip)):
        for i, v in enumerate(axes.get(_TRACE, [])):
            if isinstance(v, str):
                where.setdefault(v, []).append(f"{kind}.{_TRACE}[{i}]")
    issues: list[Issue] = []
    for path, keys in where.items():
        try:
            load_trace(path)
        except ValueError as err:
            issues += [Issue(k, str(err) if k == _TRACE else f"given {fmt_value(path)}: {err}") for k in keys]
    return issues


_TRACE = "surface.trace"


def resolve_trace_paths(raw: dict[str, Any], base_dir: str | Path) -> dict[str, Any]:
    """``raw`` with every relative trace path (``surface.trace``, and the values of a
    ``grid``/``zip`` axis ``surface.trace``) joined to ``base_dir``; anything not a string
    is left for validation to report."""

    def fix(v: Any) -> Any:
        return os.path.join(base_dir, v) if isinstance(v, str) and v and not os.path.isabs(v) else v

    data = dict(raw)
    surface = data.get("surface")
    if isinstance(surface, dict) and "trace" in surface:
        data["surface"] = {**surface, "trace": fix(surface["trace"])}
    for kind in ("grid", "zip"):
        axes = data.get(kind)
        if isinstance(axes, dict) and isinstance(axes.get(_TRACE), list):
            data[kind] = {**axes, _TRACE: [fix(v) for v in axes[_TRACE]]}
    return data


def profile_overrides(paths: Iterable[str | Path]) -> list[str]:
    """``KEY=VALUE`` overrides of profile files, in order: each a YAML mapping of config
    sections (``configs/profiles/paper_fit.yaml``), its nested keys joined with dots."""
    out: list[str] = []
    for path in paths:
        p = Path(path)
        try:
            raw = _parse_yaml(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"profile file not found: {p}") from None
        except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
            raise ConfigError(f"cannot read profile file {p}: {err}") from None
        except yaml.YAMLError as err:
            raise ConfigError(_yaml_error_text(err), source=str(p)) from None
        if not isinstance(raw, dict) or not raw:
            raise ConfigError(
                "a profile is a non-empty mapping of config keys (controller:, plant:, ...)", source=str(p)
            )

        out += mapping_overrides(raw)
    return out


def mapping_overrides(mapping: dict[str, Any]) -> list[str]:
    """``KEY=VALUE`` overrides that set what a nested mapping of config keys holds (nested
    keys joined with dots, values written as JSON, which YAML reads back as they were)."""
    out: list[str] = []

    def flat(node: dict, prefix: str) -> None:
        for k, v in node.items():
            if isinstance(v, dict) and v:
                flat(v, f"{prefix}{k}.")
            else:
                out.append(f"{prefix}{k}={json.dumps(v)}")

    flat(mapping, "")
    return out


def load_config(path: str | Path, overrides: Sequence[str] = (), profiles: Sequence[str | Path] = ()) -> StudyConfig:
    """Read, override and validate a study config (SPEC §7).

    ``profiles``: profile files (:func:`profile_overrides`) applied before ``overrides``,
    which win. Trace paths of the file resolve against its directory, those of
    ``overrides`` against the current directory (see the module docstring)."""
    raw = resolve_trace_paths(load_yaml(path), os.path.dirname(os.path.abspath(path)))
    overrides = [*profile_overrides(profiles), *overrides]
    try:
        data, origin = apply_overrides(raw, overrides)
    except ConfigError as err:
        raise err.with_source(str(path)) from None
    return validate_config(data, source=str(path), origin=origin)
