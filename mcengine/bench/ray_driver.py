"""Per-chunk overheads of ``backend: ray`` on a local Ray instance (the "at scale" figures).

``python -m mcengine.bench.ray_driver [--chunk-sizes 120,1000,10000] [--rounds 30]
[--num-cpus 2] [--json-out FILE]`` measures, for each chunk size C (1-DOF rows, the real
metric columns, and the real ``EpisodeSpec`` payload of a 1-DOF preview-MPC plan):

- ``task_s``: an empty actor call, submit to result (Ray's own floor);
- ``roundtrip_s``: ``ChunkWorker.run_chunk`` of C specs with a runner that returns C
  canned rows at once: submit + argument/result (de)serialisation + transfer;
- ``commit_s``: ``SweepStore.write_chunk`` of C rows (Arrow table, Parquet, fsync,
  atomic rename, manifest rewrite);
- ``driver_s``: the steady-state interval between commits of the real driver loop
  (:func:`mcengine.backends.ray_backend.run_chunks`, 2 actors, :data:`DEPTH` chunks
  queued per actor) when the runner costs nothing: the driver's cost per chunk, i.e.
  its ceiling of 1/driver_s chunks per second.

All are medians over ``rounds`` chunks; ``plan_us_per_episode`` is ``make_plan``'s cost
per episode on a 100 000-episode plan. Nothing here touches a GPU.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["CannedRows", "main", "measure"]


class CannedRows:
    """A runner that returns the first len(specs) of a fixed list of rows (no numerics)."""

    def __init__(self, rows: list[dict[str, Any]]):
        self.rows = rows

    def __call__(self, specs, backend):
        return self.rows[: len(specs)]


class _Clock:
    """A progress bar that records when each chunk was committed."""

    def __init__(self):
        self.t: list[float] = []

    def update(self, n: int) -> None:
        self.t.append(time.perf_counter())


def _rows(n: int, metric_names: list[str]) -> list[dict[str, Any]]:
    import numpy as np

    rng = np.random.default_rng(0)
    extra = {"solve_mean_us": math.nan, "solve_p95_us": math.nan, "solve_max_us": math.nan}
    return [
        {
            "status": "ok",
            "t_fail_s": math.nan,
            **{m: float(v) for m, v in zip(metric_names, rng.normal(size=len(metric_names)))},
            **extra,
            "steps": 2000,
        }
        for _ in range(n)
    ]


def _config(episodes: int, chunk_size: int):
    from mcengine.config.schema import StudyConfig

    return StudyConfig.model_validate(
        {
            "study": "raybench",
            "controllers": ["preview_mpc"],
            "duration_s": 2.0,
            "backend": "ray",
            "seeds": {"count": episodes},
            "chunk_size": chunk_size,
            "ray": {"actors": 2},
        }
    )


def _median_time(fn, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(chunk_sizes=(120, 1000, 10000), rounds: int = 30) -> dict[str, Any]:
    """The overheads per chunk size (Ray must already be initialised)."""
    import ray

    from mcengine.backends import ray_backend
    from mcengine.config.plan import make_plan
    from mcengine.metrics import metric_columns
    from mcengine.results.store import SweepStore

    names = metric_columns(1)
    t0 = time.perf_counter()
    make_plan(_config(100_000, 10_000))
    plan_us = (time.perf_counter() - t0) / 100_000 * 1e6
    results = []
    for c in chunk_sizes:
        rows = _rows(c, names)
        runner = CannedRows(rows)
        plan = make_plan(_config(c * (rounds + 4), c))
        specs = list(plan.chunk(0))
        worker = ray.remote(num_cpus=1)(ray_backend.ChunkWorker).remote("jax", runner)
        ray.get(worker.run_chunk.remote(0, specs))  # actor started, runner and code loaded
        task_s = _median_time(lambda: ray.get(worker.echo.remote(None)), rounds)
        roundtrip_s = _median_time(lambda: ray.get(worker.run_chunk.remote(0, specs)), rounds)
        ray.kill(worker)
        with tempfile.TemporaryDirectory() as d:
            with SweepStore(Path(d) / "o", plan) as store:
                store.start()
                it = iter(range(plan.n_chunks))
                commit_s = _median_time(lambda: store.write_chunk(next(it), rows, {"git_commit": None}), rounds)
        with tempfile.TemporaryDirectory() as d:
            with SweepStore(Path(d) / "o", plan) as store:
                store.start()
                clock = _Clock()
                ray_backend.run_chunks(store, store.pending, clock, runner, quiet=True)
        gaps = [b - a for a, b in zip(clock.t[2:], clock.t[3:])]  # past actor start-up
        driver_s = statistics.median(gaps)
        results.append(
            {
                "chunk_size": c,
                "task_s": task_s,
                "roundtrip_s": roundtrip_s,
                "commit_s": commit_s,
                "driver_s": driver_s,
                "driver_chunks_per_s": 1 / driver_s,
                "driver_episodes_per_s": c / driver_s,
                "rows_bytes_pickled": len(__import__("pickle").dumps(rows)),
                "specs_bytes_pickled": len(ray.cloudpickle.dumps(specs)),
            }
        )
    return {"ray_version": ray.__version__, "rounds": rounds, "plan_us_per_episode": plan_us, "results": results}


def table(out: dict[str, Any]) -> str:
    lines = [
        "| chunk size | empty task ms | submit + transfer ms | Parquet commit ms | driver ms/chunk | driver ceiling episodes/s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in out["results"]:
        lines.append(
            f"| {r['chunk_size']} | {r['task_s'] * 1e3:.2f} | {r['roundtrip_s'] * 1e3:.2f} | {r['commit_s'] * 1e3:.2f} "
            f"| {r['driver_s'] * 1e3:.2f} | {r['driver_episodes_per_s']:.3g} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mcengine.bench.ray_driver", description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunk-sizes", default="120,1000,10000")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)
    try:
        sizes = tuple(int(s) for s in args.chunk_sizes.split(",") if s.strip())
        if not sizes or min(sizes) < 1 or args.rounds < 1:
            raise ValueError
    except ValueError:
        print(
            f"error: --chunk-sizes must be positive integers separated by commas and --rounds >= 1, "
            f"given {args.chunk_sizes!r} / {args.rounds}",
            file=sys.stderr,
        )
        return 2
    from mcengine.backends.ray_backend import import_ray

    ray = import_ray()
    ray.init(num_cpus=args.num_cpus, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        out = measure(sizes, args.rounds)
    finally:
        ray.shutdown()
    print(table(out))
    print(f"make_plan: {out['plan_us_per_episode']:.1f} us per episode (100 000-episode plan)")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
