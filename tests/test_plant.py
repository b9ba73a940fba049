"""The MJCF plant: contact calibration (force-penetration curve) and model constants."""

import numpy as np
import pytest

from mcengine.params import PlantParams
from mcengine.plant.mjcf import inv_weight_sum
from mcengine.plant.model import body_invweight_sum, measure_static_stiffness


@pytest.mark.parametrize("dof", [1, 3])
def test_invweight_formula_matches_compiled_model(dof):
    p = PlantParams(dof=dof)
    assert body_invweight_sum(p) == pytest.approx(inv_weight_sum(p), rel=1e-12)


@pytest.mark.parametrize("contact, k_expected", [("default", 11.4), ("stiff_contact", 16.0)])
def test_force_penetration_curve_is_linear_at_calibrated_stiffness(contact, k_expected):
    p = PlantParams(contact=contact)
    forces = np.array([0.5e-3, 1.0e-3, 2.0e-3, 3.42e-3, 5.0e-3])
    depth = np.array([measure_static_stiffness(p, f) for f in forces])
    # Recorded curve (the plant's calibration); 300 um gives 3.42 mN at the default.
    k = forces / depth
    np.testing.assert_allclose(k, k_expected, rtol=1e-4)
    if contact == "default":
        assert measure_static_stiffness(p, 3.42e-3) == pytest.approx(300e-6, rel=1e-4)


def test_stiffness_ratio_scales_contact():
    base = measure_static_stiffness(PlantParams(), 2e-3)
    stiffer = measure_static_stiffness(PlantParams(k_env_ratio=1.5), 2e-3)
    assert base / stiffer == pytest.approx(1.5, rel=1e-4)


def test_3dof_elliptic_cone_keeps_normal_calibration():
    p = PlantParams(dof=3)
    assert 3.42e-3 / measure_static_stiffness(p, 3.42e-3) == pytest.approx(11.4, rel=1e-4)


@pytest.mark.parametrize("dof", [1, 3])
def test_probe_box_tip_keeps_the_calibrated_stiffness(dof):
    """The box tip touches at 4 points; the total static stiffness is still K_env."""
    import mujoco

    from mcengine.plant.mjcf import CONTACT_POINTS
    from mcengine.plant.model import compile_model

    p = PlantParams(dof=dof, tip="probe_box")
    assert 2e-3 / measure_static_stiffness(p, 2e-3) == pytest.approx(11.4, rel=1e-4)
    m, idx = compile_model(p)
    d = mujoco.MjData(m)
    d.qpos[idx.tip_q[0]] = -100e-6
    mujoco.mj_forward(m, d)
    assert d.ncon == CONTACT_POINTS["probe_box"]
