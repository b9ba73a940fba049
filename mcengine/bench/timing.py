"""Timing the benchmarks share: one structure group of the batched path set up,
compiled and run, each timed apart (:func:`time_group`), and the device the numbers are
of (:func:`device_info`)."""

from __future__ import annotations

import os
import platform
import time
import typing

import jax

__all__ = ["GroupTiming", "time_group", "device_info"]


class GroupTiming(typing.NamedTuple):
    setup_s: float  # prepare_group (until its arguments are ready) + the rows from the result
    compile_s: float  # explicit lower().compile()
    run_s: float  # the compiled call
    rows: list


def time_group(group) -> GroupTiming:
    """Set up, compile and run one structure group of the batched path, each timed apart."""
    from mcengine.rollout import batched

    t0 = time.perf_counter()
    prep = batched.prepare_group(group, group[0].params)
    jax.block_until_ready(prep.args)
    setup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = prep.fn.lower(*prep.args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    final = jax.block_until_ready(compiled(*prep.args))
    run_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = batched._rows(final, prep.specs)
    return GroupTiming(setup_s + time.perf_counter() - t0, compile_s, run_s, rows)


def device_info() -> dict:
    dev = jax.devices()[0]
    return {
        "jax_backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
    }
