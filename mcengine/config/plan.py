"""The deterministic, ordered episode list of a study, and its chunks.

Order (outermost first): controllers (as listed) x grid points x seeds. Grid points
are the cartesian product of the ``grid`` axes in file order (first axis slowest),
with the ``zip`` lists as one more, innermost, axis. ``episode_id`` is the index in
this list. Each episode's :class:`Params` is built by
``Params.model_validate(defaults <- file sections <- grid point)``, so a
combination that no single value betrays (e.g. two sensor keys that only clash
together) is still rejected here, before anything runs.

With a ``design:`` the points are the design's rows in SALib's order (each carrying
``design_row`` and ``design_block``, which become result columns with the sampled
values); ``noise: per_row`` gives row i the one seed ``seeds.start + i``.

Everything random derives from ``seed`` alone (the numerics guarantee it): results
are paired across controllers and grid points and do not depend on chunking.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from pydantic import ValidationError

from mcengine.config.schema import LEAVES, ConfigError, Issue, StudyConfig, fmt_value, issues_from_validation_error
from mcengine.episode import EpisodeSpec
from mcengine.params import Params

__all__ = ["Plan", "make_plan", "grid_points", "params_at"]


def grid_points(config: StudyConfig) -> list[dict[str, Any]]:
    """Every grid point as {dotted path: value}, in plan order."""
    axes: list[list[dict[str, Any]]] = [[{path: v} for v in values] for path, values in config.grid.items()]
    if config.zip:
        paths = list(config.zip)
        axes.append([dict(zip(paths, row)) for row in zip(*config.zip.values())])
    return [{k: v for part in combo for k, v in part.items()} for combo in itertools.product(*axes)]


def params_at(base: dict[str, Any], point: Mapping[str, Any]) -> Params:
    """``Params.model_validate(base <- point)``; keys of ``point`` that are not leaves
    (``design_row``, ``design_block``) are ignored."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for path, value in point.items():
        leaf = LEAVES.get(path)
        if leaf is None:
            continue
        if leaf.section is None:
            data[leaf.name] = value
        else:
            data[leaf.section][leaf.name] = value
    return Params.model_validate(data)


@dataclass(frozen=True)
class Plan:
    config: StudyConfig
    points: tuple[Mapping[str, Any], ...]
    params: tuple[Params, ...]  # one per point
    episodes: tuple[EpisodeSpec, ...]
    chunk_size: int

    @property
    def axes(self) -> tuple[str, ...]:
        return self.config.axes

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_chunks(self) -> int:
        return -(-len(self.episodes) // self.chunk_size)

    def chunk_range(self, index: int) -> range:
        if not 0 <= index < self.n_chunks:
            raise IndexError(f"chunk {index} out of range 0..{self.n_chunks - 1}")
        return range(index * self.chunk_size, min((index + 1) * self.chunk_size, len(self.episodes)))

    def chunk(self, index: int) -> tuple[EpisodeSpec, ...]:
        r = self.chunk_range(index)
        return self.episodes[r.start : r.stop]

    def chunks(self) -> Iterator[tuple[int, tuple[EpisodeSpec, ...]]]:
        for i in range(self.n_chunks):
            yield i, self.chunk(i)

    def rechunk(self, chunk_size: int) -> "Plan":
        """The same episodes cut into chunks of another size."""
        return Plan(self.config, self.points, self.params, self.episodes, chunk_size)


def design_plan_points(config: StudyConfig) -> list[dict[str, Any]]:
    """The design's points as {design_row, design_block, path: value}, in SALib's row order."""
    from mcengine.config.design import design_points

    return [{"design_row": p.row, "design_block": p.block, **p.values} for p in design_points(config.design)]


def make_plan(config: StudyConfig) -> Plan:
    """Expand a validated config into its episodes; raise ConfigError on a bad grid/design point.

    With a ``design``, the points are its rows (SALib's order) instead of grid points;
    ``noise: common`` gives controllers x rows x seeds, ``noise: per_row`` controllers x
    rows with row i on seed ``seeds.start + i``.
    """
    base = config.base_params().model_dump()
    design = config.design
    points = design_plan_points(config) if design is not None else grid_points(config)
    kind = "design" if design is not None else "grid"
    params: list[Params] = []
    issues: list[Issue] = []
    for i, point in enumerate(points):
        try:
            params.append(params_at(base, point))
        except ValidationError as err:
            label = ", ".join(f"{k}={fmt_value(v)}" for k, v in point.items() if k in LEAVES)
            why = "; ".join(str(x) for x in issues_from_validation_error(err))
            issues.append(Issue(kind, f"{kind} point {i} ({label}) is invalid as a combination: {why}"))
    if issues:
        raise ConfigError(issues[:10] + ([Issue(kind, f"... and {len(issues) - 10} more")] if len(issues) > 10 else []))
    frozen_points = tuple(MappingProxyType(dict(p)) for p in points)
    episodes: list[EpisodeSpec] = []
    per_row = design is not None and design.noise == "per_row"
    for controller in config.controllers:
        for i, (point, p) in enumerate(zip(frozen_points, params)):
            seeds = [config.seeds.start + i] if per_row else config.seeds.values
            for seed in seeds:
                episodes.append(EpisodeSpec(len(episodes), controller, seed, p, point))
    return Plan(config, frozen_points, tuple(params), tuple(episodes), config.chunk_size)
