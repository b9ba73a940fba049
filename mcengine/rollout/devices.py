"""The local devices a batched rollout is sharded over (``devices:`` config key).

One 1-D mesh over the batch axis; each device runs the whole ``lax.scan`` on its shard
(``shard_map``: no collective inside the scan), the batch padded to a multiple of the
device count with copies of its first episode, the padding dropped from the rows.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

AXIS = "batch"


def local_devices(devices: Any = "all") -> list:
    """``"all"`` local devices of the default backend, the first ``N``, or those ids."""
    have = jax.local_devices()
    if devices == "all":
        return have
    if isinstance(devices, int):
        if devices > len(have):
            raise ValueError(f"{devices} devices asked for, {len(have)} available ({have[0].platform})")
        return have[:devices]
    by_id = {d.id: d for d in have}
    missing = [i for i in devices if i not in by_id]
    if missing or not devices:
        raise ValueError(f"device ids {missing or devices} not among the local ones {sorted(by_id)}")
    return [by_id[i] for i in dict.fromkeys(devices)]


def mesh(devices: Any = "all") -> Mesh | None:
    """The batch mesh, or None for a single device (no sharding)."""
    devs = local_devices(devices)
    return None if len(devs) == 1 else Mesh(np.array(devs), (AXIS,))


def padded(n: int, n_devices: int) -> int:
    return -(-n // n_devices) * n_devices


CHUNK_CPU = 64  # episodes a chunk on the CPU: a part of the dataset every few seconds to minutes
CHUNK_ACCELERATOR = 8192  # on a GPU/TPU: a small study's structure groups in one chunk each


def default_chunk_size(backend: str, n_episodes: int) -> int:
    """Episodes per chunk when a study leaves ``chunk_size`` to the engine. On the batched
    path on an accelerator a chunk's groups run side by side for the price of one, and each
    chunk costs a dispatch, a transfer and a part: up to :data:`CHUNK_ACCELERATOR` episodes
    (a study that small is one chunk). On the CPU the run time grows with the batch, and a
    chunk is what a resumed sweep keeps: :data:`CHUNK_CPU`."""
    if backend == "jax" and jax.default_backend() != "cpu":
        return max(1, min(n_episodes, CHUNK_ACCELERATOR))
    return CHUNK_CPU
