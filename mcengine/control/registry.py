"""Public controller names (SPEC §3) and what each one is built from.

A controller is one of a few *families* (lab-frame PD, delayed-feedback impedance,
preview MPC, ...) with switches; the 2x2 ablation variants are the MPC family with
``preview`` and ``offset_free`` switched. Names are public: do not rename.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Family = Literal["lab_pd", "impedance", "mpc"]


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    dof: int
    family: Family
    preview: bool = True
    offset_free: bool = True
    uses_qp: bool = False
    # 3-DOF only: how the lateral axes are handled.
    lateral: Literal["none", "lab_pd", "mpc"] = "none"
    shear_rows: Literal["none", "hard", "soft"] = "none"
    implemented: bool = True

    @property
    def structure(self) -> tuple:
        """What must be equal for two controllers to share one compiled rollout.

        The ablation switches (``preview``, ``offset_free``) are per-episode data.
        """
        return (self.dof, self.family, self.uses_qp, self.lateral, self.shear_rows)


_SPECS = [
    ControllerSpec("lab_pd", 1, "lab_pd"),
    ControllerSpec("impedance", 1, "impedance"),
    ControllerSpec("preview_mpc", 1, "mpc", uses_qp=True),
    ControllerSpec("neither", 1, "mpc", preview=False, offset_free=False, uses_qp=True),
    ControllerSpec("preview_only", 1, "mpc", preview=True, offset_free=False, uses_qp=True),
    ControllerSpec("offset_free_only", 1, "mpc", preview=False, offset_free=True, uses_qp=True),
    ControllerSpec("full", 1, "mpc", uses_qp=True),
    # 3-DOF (SPEC §3.4).
    ControllerSpec("lab_pd_3axis", 3, "lab_pd", lateral="lab_pd"),
    ControllerSpec("axial_only", 3, "mpc", uses_qp=True, lateral="lab_pd"),
    ControllerSpec("coupled_hard", 3, "mpc", uses_qp=True, lateral="mpc", shear_rows="hard"),
    ControllerSpec("coupled_soft", 3, "mpc", uses_qp=True, lateral="mpc", shear_rows="soft"),
    ControllerSpec("no_row", 3, "mpc", uses_qp=True, lateral="mpc"),
]

CONTROLLERS: dict[str, ControllerSpec] = {s.name: s for s in _SPECS}


def get(name: str) -> ControllerSpec:
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}") from None
