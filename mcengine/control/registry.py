"""Public controller names (SPEC §3) -> a controller family plus its switches.

Names are public: do not rename. The table is data, listed once. Besides these names a
config may name a user's controller by import path, ``package.module:Name`` (the
attribute is a :class:`~mcengine.control.family.Family` or a :class:`ControllerSpec`),
or by the name of an installed entry point in the group ``mcengine.controllers``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import entry_points
from types import MappingProxyType
from typing import Any

from mcengine.control.families import coupled, force_mpc, impedance, lab_pd, preview_adaptive, preview_ekf, preview_mpc
from mcengine.control.family import Family

ENTRY_POINT_GROUP = "mcengine.controllers"


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    dof: int
    family: Family = field(compare=False)
    switches: MappingProxyType = field(default_factory=lambda: MappingProxyType({}), compare=False)


def _spec(name: str, dof: int, family: Family, **switches: Any) -> ControllerSpec:
    return ControllerSpec(name, dof, family, MappingProxyType(switches))


_SPECS = [
    _spec("lab_pd", 1, lab_pd.FAMILY),
    _spec("impedance", 1, impedance.FAMILY),
    _spec("preview_mpc", 1, preview_mpc.FAMILY),
    _spec("neither", 1, preview_mpc.FAMILY, preview=False, offset_free=False),
    _spec("preview_only", 1, preview_mpc.FAMILY, preview=True, offset_free=False),
    _spec("offset_free_only", 1, preview_mpc.FAMILY, preview=False, offset_free=True),
    _spec("full", 1, preview_mpc.FAMILY),
    _spec("force_hard", 1, force_mpc.FAMILY, soft=False),  # SPEC §3.6
    _spec("force_soft", 1, force_mpc.FAMILY, soft=True),
    # 3-DOF (SPEC §3.4).
    _spec("lab_pd_3axis", 3, lab_pd.FAMILY),
    _spec("axial_only", 3, preview_mpc.FAMILY),
    _spec("coupled_hard", 3, coupled.FAMILY, rows="hard"),
    _spec("coupled_soft", 3, coupled.FAMILY, rows="soft"),
    _spec("no_row", 3, coupled.FAMILY, rows="none"),
    # Cardiac-rate drift (SPEC §3.5): fixed-frequency preview is preview_mpc at the assumed rate.
    _spec("preview_fixed", 1, preview_mpc.FAMILY),
    _spec("preview_adaptive", 1, preview_adaptive.FAMILY),
    _spec("preview_ekf", 1, preview_ekf.FAMILY),
]

CONTROLLERS: dict[str, ControllerSpec] = {s.name: s for s in _SPECS}


class UnknownController(KeyError):
    """A controller name that is neither public nor an importable plug-in."""

    def __str__(self) -> str:
        return str(self.args[0])


def _from_object(name: str, obj: Any, dof: int | None) -> ControllerSpec:
    if isinstance(obj, ControllerSpec):
        return ControllerSpec(name, obj.dof, obj.family, obj.switches)
    if isinstance(obj, Family):
        d = dof if dof in obj.dofs else obj.dofs[0]
        return ControllerSpec(name, d, obj)
    raise UnknownController(f"{name!r} names a {type(obj).__name__}, not an mcengine Family or ControllerSpec")


@lru_cache(maxsize=None)
def _plugin(name: str, dof: int | None) -> ControllerSpec:
    target = name
    if ":" not in name:
        eps = {e.name: e for e in entry_points(group=ENTRY_POINT_GROUP)}
        if name not in eps:
            raise UnknownController(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}"
                                    f" (or package.module:Name, or an entry point in {ENTRY_POINT_GROUP})")
        target = eps[name].value
    module, _, attr = target.partition(":")
    try:
        obj = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise UnknownController(f"controller {name!r}: cannot import {target!r} ({type(e).__name__}: {e})") from None
    return _from_object(name, obj, dof)


def get(name: str, dof: int | None = None) -> ControllerSpec:
    """The spec of a public name, an import path ``pkg.mod:Name`` or an entry point name.

    ``dof`` picks the DOF of a plug-in family that supports several (default: its first).
    """
    spec = CONTROLLERS.get(name)
    return spec if spec is not None else _plugin(name, dof)
