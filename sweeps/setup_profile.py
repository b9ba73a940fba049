"""Where the batched path's set-up goes (issue 14: set-up <= 3 s for 100 000 episodes).

Runs the bench's set-up of one workload's structure groups (``batched.prepare_group`` until
its arguments are ready, then the rows from a short run's result: what ``mcengine bench``
reports as "set-up s") under cProfile, and counts the XLA compilations it makes and their
time (``jax.monitoring``'s backend-compile events). Each size runs twice: first (its
programs compiled for that batch shape) and again (compiled).

    python sweeps/setup_profile.py --sizes 100000 [--workload ablation] [--top 25]
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import io
import logging
import pstats
import re
import time

import jax

jax.config.update("jax_enable_x64", True)

bench = batched = None  # the package's modules (--package), imported in main

_compiles: list[float] = []
_names: list[str] = []


def _listen(event: str, seconds: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _compiles.append(seconds)


class _Names(logging.Handler):
    """The names of the programs compiled (jax_log_compiles' "Finished XLA compilation")."""

    def emit(self, record):
        m = re.search(r"Finished XLA compilation of (.+?) in ([\d.e-]+) sec", record.getMessage())
        if m:
            _names.append(f"{m.group(1)} {float(m.group(2)):.2f} s")


def set_up(groups) -> tuple[float, float]:
    """Set-up seconds of every group (prepare + rows) and the run's, summed."""
    setup = run = 0.0
    for group in groups:
        t0 = time.perf_counter()
        prep = batched.prepare_group(group, group[0].params)
        jax.block_until_ready(prep.args)
        t1 = time.perf_counter()
        final = jax.block_until_ready(prep.fn(*prep.args))
        t2 = time.perf_counter()
        batched._rows(final, prep.specs)
        setup += (t1 - t0) + (time.perf_counter() - t2)
        run += t2 - t1
    return setup, run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--workload", default="ablation")
    ap.add_argument("--sizes", default="100000")
    ap.add_argument("--duration-s", type=float, default=0.02, help="short: the run is not timed here")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--package", default="mcengine", help="e.g. ab_bench's exported base, mcengine_base")
    a = ap.parse_args()
    global bench, batched
    bench = importlib.import_module(a.package + ".bench")
    batched = importlib.import_module(a.package + ".rollout.batched")
    jax.monitoring.register_event_duration_secs_listener(_listen)
    jax.config.update("jax_log_compiles", True)
    handler = _Names()
    logging.getLogger("jax").addHandler(handler)  # the jax._src.* loggers propagate to it
    points = bench.workload_params(a.workload, a.duration_s, None)
    print(f"{jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    for n in (int(s) for s in a.sizes.split(",")):
        specs = bench._specs(a.workload, n, points)
        groups = [[specs[i] for i in m] for m in batched.groups(specs).values()]
        for label in ("first", "again"):
            _compiles.clear()
            _names.clear()
            prof = cProfile.Profile()
            prof.enable()
            setup, run = set_up(groups)
            prof.disable()
            # the run's own compile (first time only) is in _compiles too: reported apart
            print(f"\n{a.workload} {len(specs)} episodes, {len(groups)} group(s), {label}: set-up {setup:.2f} s "
                  f"(run + its compile {run:.2f} s); {len(_compiles)} XLA compiles, {sum(_compiles):.2f} s, "
                  f"largest {max(_compiles, default=0.0):.2f} s")
            for name in _names:
                print("  compiled", name)
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(a.top)
            print(out.getvalue().split("\n\n", 1)[-1])
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(a.top)
            print(out.getvalue().split("\n\n", 1)[-1])


if __name__ == "__main__":
    main()
