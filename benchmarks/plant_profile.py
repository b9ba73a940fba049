"""What one ``mjx.step`` of the plant costs, and what MJX options take out of it (issue 39).

For each plant (1-DOF and 3-DOF, each tip) and each set of MuJoCo disable flags
(``opt.disableflags``, MuJoCo's ``mjDSBL_*``) this script lowers ``vmap(mjx.step)`` over a
batch, counts the instructions of XLA's optimized module (all of them, the fusions, the
``while`` loops, of which the data-dependent ones cost a device-to-host copy per trip on
a GPU), times the batched step on this machine, and steps a fixed command sequence
through contact with both models to say whether the trajectory is unchanged (bit-equal,
or the largest difference in position, velocity and constraint force).

    python benchmarks/plant_profile.py --batch 120 --steps 2000 --json-out plant.json
    python benchmarks/plant_profile.py --dof 3 --flags "" eulerdamp eulerdamp,warmstart
"""

from __future__ import annotations

import argparse
import json
import re
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mcengine.params import PlantParams
from mcengine.plant import mjx_plant
from mcengine.plant.mjcf import build_mjcf
from mcengine.plant.mjx_import import mjx

jax.config.update("jax_enable_x64", True)


def _model(plant: PlantParams, flags: str, trimmed_base: bool):
    """The plant's MjModel as the batched path builds it (``trimmed_base``: with the
    engine's own disable flags) plus the named extra flags."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(plant))
    m.opt.iterations, m.opt.ls_iterations = mjx_plant.MJX_SOLVER[plant.dof]
    if trimmed_base:
        m.opt.disableflags |= mjx_plant.disable_flags(m)
    for name in (f for f in flags.split(",") if f):
        m.opt.disableflags |= int(getattr(mujoco.mjtDisableBit, f"mjDSBL_{name.upper()}"))
    return m


def hlo_counts(text: str) -> dict:
    lines = [ln for ln in text.splitlines() if re.match(r"^\s*(ROOT\s+)?%?[\w.\-]+\s*=", ln)]
    return {
        "instructions": len(lines),
        "fusions": sum(" fusion(" in ln for ln in lines),
        "while": sum(" while(" in ln for ln in lines),
        "while_known_trip": sum(" while(" in ln and "known_trip_count" in ln for ln in lines),
        "custom_calls": sum(" custom-call(" in ln for ln in lines),
    }


def _controls(plant: PlantParams, m, steps: int) -> np.ndarray:
    """A command sequence that brings the tip into contact and holds it (every actuator:
    the tip's motors push down, the servos hold the tissue at zero)."""
    ctrl = np.zeros((steps, m.nu))
    n = plant.dof
    k = np.arange(steps)
    ctrl[:, 0] = -0.02 * (1.0 + 0.5 * np.sin(2 * np.pi * k / 400.0))  # the z motor (index 0)
    if n == 3:
        ctrl[:, 1] = 2e-3 * np.sin(2 * np.pi * k / 300.0)
        ctrl[:, 2] = 1e-3 * np.cos(2 * np.pi * k / 500.0)
    return ctrl


def study(plant: PlantParams, flags: str, batch: int, steps: int, traj_steps: int, base_traj=None) -> dict:
    m = _model(plant, flags, trimmed_base=False)
    mx = mjx.put_model(m)
    d0 = mujoco.MjData(m)
    d0.qpos[:] = 0.0
    tip_z = [i for i in range(m.njnt) if m.joint(i).name == "tip_z"][0]
    d0.qpos[m.jnt_qposadr[tip_z]] = 2e-3
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(d0.qpos), qvel=jnp.asarray(d0.qvel))
    dxb = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), dx)
    step = jax.jit(jax.vmap(lambda d, c: mjx.step(mx, d.replace(ctrl=c))))
    ctrl = _controls(plant, m, max(steps, traj_steps))
    cb = jnp.broadcast_to(jnp.asarray(ctrl[0]), (batch, m.nu))
    compiled = step.lower(dxb, cb).compile()
    counts = hlo_counts(compiled.as_text())

    def run(d, cs):
        return jax.lax.scan(lambda d, c: (mjx.step(mx, d.replace(ctrl=c)), None), d, cs)[0]

    roll = jax.jit(jax.vmap(run, in_axes=(0, None)))
    cs = jnp.asarray(ctrl[:steps])
    jax.block_until_ready(roll(dxb, cs))
    t0 = time.perf_counter()
    jax.block_until_ready(roll(dxb, cs))
    wall = time.perf_counter() - t0

    def traj(d, c):
        d = mjx.step(mx, d.replace(ctrl=c))
        return d, (d.qpos, d.qvel, d.qfrc_constraint)

    _, (q, v, f) = jax.jit(lambda d, cs: jax.lax.scan(traj, d, cs))(dx, jnp.asarray(ctrl[:traj_steps]))
    out = {
        "dof": plant.dof,
        "tip": plant.tip,
        "flags": flags or "(none)",
        "hlo": counts,
        "batch": batch,
        "steps": steps,
        "wall_s": wall,
        "steps_per_s": batch * steps / wall,
        "max_tip_force": float(np.abs(np.asarray(f)).max()),
    }
    tr = tuple(np.asarray(x) for x in (q, v, f))
    if base_traj is not None:
        out["bit_equal"] = all(np.array_equal(a, b) for a, b in zip(tr, base_traj))
        out["max_abs_diff"] = {
            k: float(np.abs(a - b).max()) for k, a, b in zip(("qpos", "qvel", "qfrc"), tr, base_traj)
        }
    return out, tr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dof", default="1,3")
    ap.add_argument("--tips", default="capsule,probe_box")
    ap.add_argument("--flags", nargs="*", default=["", "eulerdamp", "eulerdamp,warmstart", "clampctrl", "filterparent"])
    ap.add_argument("--batch", type=int, default=120)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--traj-steps", type=int, default=3000)
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    results = []
    for dof in (int(x) for x in a.dof.split(",")):
        for tip in a.tips.split(","):
            plant = PlantParams(dof=dof, tip=tip)
            base = None
            for flags in a.flags:
                r, tr = study(plant, flags, a.batch, a.steps, a.traj_steps, base)
                base = tr if base is None else base
                results.append(r)
                diff = "" if "bit_equal" not in r else f" bit_equal={r['bit_equal']} diff={r['max_abs_diff']}"
                print(
                    f"dof={dof} {tip:9s} flags={r['flags']:22s} {r['hlo']} {r['steps_per_s']:.3g} steps/s{diff}",
                    flush=True,
                )
    if a.json_out:
        with open(a.json_out, "w") as fh:
            json.dump({"backend": jax.default_backend(), "results": results}, fh, indent=2)


if __name__ == "__main__":
    main()
