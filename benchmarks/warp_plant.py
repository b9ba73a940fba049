"""The plant step alone: MJX's JAX implementation against its Warp one (issue 39, item 2).

``mjx.put_model(m, impl=...)`` for the engine's own MJCF (``mcengine.plant.mjx_plant.mjx_model``'s
model: the same solver iterations and disable flags), ``episodes`` copies of one data
(each started at its own small tip offset), and ``steps`` plant steps of ``jax.vmap(mjx.step)``
in one ``lax.scan`` with a constant control, jit-compiled; timed after a first call. Prints,
for each implementation and batch, the compile and run time, plant steps per second, and the
largest difference of the final positions from the JAX implementation's (same dtype).

    python benchmarks/warp_plant.py --impls jax,warp --sizes 1000,100000 --steps 2000 --dtype float32

Warp needs the ``warp-lang`` wheel that ``mujoco-mjx`` names (its ``warp`` extra), which is
not one of the engine's dependencies; ``--impls jax`` runs without it. float64 runs only with
the JAX implementation (MuJoCo Warp computes in float32).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mcengine.params import Params
from mcengine.plant import mjx_plant
from mcengine.plant.mjcf import build_mjcf
from mcengine.plant.mjx_import import mjx


def _model(dof: int):
    p = Params.model_validate({"plant": {"dof": dof}}).plant
    m = mujoco.MjModel.from_xml_string(build_mjcf(p))
    m.opt.iterations, m.opt.ls_iterations = mjx_plant.MJX_SOLVER[dof]
    m.opt.disableflags |= mjx_plant.disable_flags(m)
    return m


def run(impl: str, dof: int, episodes: int, steps: int, dtype: str) -> dict:
    m = _model(dof)
    mx = mjx.put_model(m, impl=impl)
    d0 = mjx.make_data(m, impl=impl)
    offsets = jnp.linspace(0.0, 50e-6, episodes, dtype=dtype)

    def init(dq):
        return d0.replace(qpos=d0.qpos.at[0].add(dq.astype(d0.qpos.dtype)))

    ctrl = jnp.full((m.nu,), 1e-3, dtype=d0.qpos.dtype)

    @jax.jit
    def rollout(offs):
        d = jax.vmap(init)(offs)

        def body(dd, _):
            dd = dd.replace(ctrl=jnp.broadcast_to(ctrl, dd.ctrl.shape))
            return jax.vmap(mjx.step, in_axes=(None, 0))(mx, dd), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos

    t0 = time.perf_counter()
    compiled = rollout.lower(offsets).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(offsets))
    t0 = time.perf_counter()
    qpos = jax.block_until_ready(compiled(offsets))
    run_s = time.perf_counter() - t0
    return {
        "impl": impl,
        "dof": dof,
        "episodes": episodes,
        "steps": steps,
        "dtype": dtype,
        "compile_s": compile_s,
        "run_s": run_s,
        "plant_steps_per_s": episodes * steps / run_s,
        "qpos": np.asarray(qpos, np.float64),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--impls", default="jax,warp")
    ap.add_argument("--sizes", default="1000")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--dof", type=int, default=1, choices=(1, 3))
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    out = []
    for n in (int(s) for s in a.sizes.split(",") if s):
        ref = None
        for impl in a.impls.split(","):
            try:
                r = run(impl, a.dof, n, a.steps, a.dtype)
            except Exception as err:  # report what an implementation does not do, and go on
                print(f"{impl} B={n}: failed: {type(err).__name__}: {str(err)[:300]}", flush=True)
                out.append({"impl": impl, "episodes": n, "error": f"{type(err).__name__}: {str(err)[:1000]}"})
                continue
            q = r.pop("qpos")
            if ref is None:
                ref = q
            r["max_qpos_diff_to_first_m"] = float(np.max(np.abs(q - ref)))
            out.append(r)
            print(
                f"{impl:5s} dof {a.dof} B={n} {a.dtype}: compile {r['compile_s']:.1f} s run {r['run_s']:.3f} s "
                f"{r['plant_steps_per_s']:.3e} plant steps/s, max |qpos - first| {r['max_qpos_diff_to_first_m']:.2e} m",
                flush=True,
            )
    if a.json_out:
        with open(a.json_out, "w") as fh:
            info = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__}
            json.dump({**info, "results": out}, fh, indent=2)


if __name__ == "__main__":
    main()
