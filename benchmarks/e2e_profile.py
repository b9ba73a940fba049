"""Where a user's `mcengine sweep CONFIG` spends its time, end to end, on whatever device JAX finds.

Runs the sweep in this process as the command does (the persistent compilation cache on,
``mcengine.rollout.compile_cache.enable()``, before JAX is imported) and reports, in seconds:
imports, config and plan, each chunk's runner call, the writes, and JAX's own
compile-pipeline events summed by name (``jax.monitoring``: tracing, lowering to MLIR,
XLA's backend compile, persistent-cache retrievals), with the number of XLA compiles.

    python benchmarks/e2e_profile.py configs/ablation.yaml --out /tmp/e2e_ablation [--json-out F]

Run it twice with the same ``MCENGINE_COMPILE_CACHE`` directory (empty, then the one the
first run left) for the cold and the warm figures; the output directory is deleted first.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--out", required=True)
    ap.add_argument("--json-out")
    a = ap.parse_args()

    from mcengine.rollout import compile_cache

    compile_cache.enable()
    import jax

    from mcengine import episode
    from mcengine.config.load import load_config
    from mcengine.studies.sweep import run_sweep

    events: dict[str, float] = collections.defaultdict(float)
    counts: dict[str, int] = collections.defaultdict(int)

    def listen(event: str, seconds: float, **_) -> None:
        events[event] += seconds
        counts[event] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    devices = jax.devices()  # starts the backend: counted with the imports
    t_import = time.perf_counter() - T0

    t = time.perf_counter()
    cfg = load_config(a.config, a.overrides)
    t_config = time.perf_counter() - t

    chunks: list[dict[str, float]] = []

    def runner(specs, backend):
        t = time.perf_counter()
        before = dict(events)
        rows = episode.run_episodes(specs, backend)
        chunks.append(
            {
                "episodes": len(specs),
                "s": time.perf_counter() - t,
                **{k: events[k] - before.get(k, 0.0) for k in events},
            }
        )
        return rows

    shutil.rmtree(a.out, ignore_errors=True)
    t = time.perf_counter()
    run_sweep(cfg, a.out, quiet=True, runner=runner, print_summary=False)
    t_sweep = time.perf_counter() - t
    t_chunks = sum(c["s"] for c in chunks)
    result = {
        "config": a.config,
        "device": f"{devices[0].platform}:{devices[0].device_kind}",
        "jax": jax.__version__,
        "compile_cache": compile_cache.active(),
        "total_s": time.perf_counter() - T0,
        "import_and_device_s": t_import,
        "config_s": t_config,
        "sweep_s": t_sweep,
        "chunk_calls_s": t_chunks,
        "plan_write_and_read_s": t_sweep - t_chunks,
        "jax_events_s": dict(events),
        "jax_event_counts": dict(counts),
        "chunks": chunks,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if a.json_out:
        with open(a.json_out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    sys.exit(main())
