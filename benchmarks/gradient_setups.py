"""The host set-ups of one gradient step of ``mcengine optimize`` (issue 36).

The robust-tuning problem of ``mcengine bench --workload optimize``
(:mod:`mcengine.bench.optimize_step`): at each of ``--points`` new candidate points, the base
set-up (:func:`mcengine.studies.derivatives.prepare`) and each variable's direction
(:func:`~mcengine.studies.derivatives.tangent`: the two shifted set-ups and their secant),
timed; then a checksum of the last point's arguments and directions, to compare two versions
of the code (run it once per checkout, e.g. ``PYTHONPATH=<other checkout>``).

    python benchmarks/gradient_setups.py --episodes 1000 --points 4
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from mcengine.bench import optimize_step  # noqa: E402
from mcengine.studies import derivatives  # noqa: E402
from mcengine.studies import optimize as opt  # noqa: E402


def _checksum(leaves) -> float:
    total = 0.0
    for x in leaves:
        a = np.asarray(x, float)
        total += float(np.nansum(np.abs(np.where(np.isinf(a), 0.0, a))))
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--duration-s", type=float, default=3.0)
    ap.add_argument("--points", type=int, default=4)
    a = ap.parse_args()
    config = optimize_step._config(a.duration_s, a.episodes, "gradient")
    o, box, sc, x0 = optimize_step._problem(config)

    def setups(x):
        specs = opt.candidate_specs(opt._base(config), list(config.controllers)[:1], box.point(x), sc, 0)
        t0 = time.perf_counter()
        base = derivatives.prepare(specs)
        times = [time.perf_counter() - t0]
        tangents = []
        for path in box.paths:
            t0 = time.perf_counter()
            tangents.append(derivatives.tangent(specs, path, o.fd_step, base))
            times.append(time.perf_counter() - t0)
        return times, base, tangents

    setups(x0)  # compiles the set-up programs
    totals = []
    for i in range(a.points):
        times, base, tangents = setups(x0 * (1.03 + 0.01 * i))
        totals.append(sum(times))
        print(f"point {i}: base {times[0]:.3f} s, directions " + ", ".join(f"{t:.3f}" for t in times[1:]) + " s")
    flt, _, _ = derivatives.split(base.args)
    print(f"median {np.median(totals):.3f} s a step's set-ups ({a.episodes} episodes, {len(box.paths)} variables)")
    print(f"checksum {_checksum(flt)!r} {_checksum(x for t in tangents for x in t)!r}")


if __name__ == "__main__":
    main()
