"""The deterministic, ordered episode list of a study, and its chunks.

Order (outermost first): controllers (as listed) x grid points x seeds. Grid points
are the cartesian product of the ``grid`` axes in file order (first axis slowest),
with the ``zip`` lists as one more, innermost, axis. ``episode_id`` is the index in
this list. Each episode's :class:`Params` is built by
``Params.model_validate(defaults <- file sections <- grid point)``
(:func:`mcengine.config.paths.with_param`), so a
combination that no single value betrays (e.g. two sensor keys that only clash
together) is still rejected here, before anything runs.

With a ``design:`` the points are the design's rows in SALib's order (each carrying
``design_row`` and ``design_block``, which become result columns with the sampled
values); ``noise: per_row`` gives row i the one seed ``seeds.start + i``.

Episodes are not stored: :class:`Plan` computes episode ``i`` from ``i`` (only the points
and their Params are held), and the config's ``max_points`` / ``max_episodes`` bound the
plan before any of it is built (:meth:`StudyConfig.plan_counts`).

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

from mcengine.config.design import design_points
from mcengine.config.paths import LEAVES, ConfigError, Issue, fmt_value, with_param
from mcengine.config.schema import StudyConfig, issues_from_validation_error
from mcengine.episode import EpisodeSpec
from mcengine.params import Params

__all__ = ["Plan", "make_plan", "grid_points"]

# ``chunk_size: auto`` where no device chooses (the sweep picks by device: rollout/devices.py)
CHUNK_AUTO = 64


def grid_points(config: StudyConfig) -> list[dict[str, Any]]:
    """Every grid point as {dotted path: value}, in plan order."""
    axes: list[list[dict[str, Any]]] = [[{path: v} for v in values] for path, values in config.grid.items()]
    if config.zip:
        paths = list(config.zip)
        axes.append([dict(zip(paths, row)) for row in zip(*config.zip.values())])
    return [{k: v for part in combo for k, v in part.items()} for combo in itertools.product(*axes)]


@dataclass(frozen=True)
class Plan:
    """The episodes of a study, built on demand.

    Only the points and their validated :class:`Params` are held (one per point); an
    episode is ``(controller, point, seed)`` computed from its id, so a chunk costs its
    own size and a 10^8-episode seed sweep (with ``max_episodes`` raised) needs no
    10^8-row list. ``episodes`` still gives the whole tuple for small plans."""

    config: StudyConfig
    points: tuple[Mapping[str, Any], ...]
    params: tuple[Params, ...]  # one per point
    chunk_size: int

    @property
    def axes(self) -> tuple[str, ...]:
        return self.config.axes

    @property
    def per_row(self) -> bool:
        """``design.noise: per_row``: point i runs the one seed ``seeds.start + i``."""
        return self.config.design is not None and self.config.design.noise == "per_row"

    @property
    def _seeds_per_point(self) -> int:
        return 1 if self.per_row else self.config.seeds.count

    @property
    def n_episodes(self) -> int:
        return len(self.config.controllers) * len(self.points) * self._seeds_per_point

    @property
    def n_chunks(self) -> int:
        return -(-self.n_episodes // self.chunk_size)

    def episode(self, episode_id: int) -> EpisodeSpec:
        """Episode ``episode_id`` in plan order: controllers x points x seeds, seeds innermost."""
        if not 0 <= episode_id < self.n_episodes:
            raise IndexError(f"episode {episode_id} out of range 0..{self.n_episodes - 1}")
        s = self._seeds_per_point
        controller, rest = divmod(episode_id, len(self.points) * s)
        j, k = divmod(rest, s)
        seed = self.config.seeds.start + (j if self.per_row else k)
        return EpisodeSpec(episode_id, self.config.controllers[controller], seed, self.params[j], self.points[j])

    @property
    def episodes(self) -> tuple[EpisodeSpec, ...]:
        """Every episode (built now: prefer :meth:`chunk` for large plans)."""
        return tuple(self.episode(i) for i in range(self.n_episodes))

    def chunk_range(self, index: int) -> range:
        if not 0 <= index < self.n_chunks:
            raise IndexError(f"chunk {index} out of range 0..{self.n_chunks - 1}")
        return range(index * self.chunk_size, min((index + 1) * self.chunk_size, self.n_episodes))

    def chunk(self, index: int) -> tuple[EpisodeSpec, ...]:
        return tuple(self.episode(i) for i in self.chunk_range(index))

    def chunks(self) -> Iterator[tuple[int, tuple[EpisodeSpec, ...]]]:
        for i in range(self.n_chunks):
            yield i, self.chunk(i)

    def rechunk(self, chunk_size: int) -> Plan:
        """The same episodes cut into chunks of another size."""
        return Plan(self.config, self.points, self.params, chunk_size)


def design_plan_points(config: StudyConfig) -> list[dict[str, Any]]:
    """The design's points as {design_row, design_block, path: value}, in SALib's row order."""
    return [{"design_row": p.row, "design_block": p.block, **p.values} for p in design_points(config.design)]


def make_plan(config: StudyConfig) -> Plan:
    """Expand a validated config into its episodes; raise ConfigError on a bad grid/design point.

    With a ``design``, the points are its rows (SALib's order) instead of grid points;
    ``noise: common`` gives controllers x rows x seeds, ``noise: per_row`` controllers x
    rows with row i on seed ``seeds.start + i``.
    """
    size_issues = config._check_seeds_and_size()  # again: a config may be built without validation
    if size_issues:
        raise ConfigError(size_issues)
    base = config.base_params()
    design = config.design
    points = design_plan_points(config) if design is not None else grid_points(config)
    kind = "design" if design is not None else "grid"
    params: list[Params] = []
    issues: list[Issue] = []
    for i, point in enumerate(points):
        try:
            params.append(with_param(base, point))
        except ValidationError as err:
            label = ", ".join(f"{k}={fmt_value(v)}" for k, v in point.items() if k in LEAVES)
            why = "; ".join(str(x) for x in issues_from_validation_error(err))
            issues.append(Issue(kind, f"{kind} point {i} ({label}) is invalid as a combination: {why}"))
    if issues:
        raise ConfigError(issues[:10] + ([Issue(kind, f"... and {len(issues) - 10} more")] if len(issues) > 10 else []))
    frozen_points = tuple(MappingProxyType(dict(p)) for p in points)
    chunk = config.chunk_size if isinstance(config.chunk_size, int) else CHUNK_AUTO
    return Plan(config, frozen_points, tuple(params), chunk)
