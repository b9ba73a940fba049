"""Public controller names (SPEC §3) -> a controller family plus its switches.

Names are public: do not rename. The table is data, listed once. Besides these names a
config may name a user's controller by import path, ``package.module:Name`` (the
attribute is a :class:`~mcengine.control.family.Family` or a :class:`ControllerSpec`),
or by the name of an installed entry point in the group ``mcengine.controllers``.

Naming a plug-in (or installing a package that declares one under the entry-point group
and naming it) imports its module, which runs its code. A plug-in that cannot be used
is a :class:`PluginError` (the config's ``controllers[i]`` names it): its module fails
to import (any exception, a ``SyntaxError`` included), the name is not
``package.module:Name``, or its family's ``init``/``pre``/``post`` raise on, or return
the wrong structure for, the documented inputs (checked once when it is resolved,
:func:`mcengine.control.family.check_shapes`: traced, nothing compiled or run).

The public names are data (:data:`BUILTINS`: DOF, family module, switches), so checking
a config that names only them imports no family and no JAX; a family module is imported
when its spec is first asked for (:data:`CONTROLLERS`, :func:`get`).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cache, lru_cache
from importlib.metadata import entry_points
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from mcengine.control.family import Family

ENTRY_POINT_GROUP = "mcengine.controllers"


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    dof: int
    family: Family = field(compare=False)
    switches: MappingProxyType = field(default_factory=lambda: MappingProxyType({}), compare=False)


class Builtin(NamedTuple):
    """A public name as data: its DOF, the module of its family under
    ``mcengine.control.families`` (whose ``FAMILY.name`` it is) and its switches."""

    dof: int
    family: str
    switches: Mapping[str, Any] = MappingProxyType({})


def _builtin(dof: int, family: str, **switches: Any) -> Builtin:
    return Builtin(dof, family, MappingProxyType(switches))


BUILTINS: Mapping[str, Builtin] = MappingProxyType(
    {
        "lab_pd": _builtin(1, "lab_pd"),
        "impedance": _builtin(1, "impedance"),
        "preview_mpc": _builtin(1, "preview_mpc"),
        "neither": _builtin(1, "preview_mpc", preview=False, offset_free=False),
        "preview_only": _builtin(1, "preview_mpc", preview=True, offset_free=False),
        "offset_free_only": _builtin(1, "preview_mpc", preview=False, offset_free=True),
        "full": _builtin(1, "preview_mpc"),
        "force_hard": _builtin(1, "force_mpc", soft=False),  # SPEC §3.6
        "force_soft": _builtin(1, "force_mpc", soft=True),
        # 3-DOF (SPEC §3.4).
        "lab_pd_3axis": _builtin(3, "lab_pd"),
        "axial_only": _builtin(3, "preview_mpc"),
        "coupled_hard": _builtin(3, "coupled", rows="hard"),
        "coupled_soft": _builtin(3, "coupled", rows="soft"),
        "no_row": _builtin(3, "coupled", rows="none"),
        # Cardiac-rate drift (SPEC §3.5): fixed-frequency preview is preview_mpc at the assumed rate.
        "preview_fixed": _builtin(1, "preview_mpc"),
        "preview_adaptive": _builtin(1, "preview_adaptive"),
        "preview_ekf": _builtin(1, "preview_ekf"),
    }
)
"""The public names, known without importing a family (nor JAX): what config validation
needs (names, DOFs, family names). :data:`CONTROLLERS` builds the specs from it."""


class _Specs(Mapping[str, ControllerSpec]):
    """name -> :class:`ControllerSpec` of the public names; a family module (and with it
    JAX) is imported on the first lookup of a name that uses it, and each spec is built
    once. Iterating, ``len`` and ``in`` import nothing."""

    def __init__(self, table: Mapping[str, Builtin]):
        self._table = table
        self._built: dict[str, ControllerSpec] = {}

    def __getitem__(self, name: str) -> ControllerSpec:
        spec = self._built.get(name)
        if spec is None:
            b = self._table[name]
            module = importlib.import_module(f"mcengine.control.families.{b.family}")
            spec = self._built[name] = ControllerSpec(name, b.dof, module.FAMILY, b.switches)
        return spec

    def __contains__(self, name: object) -> bool:
        return name in self._table

    def __iter__(self) -> Iterator[str]:
        return iter(self._table)

    def __len__(self) -> int:
        return len(self._table)

    def __repr__(self) -> str:
        return f"CONTROLLERS({', '.join(self._table)})"


CONTROLLERS: Mapping[str, ControllerSpec] = _Specs(BUILTINS)


_FAMILY_NAMES = ("Family", "FamilyShapeError", "_one_line", "check_shapes", "static_view")


def __getattr__(name: str) -> Any:
    """The family protocol's names (:mod:`mcengine.control.family`, which imports JAX),
    imported on first use."""
    if name in _FAMILY_NAMES:
        from mcengine.control import family

        value = getattr(family, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _family(name: str) -> Any:
    """:func:`__getattr__` for this module's own code (a global lookup does not call it);
    a value set on the module (a test's monkeypatch) wins."""
    return globals()[name] if name in globals() else __getattr__(name)


class UnknownController(KeyError):
    """A controller name that is neither public nor an importable plug-in."""

    def __str__(self) -> str:
        return str(self.args[0])


class PluginError(UnknownController):
    """A plug-in controller that is named but cannot be used: its module does not import,
    its attribute is not a family, or the family returns the wrong structure."""


def _from_object(name: str, obj: Any, dof: int | None) -> ControllerSpec:
    Family = _family("Family")
    if isinstance(obj, ControllerSpec):
        return ControllerSpec(name, obj.dof, obj.family, obj.switches)
    if isinstance(obj, Family):
        if not obj.dofs:
            raise PluginError(f"controller {name!r}: family {obj.name!r} declares no dofs (give e.g. dofs=(1,))")
        d = dof if dof in obj.dofs else obj.dofs[0]
        return ControllerSpec(name, d, obj)
    raise PluginError(f"{name!r} names a {type(obj).__name__}, not an mcengine Family or ControllerSpec")


@cache
def _plugin(name: str, dof: int | None) -> ControllerSpec:
    target = name
    if ":" not in name:
        eps = {e.name: e for e in entry_points(group=ENTRY_POINT_GROUP)}
        if name not in eps:
            raise UnknownController(
                f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}"
                f" (or package.module:Name, or an entry point in {ENTRY_POINT_GROUP})"
            )
        target = eps[name].value
    module, _, attr = (s.strip() for s in target.partition(":"))
    via = "" if target == name else f" (entry point {name!r} of {ENTRY_POINT_GROUP})"
    if not module or not attr or any(not p.isidentifier() for p in attr.split(".")):
        what = "no module" if not module else "no attribute" if not attr else f"attribute {attr!r} is not a dotted name"
        raise PluginError(
            f"controller {name!r}{via}: {what} in {target!r}; expected package.module:Name "
            f"(a module to import and the Family or ControllerSpec in it)"
        )
    _one_line = _family("_one_line")
    try:
        obj = importlib.import_module(module)
    except ModuleNotFoundError as e:
        raise PluginError(f"controller {name!r}{via}: cannot import module {module!r} ({_one_line(e)})") from None
    except (Exception, SystemExit) as e:  # noqa: BLE001 - the plug-in's own code raised on import
        raise PluginError(f"controller {name!r}{via}: importing module {module!r} raised {_one_line(e)}") from None
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError as e:
        raise PluginError(f"controller {name!r}{via}: cannot import {target!r} ({_one_line(e)})") from None
    return _from_object(name, obj, dof)


