"""One MJCF builder for the pulsating-cortex plant (SPEC §1).

The same XML string is loaded by MuJoCo C (reference path) and, through
``mjx.put_model``, by MJX (batched path), so both simulate one model.

Geometry convention: the tip joint position ``p`` is the height of the tip's
lowest point; the tissue joint position ``s`` is the height of the tissue's top
face. The gap is ``r = p - s`` (positive above the surface). Both bodies sit at
the origin and slide along z (and x, y in 3-DOF).

Contact (negative, "direct" ``solref``): MuJoCo's static contact stiffness is
``stiff / ((1 - d) * A_hat)`` with ``A_hat`` the sum of the two bodies'
``body_invweight0`` and ``d`` the (constant) solimp impedance; damping maps the
same way. We therefore ask for a physical ``K_env`` (N/m) and ``B_env`` (N s/m)
and convert them here; :func:`mcengine.plant.model.measure_static_stiffness`
checks the result against the compiled model.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from mcengine.params import PlantParams

TISSUE_HALF = (0.01, 0.01, 0.005)  # tissue block half-sizes, m (top face at body origin)
CAPSULE_RADIUS = 2e-4  # m
CAPSULE_HALF_LENGTH = 1e-3  # m
PROBE_BOX_HALF = (2.5e-3, 87.5e-6, 15e-6)  # 5 mm x 175 um x 30 um probe (realism preset)
# Contact points MuJoCo generates for the tip's face on the tissue (the slides keep the
# faces parallel): the capsule touches at one point, the box's flat face at its 4 corners.
# Each point gets 1/n of the calibrated stiffness and damping, so that the *total* static
# stiffness is K_env whatever the tip (checked on the compiled model in tests/test_plant.py).
CONTACT_POINTS = {"capsule": 1, "probe_box": 4}


def contact_constants(plant: PlantParams) -> tuple[float, float, float]:
    """Physical contact stiffness K (N/m), damping B (N s/m) and impedance d.

    Damping is ``contact_damping_ratio`` times critical for the nominal in-contact
    tip, whose apparent mass in MuJoCo's soft contact is ``m / (1 - d)``. It is a
    property of the tissue: a tip-mass mismatch does not change it.
    """
    k_env = plant.k_env_nominal * plant.k_env_ratio
    d = plant.contact_d
    b_env = plant.contact_damping_ratio * 2.0 * math.sqrt(k_env * plant.tip_mass_kg / (1.0 - d))
    return k_env, b_env, d


def inv_weight_sum(plant: PlantParams) -> float:
    """Sum of the tip's and tissue's translational ``body_invweight0``.

    MuJoCo averages the inverse inertia over the three translation directions,
    so a body on one slide joint has ``1 / (3 m)`` and one on x/y/z slides ``1 / m``.
    (Checked against the compiled model in the tests.)
    """
    share = 1.0 / 3.0 if plant.dof == 1 else 1.0
    return share * (1.0 / (plant.tip_mass_kg * plant.mass_ratio) + 1.0 / plant.tissue_mass_kg)


class Numbers(NamedTuple):
    """The plant's numbers as they enter the MJCF (true, not nominal, values)."""

    m_tip: float  # kg
    m_tissue: float  # kg
    kp: float  # tissue servo stiffness, N/m
    kv: float  # tissue servo damping, N s/m
    stiff: float  # -solref[0] (direct form)
    damp: float  # -solref[1]
    d: float  # solimp impedance
    friction: float


def numbers(plant: PlantParams) -> Numbers:
    kp, kv = plant.servo_gains
    k_env, b_env, d = contact_constants(plant)
    a_hat = inv_weight_sum(plant)
    n = CONTACT_POINTS[plant.tip]
    return Numbers(
        plant.tip_mass_kg * plant.mass_ratio,
        plant.tissue_mass_kg,
        kp,
        kv,
        k_env * (1.0 - d) * a_hat / n,
        b_env * (1.0 - d) * a_hat / n,
        d,
        plant.friction,
    )


def _slides(prefix: str, dof: int) -> str:
    axes = [("z", "0 0 1")] if dof == 1 else [("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1")]
    return "\n".join(
        f'      <joint name="{prefix}_{a}" type="slide" axis="{ax}" damping="0" armature="0"/>' for a, ax in axes
    )


def build_mjcf(plant: PlantParams) -> str:
    """MJCF text of the plant for the given parameters (true, not nominal, values)."""
    dof = plant.dof
    m_tip, m_tissue, kp, kv, stiff, damp, d, mu = numbers(plant)
    if plant.tip == "capsule":
        r, h = CAPSULE_RADIUS, CAPSULE_HALF_LENGTH
        tip_geom = f'<geom name="tip" type="capsule" size="{r} {h}" pos="0 0 {r + h}" mass="{m_tip}"'
    else:
        bx, by, bz = PROBE_BOX_HALF
        tip_geom = f'<geom name="tip" type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" mass="{m_tip}"'
    # 1-DOF: frictionless normal contact (condim 1; MJX implements condim 1 only
    # with the pyramidal cone, which for condim 1 is the same model). 3-DOF:
    # condim 3 with the elliptic cone, which keeps the normal calibration exact.
    condim = 1 if dof == 1 else 3
    cone = "pyramidal" if dof == 1 else "elliptic"
    friction = f"{mu} 0.005 0.0001"
    tx, ty, tz = TISSUE_HALF
    actuators = []
    axes = ["z"] if dof == 1 else ["x", "y", "z"]
    for a in axes:
        actuators.append(f'    <motor name="tip_{a}" joint="tip_{a}" gear="1" ctrllimited="false"/>')
    for a in axes:
        actuators.append(f'    <position name="servo_{a}" joint="tissue_{a}" kp="{kp}" kv="{kv}" ctrllimited="false"/>')
    act = "\n".join(actuators)
    return f"""<mujoco model="pulsating_cortex_{dof}dof">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{plant.timestep_s}" gravity="0 0 -9.81" integrator="Euler"
          cone="{cone}" solver="Newton" iterations="50" ls_iterations="20">
    <flag warmstart="enable"/>
  </option>
  <worldbody>
    <body name="tissue" pos="0 0 0" gravcomp="1">
{_slides("tissue", dof)}
      <geom name="tissue" type="box" size="{tx} {ty} {tz}" pos="0 0 {-tz}"
            mass="{m_tissue}" condim="{condim}" friction="{friction}"
            solref="{-stiff} {-damp}" solimp="{d} {d} 0.001 0.5 2"/>
    </body>
    <body name="tip" pos="0 0 0">
{_slides("tip", dof)}
      {tip_geom} condim="{condim}" friction="{friction}"
            solref="{-stiff} {-damp}" solimp="{d} {d} 0.001 0.5 2"/>
    </body>
  </worldbody>
  <actuator>
{act}
  </actuator>
</mujoco>
"""
