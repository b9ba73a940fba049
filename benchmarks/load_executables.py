"""Loading a sweep's stored executables one after another and side by side (issue 39).

Compiles the programs of a bench workload's structure groups (``--workload noise``: the
three 3-DOF structures of ``noise.yaml``) for a short duration, serialises each as
:mod:`mcengine.rollout.executables` stores it, and times deserialising them all in turn and
in threads (what ``batched._load_all`` does for a sweep's groups).

    python benchmarks/load_executables.py --workload noise --episodes 150
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import jax

jax.config.update("jax_enable_x64", True)

from jax.experimental import serialize_executable  # noqa: E402

from mcengine.bench import throughput as bench  # noqa: E402
from mcengine.rollout import batched  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="noise", choices=sorted(bench.WORKLOADS))
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--reps", type=int, default=2)
    a = ap.parse_args()
    points = bench.workload_params(a.workload, 0.01, None, "float64", True)
    specs = bench._specs(a.workload, a.episodes, points)
    blobs = []
    for members in batched.groups(specs).values():
        group = [specs[i] for i in members]
        prep = batched.prepare_group(group, group[0].params)
        t0 = time.perf_counter()
        with jax.enable_x64(True):
            compiled = prep.fn.fn.lower(*prep.args).compile()
        blobs.append(serialize_executable.serialize(compiled))
        print(f"{prep.description}: compiled in {time.perf_counter() - t0:.1f} s, {len(blobs[-1][0]) / 1e6:.1f} MB")

    def load(blob):
        return serialize_executable.deserialize_and_load(*blob)

    for _ in range(a.reps):
        t0 = time.perf_counter()
        for b in blobs:
            load(b)
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        with ThreadPoolExecutor(len(blobs)) as pool:
            list(pool.map(load, blobs))
        side = time.perf_counter() - t0
        print(f"{len(blobs)} executables: {serial:.2f} s one after another, {side:.2f} s in threads")


if __name__ == "__main__":
    main()
