"""The seam between the sweep engine (configs, chunks, Parquet) and the numerics.

The sweep engine plans a deterministic list of :class:`EpisodeSpec` and hands
slices of it to :func:`mcengine.rollout.run_episodes`; it gets back one row (a flat
dict of metrics and status) per spec, in the same order. Everything random in an episode
derives from ``seed`` alone, so every controller and grid point with the same
seed sees the same noise and disturbance streams (paired comparisons), and the
result does not depend on how the list is chunked.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mcengine.params import Params

STATUSES = ("ok", "qp_infeasible", "diverged")  # a row's `status`; codes are their indices


@dataclass(frozen=True)
class EpisodeSpec:
    episode_id: int
    controller: str
    seed: int
    params: Params
    point: Mapping[str, Any] = field(default_factory=dict)
