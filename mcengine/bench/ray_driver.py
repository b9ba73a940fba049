"""Per-chunk overheads of ``backend: ray`` on a local Ray instance (the "at scale" figures).

``python -m mcengine.bench.ray_driver [--chunk-sizes 1000,10000,100000] [--rounds 30]
[--num-cpus 2] [--manifest-parts 100,1000,10000] [--json-out FILE]`` measures, for each
chunk size C (1-DOF rows: the real metric columns of a 1-DOF preview-MPC plan):

- ``task_s``: an empty actor call, submit to result (Ray's own floor);
- ``roundtrip_s``: ``ChunkWorker.run_chunk`` of chunk C with a runner that returns C canned
  rows as one Arrow table (:class:`CannedColumns`): the actor builds the chunk's table and
  its Parquet bytes, which come back to the driver (no numerics);
- ``rows_commit_s``: ``SweepStore.write_chunk`` of C row dicts (what the local backends
  pay per chunk: rows -> Arrow -> Parquet, fsync, rename, manifest rewrite);
- ``commit_s``: :func:`mcengine.results.parts.commit_parts` of one part given as bytes
  (checks, sha256, write, fsync, rename, manifest rewrite);
- for each way parts reach the disk (``files``: the actors write temporary parts into the
  output directory, the driver checks their footers and renames them; ``bytes``: the
  actors return the bytes and the driver writes them), the real driver loop
  (:func:`mcengine.backends.ray_backend.run_chunks`, 2 actors, :data:`DEPTH` chunks queued
  per actor) with the no-op runner: ``busy_s`` is the driver's own time per chunk
  (everything but waiting for results), so C / busy_s is its ceiling in episodes/s;
  ``interval_s`` is the mean interval between commits past start-up (on this machine the
  actors share the driver's cores, so it is bounded by the actors too).

``group_commit_ms_per_part`` is the driver's cost per part when k parts (written by the
actors as temporary files) are committed together, as happens when results arrive faster
than one commit: the per-commit costs (directory fsync, manifest rewrite) are shared.
``manifest`` times one manifest rewrite when it lists N parts (the store rewrites the
whole manifest per commit: O(chunks) each, O(chunks²) per sweep). Timings are medians over
``rounds`` chunks; ``plan_us_per_episode`` is ``make_plan``'s cost per episode on a
100 000-episode plan. Nothing here touches a GPU.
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

__all__ = ["CannedColumns", "CannedRows", "main", "measure"]


class CannedRows:
    """A runner that returns the first len(specs) of a fixed list of row dicts (no numerics)."""

    def __init__(self, rows: list[dict[str, Any]]):
        self.rows = rows

    def __call__(self, specs, backend):
        return self.rows[: len(specs)]


class CannedColumns:
    """A runner that returns the first len(specs) rows of a fixed Arrow table (no numerics, no Python per row)."""

    def __init__(self, table):
        self.table = table

    def __call__(self, specs, backend):
        return self.table.slice(0, len(specs))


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


def _columns(rows: list[dict[str, Any]]):
    """The same rows as one Arrow table (the types ``chunk_table`` gives them)."""
    import pyarrow as pa

    return pa.table({k: [r[k] for r in rows] for k in rows[0]})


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
            "max_episodes": max(episodes, 1_000_000),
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


def _driver_loop(plan, runner, actor_writes: bool) -> dict[str, float]:
    from mcengine.backends import ray_backend
    from mcengine.results.store import SweepStore

    with tempfile.TemporaryDirectory() as d:
        with SweepStore(Path(d) / "o", plan) as store:
            store.start()
            clock, stats = _Clock(), {}
            ray_backend.run_chunks(
                store, store.pending, clock, runner, quiet=True, actor_writes=actor_writes, stats=stats
            )
    skip = 2 * ray_backend.DEPTH  # past actor start-up and the first queue
    interval = (clock.t[-1] - clock.t[skip]) / (len(clock.t) - 1 - skip)
    return {
        "busy_s": stats["busy_s"] / stats["chunks"],
        "interval_s": interval,
        "commits": stats["commits"],
        "chunks": stats["chunks"],
    }


def _manifest_ms(n_parts: int) -> float:
    """One manifest rewrite listing ``n_parts`` parts (a 1-DOF plan of that many chunks)."""
    from mcengine.config.plan import make_plan
    from mcengine.results.store import SweepStore, part_name

    plan = make_plan(_config(n_parts, 1))
    with tempfile.TemporaryDirectory() as d:
        with SweepStore(Path(d) / "o", plan) as store:
            store.start()
            for i in range(n_parts):
                store.done.add(i)
                store.parts[part_name(i)] = {"rows": 1, "sha256": "0" * 64}
            return _median_time(store._write_manifest, 5) * 1e3


def measure(chunk_sizes=(1000, 10000, 100000), rounds: int = 30, manifest_parts=(100, 1000, 10000)) -> dict[str, Any]:
    """The overheads per chunk size (Ray must already be initialised)."""
    import ray

    from mcengine.backends import ray_backend
    from mcengine.config.plan import make_plan
    from mcengine.metrics import metric_columns
    from mcengine.results import parts
    from mcengine.results.store import SweepStore, axis_types

    names = metric_columns(1)
    t0 = time.perf_counter()
    make_plan(_config(100_000, 10_000))
    plan_us = (time.perf_counter() - t0) / 100_000 * 1e6
    results = []
    for c in chunk_sizes:
        rows = _rows(c, names)
        runner = CannedColumns(_columns(rows))
        plan = make_plan(_config(c * (rounds + 4), c))
        setup = {"plan": [ray.put(plan)]}
        worker = ray.remote(num_cpus=1)(ray_backend.ChunkWorker).remote("jax", runner, setup)
        part = ray.get(worker.run_chunk.remote(0))  # actor started, runner and code loaded
        task_s = _median_time(lambda: ray.get(worker.echo.remote(None)), rounds)
        roundtrip_s = _median_time(lambda: ray.get(worker.run_chunk.remote(0)), rounds)
        ray.kill(worker)
        with tempfile.TemporaryDirectory() as d:
            with SweepStore(Path(d) / "o", plan) as store:
                store.start()
                it = iter(range(plan.n_chunks))
                n = rounds if c <= 10_000 else min(rounds, 3)  # seconds each at 10^5 rows
                rows_commit_s = _median_time(lambda: store.write_chunk(next(it), rows, {"git_commit": None}), n)
        builder = parts.PartBuilder(plan, axis_types(plan))
        encoded = [
            parts.encode_part(builder, i, parts.chunk_arrow(builder, i, runner(range(c), "jax")), {})
            for i in range(rounds)
        ]
        with tempfile.TemporaryDirectory() as d:
            with SweepStore(Path(d) / "o", plan) as store:
                store.start()
                it = iter(encoded)
                commit_s = _median_time(lambda: parts.commit_parts(store, [next(it)]), rounds)
        group_ms = {}
        for k in sorted({1, min(4, rounds), rounds}):  # parts ready together: one manifest rewrite for all
            with tempfile.TemporaryDirectory() as d:
                with SweepStore(Path(d) / "o", plan) as store:
                    store.start()
                    batch = [parts.write_temp_part(p, store.dir, f"bench-{p.index}") for p in encoded[:k]]
                    t = time.perf_counter()
                    parts.commit_parts(store, batch)
                    group_ms[k] = (time.perf_counter() - t) * 1e3 / k
        loops = {mode: _driver_loop(plan, runner, mode == "files") for mode in ("files", "bytes")}
        results.append(
            {
                "chunk_size": c,
                "task_s": task_s,
                "roundtrip_s": roundtrip_s,
                "rows_commit_s": rows_commit_s,
                "commit_s": commit_s,
                "part_bytes_per_row": part.nbytes / c,
                "group_commit_ms_per_part": group_ms,
                **{f"{mode}_{k}": v for mode, loop in loops.items() for k, v in loop.items()},
                **{f"{mode}_ceiling_episodes_per_s": c / loop["busy_s"] for mode, loop in loops.items()},
            }
        )
    manifest = [{"parts": n, "rewrite_ms": _manifest_ms(n)} for n in manifest_parts]
    return {
        "ray_version": ray.__version__,
        "rounds": rounds,
        "plan_us_per_episode": plan_us,
        "results": results,
        "manifest": manifest,
    }


def table(out: dict[str, Any]) -> str:
    lines = [
        "| chunk size | empty task ms | actor round trip ms | dict-rows commit ms | part commit ms "
        "| driver busy ms/chunk (files) | µs/row | ceiling episodes/s | interval ms (files) "
        "| driver busy ms/chunk (bytes) | ceiling episodes/s | part bytes/row |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in out["results"]:
        lines.append(
            f"| {r['chunk_size']} | {r['task_s'] * 1e3:.2f} | {r['roundtrip_s'] * 1e3:.2f} "
            f"| {r['rows_commit_s'] * 1e3:.2f} | {r['commit_s'] * 1e3:.2f} "
            f"| {r['files_busy_s'] * 1e3:.2f} | {r['files_busy_s'] / r['chunk_size'] * 1e6:.3f} "
            f"| {r['files_ceiling_episodes_per_s']:.3g} | {r['files_interval_s'] * 1e3:.2f} "
            f"| {r['bytes_busy_s'] * 1e3:.2f} | {r['bytes_ceiling_episodes_per_s']:.3g} "
            f"| {r['part_bytes_per_row']:.1f} |"
        )
    lines += ["", "| chunk size | parts committed together | driver ms per part (files: footer, rename, manifest) |"]
    lines += ["| --- | --- | --- |"]
    for r in out["results"]:
        lines += [f"| {r['chunk_size']} | {k} | {v:.2f} |" for k, v in r["group_commit_ms_per_part"].items()]
    lines += ["", "| parts listed | manifest rewrite ms |", "| --- | --- |"]
    lines += [f"| {m['parts']} | {m['rewrite_ms']:.2f} |" for m in out["manifest"]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mcengine.bench.ray_driver", description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunk-sizes", default="1000,10000,100000")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance")
    ap.add_argument("--manifest-parts", default="100,1000,10000", help="manifest sizes to time a rewrite at")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)
    try:
        sizes = tuple(int(s) for s in args.chunk_sizes.split(",") if s.strip())
        manifest = tuple(int(s) for s in args.manifest_parts.split(",") if s.strip())
        if not sizes or min(sizes) < 1 or args.rounds < 1 or (manifest and min(manifest) < 1):
            raise ValueError
    except ValueError:
        print(
            f"error: --chunk-sizes and --manifest-parts must be positive integers separated by commas and "
            f"--rounds >= 1, given {args.chunk_sizes!r} / {args.manifest_parts!r} / {args.rounds}",
            file=sys.stderr,
        )
        return 2
    from mcengine.backends.ray_backend import import_ray

    ray = import_ray()
    ray.init(num_cpus=args.num_cpus, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        out = measure(sizes, args.rounds, manifest)
    finally:
        ray.shutdown()
    print(table(out))
    print(f"make_plan: {out['plan_us_per_episode']:.1f} us per episode (100 000-episode plan)")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
