"""The MJX plant without the stage MuJoCo C skips (mjx_plant.disable_flags).

The trimmed MJX model against MuJoCo C is tests/test_equivalence.py's and tests/test_3dof.py's
(they step ``mjx_model``, which carries the flags); here: that the flag is set only where C
skips the stage, that the reference path's model is untouched and that setting the flag in C
changes nothing there either.
"""

import jax

jax.config.update("jax_enable_x64", True)


import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mcengine.params import PlantParams  # noqa: E402
from mcengine.plant import mjx_plant  # noqa: E402
from mcengine.plant.mjcf import build_mjcf  # noqa: E402
from mcengine.plant.model import compile_model  # noqa: E402

EULERDAMP = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
PLANTS = [PlantParams(dof=d, tip=t) for d in (1, 3) for t in ("capsule", "probe_box")]


@pytest.mark.parametrize("plant", PLANTS, ids=lambda p: f"{p.dof}dof-{p.tip}")
def test_eulerdamp_off_in_mjx_only(plant):
    m, _ = compile_model(plant)
    assert not np.any(m.dof_damping > 0)
    assert m.opt.disableflags == 0  # the reference path's model as the MJCF has it
    assert mjx_plant.disable_flags(m) == EULERDAMP
    mx, _ = mjx_plant.mjx_model(plant)
    assert int(mx.opt.disableflags) & EULERDAMP


def test_no_flag_where_a_joint_has_damping():
    xml = build_mjcf(PlantParams()).replace(
        'name="tip_z" type="slide" axis="0 0 1" damping="0"', 'name="tip_z" type="slide" axis="0 0 1" damping="0.01"'
    )
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.dof_damping.max() == pytest.approx(0.01)
    assert mjx_plant.disable_flags(m) == 0


@pytest.mark.parametrize("dof", [1, 3])
def test_the_flag_changes_nothing_in_mujoco_c(dof):
    """MuJoCo C skips the implicit damping itself when no joint has damping, so the flag
    leaves its trajectory bit for bit as it was (through contact, friction in 3-DOF)."""
    plant = PlantParams(dof=dof)
    runs = []
    for flags in (0, EULERDAMP):
        m, idx = compile_model(plant)
        m.opt.disableflags |= flags
        d = mujoco.MjData(m)
        d.qpos[idx.tip_q[0]] = 2e-3
        out = []
        for k in range(1500):
            d.ctrl[:] = 0.0
            d.ctrl[idx.tip_ctrl[0]] = -0.02 * (1.0 + 0.5 * np.sin(2 * np.pi * k / 400.0))
            if dof == 3:
                d.ctrl[idx.tip_ctrl[1]] = 2e-3 * np.sin(2 * np.pi * k / 300.0)
            mujoco.mj_step(m, d)
            out.append(np.concatenate([d.qpos, d.qvel, d.qfrc_constraint]))
        runs.append(np.asarray(out))
    assert np.abs(runs[0][:, len(d.qpos) + len(d.qvel) + idx.tip_v[0]]).max() > 1e-3, "must reach contact"
    np.testing.assert_array_equal(runs[0], runs[1])
