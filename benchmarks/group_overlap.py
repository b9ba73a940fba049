"""Several structure groups on one device: one after another, or side by side (issue 39).

A sweep of several structures (``configs/noise.yaml``: three 3-DOF forms of 50 episodes each)
runs one compiled program per group. This compiles each group of a bench workload
(``mcengine.bench.throughput``) once, then times three ways of running them all:

* ``serial``: each group dispatched and waited for before the next;
* ``dispatch``: every group dispatched from this thread, then all waited for (what
  :func:`mcengine.rollout.batched.run_batch` does);
* ``threads``: each group dispatched and waited for in its own thread.

If a program's execution held its dispatching thread (a ``while`` loop whose test goes back
to the host), ``dispatch`` would be ``serial`` and only ``threads`` could let the device
interleave the groups' kernels. Each way's outputs are compared bit for bit with
``serial``'s. On one H200 (2026-12-24, 3 groups of 50 3-DOF episodes, 500 steps) the three
took 2.204, 2.205 and 2.275 s: the groups' executions do not overlap on one device however
they are dispatched, so the sweep keeps one thread.

    python benchmarks/group_overlap.py --workload noise --episodes 150 --duration-s 1
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from mcengine.bench import throughput as bench
from mcengine.rollout import batched, tick


def _picked(out) -> list:
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(batched._results(out, False)[0]))]


def run(workload: str, episodes: int, duration_s: float, reps: int) -> dict:
    points = bench.workload_params(workload, duration_s, None, "float64", True)
    specs = bench._specs(workload, episodes, points)
    preps = [batched.prepare_group([specs[i] for i in m], specs[m[0]].params) for m in batched.groups(specs).values()]
    t0 = time.perf_counter()
    compiling = batched._Programs(preps)  # compiled side by side, as a sweep does
    programs = [compiling.get(i) for i in range(len(preps))]
    compile_s = time.perf_counter() - t0
    for exe, p in zip(programs, preps):
        jax.block_until_ready(exe(*p.args))  # warm

    def one(i):
        return jax.block_until_ready(programs[i](*preps[i].args))

    def serial():
        return [one(i) for i in range(len(preps))]

    def dispatch():
        return jax.block_until_ready([exe(*p.args) for exe, p in zip(programs, preps)])

    def threads():
        with ThreadPoolExecutor(len(preps)) as pool:
            return list(pool.map(one, range(len(preps))))

    ways = {"serial": serial, "dispatch": dispatch, "threads": threads}
    times: dict[str, list[float]] = {k: [] for k in ways}
    outs = {}
    for _ in range(reps):
        for name, fn in ways.items():
            t0 = time.perf_counter()
            outs[name] = fn()
            times[name].append(time.perf_counter() - t0)
    ref = [_picked(o) for o in outs["serial"]]
    steps = tick.n_steps(points[0])
    result = {
        "device": bench.device_info(),
        "workload": workload,
        "groups": [len(p.specs) for p in preps],
        "control_steps": steps,
        "compile_s": compile_s,
    }
    for name in ways:
        same = all(np.array_equal(a, b, equal_nan=True) for o, r in zip(outs[name], ref) for a, b in zip(_picked(o), r))
        best = min(times[name])
        result[name] = {"s": times[name], "ms_per_step": best / steps * 1e3, "equal_to_serial": same}
        print(f"{name:9s} best {best:7.3f} s ({best / steps * 1e3:.3f} ms a control step) equal={same}", flush=True)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="noise", choices=sorted(bench.WORKLOADS))
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--duration-s", type=float, default=1.0)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    if jax.default_backend() == "gpu":
        jax.config.update("jax_default_matmul_precision", "highest")
    out = run(a.workload, a.episodes, a.duration_s, a.reps)
    if a.json_out:
        with open(a.json_out, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
