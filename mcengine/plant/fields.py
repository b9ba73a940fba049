"""Plant points that differ only in numbers share one compiled model (batched fields).

A Monte Carlo or sensitivity design over the true plant's continuous parameters (mass,
contact stiffness and damping, friction, tissue servo, ...) would otherwise compile one
MuJoCo model and ``mjx.put_model`` it per sample (~8 ms + ~100 ms each). Those
parameters never change the model's layout, only a handful of its arrays, so we compile
the *layout* once (:func:`layout`: the plant with every :data:`KEYS` entry at its
default), and for each sample write the MJCF's numbers (:func:`mcengine.plant.mjcf.numbers`,
the one source of both paths' numbers) into a working copy of the compiled MuJoCo C model
and let MuJoCo's own ``mj_setConst`` derive the constants the compiler would
(``body_invweight0``, ``dof_M0``, ``actuator_acc0``, ...). The result, field for field,
is what compiling that sample's MJCF gives (tested on every leaf of the MJX model, to
rounding), at ~20 µs a sample.

No controller reads these keys (controllers use the nominal plant), so episodes that
differ only in them also share their initial carry; that is tested for every family.
"""

from __future__ import annotations

import copy
from functools import lru_cache

import mujoco
import numpy as np

from mcengine.memo import ByIdentity
from mcengine.params import PlantParams
from mcengine.plant.mjcf import numbers
from mcengine.plant.model import compile_model

# Plant keys that change numbers of the compiled model, never its layout, and that no
# controller reads.
KEYS = (
    "mass_ratio",
    "tissue_mass_kg",
    "servo_kp",
    "servo_kv",
    "phantom",
    "k_env_ratio",
    "contact_damping_ratio",
    "friction",
)

# The model arrays those keys reach (MuJoCo's names; MJX uses the same).
FIELDS = (
    "body_mass",
    "body_subtreemass",
    "body_inertia",
    "body_invweight0",
    "dof_M0",
    "dof_invweight0",
    "geom_solref",
    "geom_solimp",
    "geom_friction",
    "actuator_gainprm",
    "actuator_biasprm",
    "actuator_acc0",
)
STAT = ("meanmass", "meaninertia")  # model.stat entries derived from the masses

_DEFAULTS = {k: PlantParams.model_fields[k].default for k in KEYS}


def layout(plant: PlantParams) -> PlantParams:
    """The plant whose compiled model every plant differing only in :data:`KEYS` shares
    (kept for the plant instance: :mod:`mcengine.memo`)."""
    return _layout(plant)


_layout = ByIdentity(lambda plant: plant.model_copy(update=_DEFAULTS), maxsize=1 << 14)


@lru_cache(maxsize=16)
def _work(base: PlantParams):
    """A private working copy of the layout's MuJoCo C model, its data, and its ids."""
    compiled, _ = compile_model(base)
    m = copy.copy(compiled)
    d = mujoco.MjData(m)
    body = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("tip", "tissue")}
    servos = [i for i in range(m.nu) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i).startswith("servo_")]
    inertia = {n: compiled.body_inertia[b] / compiled.body_mass[b] for n, b in body.items()}
    return m, d, body, np.asarray(servos), inertia


def model_fields(plant: PlantParams) -> dict[str, np.ndarray]:
    """The :data:`FIELDS` and ``stat.`` :data:`STAT` arrays of the plant's compiled model
    (read-only arrays, kept for plants that repeat: a derivative's shifted set-ups of a
    parameter outside the plant rebuild every plant as it was)."""
    return dict(_model_fields(plant))


@lru_cache(maxsize=4096)
def _model_fields(plant: PlantParams) -> tuple[tuple[str, np.ndarray], ...]:
    m, d, body, servos, inertia = _work(layout(plant))
    v = numbers(plant)
    for name, mass in (("tip", v.m_tip), ("tissue", v.m_tissue)):
        m.body_mass[body[name]] = mass
        m.body_inertia[body[name]] = inertia[name] * mass
    m.geom_solref[:] = (-v.stiff, -v.damp)
    m.geom_solimp[:, :2] = v.d
    m.geom_friction[:, 0] = v.friction
    m.actuator_gainprm[servos, 0] = v.kp
    m.actuator_biasprm[servos, 1] = -v.kp
    m.actuator_biasprm[servos, 2] = -v.kv
    mujoco.mj_setConst(m, d)
    out = {f: np.array(getattr(m, f)) for f in FIELDS}
    # the compiler's statistics (mj_setConst leaves them): mean body mass and mean
    # diagonal inertia at qpos0, over the non-world bodies / all dofs
    out["stat.meanmass"] = np.array(m.body_mass[1:].mean())
    out["stat.meaninertia"] = np.array(out["dof_M0"].mean())
    for x in out.values():
        x.flags.writeable = False
    return tuple(out.items())
