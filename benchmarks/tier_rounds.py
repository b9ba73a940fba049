"""How many episodes each pass of the batched QP's tier gets, tick by tick, in a closed-loop
rollout of a bench workload (``mcengine.bench.throughput``), solved whole as on a GPU:
the cached-set pass, the active-set rounds 1..N and the ADMM. Prints, per pass, the share of
ticks on which any episode needs it and the mean and largest number of episodes.

It is what decides whether the tier's later rounds pay for a loop test on a GPU
(``qp.batch.LOOPED_ROUNDS_AFTER``): a round that no episode needs on most ticks is cheaper
skipped. Runs on the CPU (each pass's count comes back through a host callback, so it is
slow; a second or two of episode time is enough).

    python benchmarks/tier_rounds.py --workload ablation --episodes 120 --duration-s 2
    python benchmarks/tier_rounds.py --workload noise --episodes 150 --duration-s 1.5
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mcengine.bench import throughput as bench  # noqa: E402
from mcengine.params import ControllerParams  # noqa: E402
from mcengine.qp import batch, solvers  # noqa: E402
from mcengine.rollout import batched  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="ablation", choices=("ablation", "noise"))
    ap.add_argument("--episodes", type=int, default=120)
    ap.add_argument("--duration-s", type=float, default=2.0)
    a = ap.parse_args()
    solvers.SPLIT_PLATFORMS = ()  # the QP solved whole, as on a GPU
    batched.MERGE_PLATFORMS = (jax.default_backend(),)  # noise.yaml's structures merged, as on a GPU
    counts: list[int] = []
    compacted = batch._compacted

    def counted(fn, mask, cap, inputs, outputs, extra=None, small_passes=True):
        jax.debug.callback(lambda s: counts.append(int(s)), jnp.sum(mask), ordered=True)
        return compacted(fn, mask, cap, inputs, outputs, extra, small_passes)

    batch._compacted = counted
    points = bench.workload_params(a.workload, a.duration_s, None, "float64", True)
    specs = bench._specs(a.workload, a.episodes, points)
    print(f"{len(specs)} episodes, {len(batched.groups(specs))} program(s)")
    batched.run_batch(specs)
    rounds = ControllerParams().qp_active_set_rounds
    names = ["cached set"] + [f"round {r}" for r in range(1, rounds + 1)] + ["ADMM"]
    per_tick = np.array(counts[: len(counts) // len(names) * len(names)]).reshape(-1, len(names))
    print(f"{per_tick.shape[0]} ticks")
    for j, name in enumerate(names):
        col = per_tick[:, j]
        share = np.mean(col > 0)
        print(f"{name:10s} ticks with any episode {share:6.3f}   episodes mean {col.mean():7.2f} max {col.max()}")


if __name__ == "__main__":
    main()
