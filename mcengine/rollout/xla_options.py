"""Compiler options of the rollouts' XLA programs, per platform.

On XLA:CPU (jaxlib 0.10) the YNNPACK library fusions take not only dot products but
also elementwise chains and reductions, and for this engine's small batched arrays
several of those fusions are slow: in the 1-DOF rollout at 120 episodes, a sum of
squares over a (120, 1, 12, 3) array in MJX's position stage took ~0.1 ms a tick,
about a quarter of the no-QP tick. :data:`CPU` restricts YNNPACK to single dot
products; the rest goes to XLA's own loop emitter. On the 1-DOF ablation, the no-QP
runs and the 3-DOF noise workload the outputs were bit for bit the same with and without
it; only the run time changed (docs/perf-log.md).

The option is experimental in XLA; where a jaxlib does not know it,
:func:`for_platform` returns no options and compilation is XLA's default. GPU
programs get no options.
"""

from __future__ import annotations

from functools import cache

import jax
import numpy as np

from mcengine.rollout import executables

CPU = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


@cache
def for_platform(platform: str) -> dict:
    """The compiler options for ``platform`` ("cpu", "gpu", ...), checked once against
    this jaxlib by compiling a tiny program with them (an unknown option is an error; a
    process after the first loads that program, :func:`executables.stored`)."""
    if platform != "cpu":
        return {}
    probe = jax.jit(lambda x: x + 1, compiler_options=CPU)
    try:  # a stored probe loads where this jaxlib compiled it before
        executables.stored(probe, ("compiler options probe", tuple(sorted(CPU.items()))))(np.float32(0))
    except Exception:  # noqa: BLE001 - the option was renamed or removed: XLA's defaults
        return {}
    return dict(CPU)


def of_devices(devices=None) -> dict:
    """:func:`for_platform` of the devices a program runs on (default: JAX's default backend)."""
    platform = devices[0].platform if devices else jax.default_backend()
    return for_platform(platform)
