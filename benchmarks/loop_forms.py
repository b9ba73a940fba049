"""The batched rollout's loop forms side by side in one process (issue 39).

For each batch size, each form below is compiled and run on the same prepared group of a
bench workload (``mcengine.bench.throughput``), and its outputs compared bit for bit with
the first form's:

* ``two_loops``: every tier's passes in two ``while`` loops (full passes, then passes of
  an eighth of the buffer): the CPU's form;
* ``one_loop``: one loop of full passes per tier (``qp.batch.ONE_LOOP_ROWS``);
* ``whole_tier``: ``one_loop`` with the active-set tier on the whole batch, no loop
  (``qp.batch.WHOLE_TIER_ROWS``), its rounds as the platform's default form runs them;
* ``pallas``: the platform's default form with the ADMM's fixed iterations as one Pallas
  kernel a pass (``controller.qp_kernel: pallas``, :mod:`mcengine.qp.pallas_admm`); its
  outputs differ from the others by rounding, so it reports the largest relative difference;
* ``inverse_kernel``: the platform's default form with each guess's block inverse formed by
  one Pallas kernel (:mod:`mcengine.qp.pallas_inverse`, ``qp.batch.INVERSE_KERNEL_PLATFORMS``;
  GPUs only, where the tier uses inverses); outputs differ by rounding;
* ``whole_tier_unrolled``: ``whole_tier`` with every round of the tier unrolled;
* ``looped_rounds_1``, ``looped_rounds_2``: ``whole_tier`` with the tier's rounds after the
  first one or two in a ``while`` loop that stops when no episode needs another, whatever
  the QP's size (``qp.batch.LOOPED_ROUNDS_AFTER``, ``LOOPED_ROUNDS_ROWS``; GPUs; the
  platform's default form loops after one round on QPs of at most 100 rows);
* ``no_autotune``: the platform's default form compiled with XLA's autotuning off
  (``xla_gpu_autotune_level: 0``; GPUs): compile time against run time.

It prints each form's compile and run time, ms per control step and the compiled module's
while loops (all, and those whose trip count XLA does not know: on a GPU each of their trips
reads its test back to the host).

    python benchmarks/loop_forms.py --sizes 120,1000 --duration-s 2 --json-out forms.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from gpu_profile import hlo_loops  # noqa: E402

from mcengine.bench import throughput as bench  # noqa: E402
from mcengine.config.paths import with_param  # noqa: E402
from mcengine.qp import batch  # noqa: E402
from mcengine.rollout import batched, tick  # noqa: E402

FORMS = {
    "two_loops": dict(ONE_LOOP_ROWS=-1, WHOLE_TIER_ROWS=0),
    "one_loop": dict(ONE_LOOP_ROWS=1 << 30, WHOLE_TIER_ROWS=0),
    "whole_tier": dict(ONE_LOOP_ROWS=1 << 30, WHOLE_TIER_ROWS=1 << 30),
    "pallas": dict(qp_kernel="pallas"),
    "inverse_kernel": dict(INVERSE_KERNEL_PLATFORMS=("gpu",)),
    "whole_tier_unrolled": dict(ONE_LOOP_ROWS=1 << 30, WHOLE_TIER_ROWS=1 << 30, LOOPED_ROUNDS_AFTER=None),
    "looped_rounds_1": dict(
        ONE_LOOP_ROWS=1 << 30, WHOLE_TIER_ROWS=1 << 30, LOOPED_ROUNDS_AFTER=1, LOOPED_ROUNDS_ROWS=1 << 30
    ),
    "looped_rounds_2": dict(
        ONE_LOOP_ROWS=1 << 30, WHOLE_TIER_ROWS=1 << 30, LOOPED_ROUNDS_AFTER=2, LOOPED_ROUNDS_ROWS=1 << 30
    ),
    "no_autotune": dict(compiler_options={"xla_gpu_autotune_level": 0}),
}


def _set(form: dict, defaults: dict) -> None:
    for name, value in {**defaults, **form}.items():
        if name not in ("qp_kernel", "compiler_options"):
            setattr(batch, name, value)
    batched._compiled.cache_clear()
    jax.clear_caches()


def run(workload: str, size: int, duration_s: float, forms: list[str]) -> list[dict]:
    defaults = {
        "ONE_LOOP_ROWS": batch.ONE_LOOP_ROWS,
        "WHOLE_TIER_ROWS": batch.WHOLE_TIER_ROWS,
        "INVERSE_KERNEL_PLATFORMS": batch.INVERSE_KERNEL_PLATFORMS,
        "LOOPED_ROUNDS_AFTER": batch.LOOPED_ROUNDS_AFTER,
        "LOOPED_ROUNDS_ROWS": batch.LOOPED_ROUNDS_ROWS,
    }
    base = bench.workload_params(workload, duration_s, None, "float64", True)
    steps = tick.n_steps(base[0])
    out, first = [], None
    try:
        for name in forms:
            kernel = FORMS[name].get("qp_kernel", "jnp")
            points = [with_param(p, {"controller.qp_kernel": kernel}) for p in base]
            specs = bench._specs(workload, size, points)
            group = [specs[i] for i in list(batched.groups(specs).values())[0]]
            _set(FORMS[name], defaults)
            prep = batched.prepare_group(group, group[0].params)
            t0 = time.perf_counter()
            with jax.enable_x64(prep.fn.x64):
                compiled = prep.fn.fn.lower(*prep.args).compile(FORMS[name].get("compiler_options"))
            compile_s = time.perf_counter() - t0
            jax.block_until_ready(compiled(*prep.args))
            t0 = time.perf_counter()
            res = compiled(*prep.args)
            jax.block_until_ready(res)
            run_s = time.perf_counter() - t0
            picked = jax.tree.map(np.asarray, jax.device_get(batched._results(res, False)[0]))
            if first is None:
                first = picked
            pairs = list(zip(jax.tree.leaves(picked), jax.tree.leaves(first)))
            same = all(np.array_equal(a, b, equal_nan=True) for a, b in pairs)
            with np.errstate(invalid="ignore", divide="ignore"):
                rel = max(
                    (
                        float(np.nanmax(np.abs(a - b) / np.maximum(np.abs(b), 1e-300), initial=0.0))
                        for a, b in pairs
                        if np.issubdtype(np.asarray(a).dtype, np.floating)
                    ),
                    default=0.0,
                )
            r = {
                "form": name,
                "episodes": len(group),
                "compile_s": compile_s,
                "run_s": run_s,
                "ms_per_control_step": run_s / steps * 1e3,
                "outputs_equal_to_first": same,
                "max_rel_diff_to_first": rel,
                **hlo_loops(compiled.as_text()),
            }
            out.append(r)
            print(
                f"B={len(group)} {name:10s} compile {compile_s:6.1f} s run {run_s:7.3f} s "
                f"{r['ms_per_control_step']:.3f} ms/step while {r['while_loops']} "
                f"({r['while_loops_data_dependent']} data-dependent) equal={same} rel {rel:.1e}",
                flush=True,
            )
    finally:
        _set({}, defaults)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="ablation", choices=sorted(bench.WORKLOADS))
    ap.add_argument("--sizes", default="120")
    ap.add_argument("--duration-s", type=float, default=2.0)
    ap.add_argument("--forms", default=",".join(FORMS))
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    if jax.default_backend() == "gpu":
        jax.config.update("jax_default_matmul_precision", "highest")
    forms = [f for f in a.forms.split(",") if f]
    unknown = [f for f in forms if f not in FORMS]
    if unknown:
        ap.error(f"--forms: unknown form(s) {unknown}; choose from {sorted(FORMS)}")
    results = {"device": bench.device_info(), "results": []}
    for n in (int(s) for s in a.sizes.split(",") if s):
        results["results"] += run(a.workload, n, a.duration_s, forms)
    if a.json_out:
        with open(a.json_out, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