def _params_at(params, dof: int):
    """``params`` (default: the defaults) with ``plant.dof = dof``."""
    from mcengine.params import Params, PlantParams

    if params is None:
        return Params(plant=PlantParams(dof=dof))
    if params.plant.dof == dof:
        return params
    return params.model_copy(update={"plant": params.plant.model_copy(update={"dof": dof})})


@lru_cache(maxsize=256)
def _checked(spec: ControllerSpec, dof: int, params) -> None:
    """Build the family's static part and constants from ``params`` at ``plant.dof = dof``
    and trace its functions on the documented inputs
    (:func:`~mcengine.control.family.check_shapes`)."""
    import jax

    FamilyShapeError, _one_line = _family("FamilyShapeError"), _family("_one_line")
    check_shapes, static_view = _family("check_shapes"), _family("static_view")
    fam = spec.family
    p = _params_at(params, dof)
    where = f"controller {spec.name!r}: family {fam.name!r}" + (f" at plant.dof = {dof}" if len(fam.dofs) > 1 else "")
    stage = "build"
    try:
        with jax.enable_x64(True):
            static = fam.build(static_view(fam, p), spec.switches)
            stage = "consts"
            cc = fam.consts(p, static, spec.switches)
            stage = "qp"
            fam.qp(static)
            check_shapes(fam, static, cc, dof)
    except FamilyShapeError as e:
        raise PluginError(f"{where}: {e}") from None
    except Exception as e:  # noqa: BLE001 - the plug-in's own code raised
        raise PluginError(f"{where}: {stage} raised {_one_line(e)}") from None


def get(name: str, dof: int | None = None, params=None) -> ControllerSpec:
    """The spec of a public name, an import path ``pkg.mod:Name`` or an entry point name.

    ``dof`` picks the DOF of a plug-in family that supports several (default: its first).
    A plug-in's family is checked once, at each DOF it declares, with
    :func:`~mcengine.control.family.check_shapes` on ``params`` (default: the defaults);
    :class:`PluginError` says what is wrong.
    """
    spec = CONTROLLERS.get(name)
    if spec is not None:
        return spec
    spec = _plugin(name, dof)
    for d in sorted({*spec.family.dofs, spec.dof}):
        _checked(spec, d, params)
    return spec
