"""The seam between the sweep engine (configs, chunks, Parquet) and the numerics.

The sweep engine plans a deterministic list of :class:`EpisodeSpec` and hands
slices of it to :func:`run_episodes`; it gets back one row (a flat dict of
metrics and status) per spec, in the same order. Everything random in an episode
derives from ``seed`` alone, so every controller and grid point with the same
seed sees the same noise and disturbance streams (paired comparisons), and the
result does not depend on how the list is chunked.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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


def run_episodes(specs: Sequence[EpisodeSpec], backend: str = "cpu", devices: Any = "all") -> list[dict[str, Any]]:
    """Run episodes and return one row dict per spec (``status``, ``t_fail_s``, metrics).

    ``devices`` (backend ``jax``): ``"all"`` local devices, a count, or a list of device ids;
    the batch axis is sharded over them (results do not depend on the count)."""
    if backend == "cpu":
        from mcengine.rollout.cpu import run_episodes as run_cpu

        return run_cpu([(s.params, s.controller, s.seed) for s in specs])
    if backend == "jax":
        from mcengine.rollout.batched import run_batch

        return run_batch(specs, devices=devices)
    raise ValueError(f"unknown backend {backend!r}")
