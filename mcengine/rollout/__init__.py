"""The rollouts: the tick driver both paths share, the CPU reference and the batched path.

:func:`run_episodes` is the one entry point the sweep engine calls with a chunk of
:class:`~mcengine.episode.EpisodeSpec`; it imports the path it runs only then.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mcengine.episode import EpisodeSpec


def run_episodes(specs: Sequence[EpisodeSpec], backend: str = "cpu", devices: Any = "all") -> list[dict[str, Any]]:
    """Run episodes and return one row dict per spec, in order (``status``, ``t_fail_s``, metrics).

    ``backend``: ``"cpu"`` (MuJoCo C + OSQP, :func:`mcengine.rollout.cpu.run_cpu`) or ``"jax"``
    (MJX + the batched QP solvers, :func:`mcengine.rollout.batched.run_batch`). ``devices``
    (backend ``jax``): ``"all"`` local devices, a count, or a list of device ids; the batch
    axis is sharded over them (results do not depend on the count)."""
    if backend == "cpu":
        from mcengine.rollout.cpu import run_cpu

        return run_cpu([(s.params, s.controller, s.seed) for s in specs])
    if backend == "jax":
        from mcengine.rollout.batched import run_batch

        return run_batch(specs, devices=devices)
    raise ValueError(f"unknown backend {backend!r}")
