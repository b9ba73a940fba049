"""Time batched.prepare_group: a Sobol' design (every row a distinct point) and the
1-DOF ablation case (4 controllers x 1 point x many seeds).

    python benchmarks/bench_prepare.py [--sizes 100 400] [--seeds 2000]
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

from mcengine.config.load import load_config  # noqa: E402
from mcengine.config.plan import make_plan  # noqa: E402
from mcengine.episode import EpisodeSpec  # noqa: E402
from mcengine.params import Params  # noqa: E402
from mcengine.rollout import batched  # noqa: E402


def timed(specs):
    t0 = time.perf_counter()
    prep = batched.prepare_group(specs, specs[0].params)
    jax.block_until_ready(prep.args)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 400])
    ap.add_argument("--seeds", type=int, default=2000)
    a = ap.parse_args()
    specs = list(make_plan(load_config("configs/sensitivity_table1_sobol.yaml")).episodes)
    t = timed(specs[:20])
    print(f"sobol warm-up 20 rows: {t:.2f} s")
    for n in a.sizes:
        for run in ("first", "again"):  # first: includes compiles for a new batch size
            t = timed(specs[:n])
            print(f"sobol {n} rows ({run}): {t:.2f} s = {1e3 * t / n:.2f} ms/row")
    p = Params(plant={"dof": 1})
    ctrls = ["neither", "preview_only", "offset_free_only", "full"]
    abl = [EpisodeSpec(i, c, s, p) for i, (c, s) in enumerate((c, s) for c in ctrls for s in range(a.seeds))]
    t = timed(abl[:40])
    print(f"ablation warm-up 40 episodes: {t:.2f} s")
    for run in ("first", "again"):
        t = timed(abl)
        print(f"ablation 4 x 1 x {a.seeds} ({run}): {t:.2f} s = {1e3 * t / len(abl):.3f} ms/episode")


if __name__ == "__main__":
    main()
