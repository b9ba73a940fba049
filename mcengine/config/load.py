"""YAML file + ``KEY=VALUE`` overrides -> :class:`StudyConfig`, or one :class:`ConfigError`.

Order: the file is read with ``yaml.safe_load`` semantics (plus: a key repeated in
one mapping is an error, not silently the last one), then each override is applied
to the raw mapping, then everything is validated at once. Errors name the dotted
key path; where the offending value came from an override, the message says so.

Override syntax: ``KEY=VALUE`` where KEY is a dotted config path and VALUE is parsed
as YAML (``5`` int, ``1.5`` float, ``cpu`` string, ``[5, 10]`` list, ``null``,
``.inf``). ``grid.<path>`` / ``zip.<path>`` set one axis (its path may itself
contain dots: ``grid.sensor.noise_um=[5,10]``), and so do ``design.parameters.<path>``
(``design.parameters.plant.mass_ratio=[0.5,1.5]``). Note that PyYAML reads ``1e-3``
as a string; the models convert numeric strings, so that still works.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from mcengine.config.schema import ConfigError, Issue, StudyConfig, fmt_value, issues_from_validation_error

__all__ = ["ConfigError", "load_config", "load_yaml", "apply_overrides", "validate_config"]

_AXIS_KEYS = ("grid", "zip")


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects a key given twice in one mapping (with its line)."""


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
                    f"duplicate key {key!r} (first given on line {first_line[key] + 1})",
                    key_node.start_mark,
                )
            first_line[key] = key_node.start_mark.line
        except TypeError:  # unhashable key: let construct_mapping report it
            break
    return loader.construct_mapping(node, deep=True)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _yaml_error_text(err: yaml.YAMLError) -> str:
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    context, cmark = getattr(err, "context", None), getattr(err, "context_mark", None)
    if context and cmark is not None and (mark is None or cmark.line != mark.line or cmark.column != mark.column):
        context += f" started at line {cmark.line + 1}, column {cmark.column + 1}"
    return f"YAML syntax error{at}: {problem}" + (f" ({context})" if context else "")


def _parse_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass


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
            [Issue("", f"override {text!r} is not KEY=VALUE with a dotted KEY, e.g. seeds.count=30 or grid.sensor.noise_um=[5,10]")]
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
            raise ConfigError([Issue(key, f"override {text!r}: {_yaml_error_text(err)}")]) from None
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
                    [Issue(key, f"cannot set it: `{prefix}` is a value ({fmt_value(nxt)}), not a section (override {text!r})")]
                )
            node = nxt
        node[parts[-1]] = value
        origin[".".join(parts)] = text
    return data, origin


def _mention_override(issue: Issue, origin: dict[str, str]) -> Issue:
    for key, text in origin.items():
        if issue.path == key or issue.path.startswith((key + ".", key + "[")):
            return Issue(issue.path, f"{issue.message} [from override {text!r}]")
    return issue


def validate_config(raw: dict[str, Any], source: str | None = None, origin: dict[str, str] | None = None) -> StudyConfig:
    """Validate a raw mapping; raise one ConfigError listing every problem found."""
    origin = origin or {}
    try:
        return StudyConfig.model_validate(raw)
    except ValidationError as err:
        issues = issues_from_validation_error(err)
    except ConfigError as err:
        issues = err.issues
    raise ConfigError([_mention_override(i, origin) for i in issues], source=source)


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> StudyConfig:
    """Read, override and validate a study config (SPEC §7)."""
    raw = load_yaml(path)
    try:
        data, origin = apply_overrides(raw, overrides)
    except ConfigError as err:
        raise err.with_source(str(path)) from None
    return validate_config(data, source=str(path), origin=origin)
