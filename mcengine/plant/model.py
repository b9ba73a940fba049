"""The MuJoCo C plant: compiled model, index map, stepper (CPU reference path), calibration probes.

:class:`CPlant` is the reference path's stepper: ``reset``, ``read`` (a
:class:`~mcengine.rollout.tick.Reading`-shaped tuple of NumPy arrays), ``step`` and
``tip_force``. The MJX twin is :mod:`mcengine.plant.mjx_plant`; both load the same MJCF.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from mcengine.params import PlantParams
from mcengine.plant.mjcf import build_mjcf


class MujocoWarning(RuntimeWarning):
    """A warning of MuJoCo C (e.g. "Nan, Inf or huge value in QACC"), as a Python warning.

    The episode's row records the consequence (a reset state is status ``diverged``);
    this only says what MuJoCo said."""


def _mujoco_warning(message: str) -> None:
    try:
        warnings.warn(f"MuJoCo: {message.strip()}", MujocoWarning, stacklevel=2)
    except Exception:  # noqa: BLE001 - never raise into MuJoCo's C stack (e.g. under -W error)
        pass


def route_mujoco_warnings() -> None:
    """Send MuJoCo C's warnings to :func:`warnings.warn` instead of its default handler,
    which prints them and appends them to ``MUJOCO_LOG.TXT`` in the current directory
    (a file no command asked for). Idempotent; a handler someone else set is kept."""
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


route_mujoco_warnings()  # every MuJoCo model of mcengine (CPU and MJX) is compiled through this module


@dataclass(frozen=True)
class Indices:
    """qpos/qvel/ctrl addresses, looked up once after the model is built.

    Axis order is (z,) for 1-DOF and (z, x, y) for 3-DOF so that index 0 is
    always the insertion axis.
    """

    tip_q: tuple[int, ...]
    tip_v: tuple[int, ...]
    tissue_q: tuple[int, ...]
    tissue_v: tuple[int, ...]
    tip_ctrl: tuple[int, ...]
    servo_ctrl: tuple[int, ...]


def axes(dof: int) -> tuple[str, ...]:
    return ("z",) if dof == 1 else ("z", "x", "y")


def indices(model: mujoco.MjModel, dof: int) -> Indices:
    def jq(name):
        return int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])

    def jv(name):
        return int(model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])

    def act(name):
        return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name))

    ax = axes(dof)
    return Indices(
        tip_q=tuple(jq(f"tip_{a}") for a in ax),
        tip_v=tuple(jv(f"tip_{a}") for a in ax),
        tissue_q=tuple(jq(f"tissue_{a}") for a in ax),
        tissue_v=tuple(jv(f"tissue_{a}") for a in ax),
        tip_ctrl=tuple(act(f"tip_{a}") for a in ax),
        servo_ctrl=tuple(act(f"servo_{a}") for a in ax),
    )


@lru_cache(maxsize=64)
def compile_model(plant: PlantParams) -> tuple[mujoco.MjModel, Indices]:
    """MuJoCo C model of the plant (``mj_setConst`` runs at compile)."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(plant))
    return model, indices(model, plant.dof)


class CPlant:
    """One MuJoCo C episode: the plant's state, read and stepped from Python."""

    def __init__(self, plant: PlantParams):
        self.model, idx = compile_model(plant)
        self.data = mujoco.MjData(self.model)
        self.tq, self.tv, self.sq, self.sv, self.tc, self.sc = (
            list(x) for x in (idx.tip_q, idx.tip_v, idx.tissue_q, idx.tissue_v, idx.tip_ctrl, idx.servo_ctrl)
        )
        # Index arrays of the packed per-tick reading and command (one gather per array)
        n = len(self.tq)
        self._pos, self._row_pos = np.array(self.tq + self.sq), np.r_[0:n, 2 * n : 3 * n]
        self._vel, self._row_vel = np.array(self.tv + self.sv), np.r_[n : 2 * n, 3 * n : 4 * n]
        self._tip_v, self._ctrl = np.array(self.tv), np.array(self.tc + self.sc)
        self._badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)

    def reset(self, tip0, s0, sdot0) -> None:
        self.data.qpos[self.tq] = tip0
        self.data.qpos[self.sq] = s0
        self.data.qvel[self.sv] = sdot0

    def read(self):
        """(p, v, s, sdot, bad): tip and tissue state; ``bad`` when MuJoCo C reset a
        state whose acceleration blew up (MJX would go non-finite instead)."""
        d = self.data
        bad = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
        return d.qpos[self.tq].copy(), d.qvel[self.tv].copy(), d.qpos[self.sq].copy(), d.qvel[self.sv].copy(), bad

    def step(self, u_cmd, servo) -> None:
        self.data.ctrl[self.tc] = u_cmd
        self.data.ctrl[self.sc] = servo
        mujoco.mj_step(self.model, self.data)

    def tip_force(self):
        """The tip's constraint force of the step just taken (normal on z, friction on x, y)."""
        return self.data.qfrc_constraint[self.tv].copy()

    def read_into(self, row) -> None:
        """:meth:`read` and :meth:`tip_force` packed into ``row`` in place (the CPU rollout's
        per-tick reading, no allocation): ``[p, v, s, sdot, bad, force]``, dof each but bad."""
        d, n = self.data, len(self.tq)
        row[self._row_pos] = d.qpos[self._pos]
        row[self._row_vel] = d.qvel[self._vel]
        row[4 * n] = d.warning[self._badqacc].number > 0
        row[4 * n + 1 :] = d.qfrc_constraint[self._tip_v]

    def step_packed(self, cmd) -> None:
        """:meth:`step` with ``[u_cmd, servo]`` as one vector."""
        self.data.ctrl[self._ctrl] = cmd
        mujoco.mj_step(self.model, self.data)


def measure_static_stiffness(plant: PlantParams, force_N: float, settle_s: float = 3.0) -> float:
    """Penetration (m) under a constant downward force on the tip, tissue held at 0.

    Used to record the force–penetration curve: the tip's own weight is
    compensated so that ``force_N`` is the only load.
    """
    model, idx = compile_model(plant)
    data = mujoco.MjData(model)
    m_tip = plant.tip_mass_kg * plant.mass_ratio
    z = idx.tip_q[0]
    data.qpos[z] = 0.0
    for _ in range(int(settle_s / model.opt.timestep)):
        data.ctrl[idx.tip_ctrl[0]] = m_tip * 9.81 - force_N
        data.ctrl[idx.servo_ctrl[0]] = 0.0
        mujoco.mj_step(model, data)
    gap = data.qpos[z] - data.qpos[idx.tissue_q[0]]
    return float(-gap)


def body_invweight_sum(plant: PlantParams) -> float:
    model, _ = compile_model(plant)
    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "tip")
    tissue = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "tissue")
    return float(model.body_invweight0[tip, 0] + model.body_invweight0[tissue, 0])
