"""Where the batched path's set-up goes (issue 14: set-up <= 3 s for 100 000 episodes).

Times one workload's structure groups as ``mcengine bench`` does (``bench.time_group``:
set-up = ``batched.prepare_group`` until its arguments are ready, plus the rows from a short
run's result) under cProfile, and counts the XLA compilations it makes and their
time (``jax.monitoring``'s backend-compile events). Each size runs twice: first (its
programs compiled for that batch shape) and again (compiled).

    python benchmarks/setup_profile.py --sizes 100000 [--workload ablation] [--top 25]
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import io
import logging
import pstats
import re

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


def set_up(groups) -> tuple[float, float, float]:
    """Set-up, compile and run seconds of every group (``bench.time_group``), summed."""
    timings = [bench.time_group(group) for group in groups]
    return tuple(sum(getattr(t, f) for t in timings) for f in ("setup_s", "compile_s", "run_s"))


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
            setup, compile_s, run = set_up(groups)
            prof.disable()
            # the rollout's own compile (first time only) is in _compiles too: reported apart
            print(
                f"\n{a.workload} {len(specs)} episodes, {len(groups)} group(s), {label}: set-up {setup:.2f} s "
                f"(the rollout's compile {compile_s:.2f} s, run {run:.2f} s); {len(_compiles)} XLA compiles, "
                f"{sum(_compiles):.2f} s, largest {max(_compiles, default=0.0):.2f} s"
            )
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
