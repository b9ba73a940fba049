"""Kernels per control step and device-busy share of the batched rollout (issue 14, 1b).

Runs one structure group of a bench workload (``mcengine.bench``), compiled once, then
once more under ``jax.profiler.trace`` and counts the device events of that run from
the Perfetto trace JSON: events on each device stream thread (kernels and copies),
their summed duration, and both per control step. On a GPU the stream threads hold
one event per kernel launch; on the CPU the trace has host threads only, so the count
is of XLA:CPU thunks and is printed for reference.

    python sweeps/gpu_profile.py --workload ablation --sizes 120,1000 --duration-s 0.2 \
        --json-out results/bench/profile.json
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import tempfile
import time

import jax

from mcengine import bench
from mcengine.rollout import batched, tick


def _trace_counts(log_dir: str) -> dict:
    (path,) = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    data = json.load(gzip.open(path))
    events = data["traceEvents"] if isinstance(data, dict) else data
    proc, thread = {}, {}
    for e in events:
        if e.get("ph") == "M" and e["name"] == "process_name":
            proc[e["pid"]] = e["args"].get("name", "")
        if e.get("ph") == "M" and e["name"] == "thread_name":
            thread[(e["pid"], e["tid"])] = e["args"].get("name", "")
    count, busy = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            key = (proc.get(e["pid"], "?"), thread.get((e["pid"], e.get("tid")), "?"))
            count[key] += 1
            busy[key] += float(e.get("dur", 0.0))
    return {f"{p} | {t}": {"events": count[(p, t)], "busy_us": busy[(p, t)]} for p, t in count}


def profile(workload: str, size: int, duration_s: float, dtype: str, shortcut: bool) -> dict:
    points = bench.workload_params(workload, duration_s, None, dtype, shortcut)
    specs = bench._specs(workload, size, points)
    group = [specs[i] for i in next(iter(batched.groups(specs).values()))]
    prep = batched.prepare_group(group, group[0].params)
    compiled = prep.fn.lower(*prep.args).compile()
    jax.block_until_ready(compiled(*prep.args))  # warm
    steps = tick.n_steps(points[0])
    with tempfile.TemporaryDirectory() as log_dir:
        t0 = time.perf_counter()
        with jax.profiler.trace(log_dir, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*prep.args))
        wall = time.perf_counter() - t0
        lines = _trace_counts(log_dir)
    device = {k: v for k, v in lines.items() if "/device:" in k and "Stream" in k}
    kernels = sum(v["events"] for v in device.values())
    busy = sum(v["busy_us"] for v in device.values())
    return {"workload": workload, "episodes": len(group), "control_steps": steps, "dtype": dtype,
            "qp_shortcut": shortcut, "wall_s_traced": wall,
            "ms_per_control_step": wall / steps * 1e3,
            "device_kernels_per_step": kernels / steps,
            "device_busy_us_per_step": busy / steps,
            "device_busy_share": busy * 1e-6 / wall if wall else float("nan"),
            "lines": lines}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="ablation", choices=sorted(bench.WORKLOADS))
    ap.add_argument("--sizes", default="120")
    ap.add_argument("--duration-s", type=float, default=0.2)
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--no-shortcut", action="store_true")
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    if jax.default_backend() == "gpu":
        jax.config.update("jax_default_matmul_precision", "highest")
    out = {"device": bench.device_info(), "results": []}
    for n in (int(s) for s in a.sizes.split(",") if s):
        r = profile(a.workload, n, a.duration_s, a.dtype, not a.no_shortcut)
        out["results"].append(r)
        print(f"{a.workload} B={r['episodes']} {a.dtype} shortcut={r['qp_shortcut']}: "
              f"{r['ms_per_control_step']:.3f} ms/step traced, {r['device_kernels_per_step']:.1f} device "
              f"events/step, device busy {r['device_busy_us_per_step']:.1f} us/step "
              f"({100 * r['device_busy_share']:.0f} % of wall)", flush=True)
        top = sorted(r["lines"].items(), key=lambda kv: -kv[1]["events"])[:6]
        for k, v in top:
            print(f"    {v['events']:8d} events {v['busy_us'] / 1e3:9.1f} ms  {k}")
    if a.json_out:
        os.makedirs(os.path.dirname(a.json_out) or ".", exist_ok=True)
        with open(a.json_out, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
