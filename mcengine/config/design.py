"""Sampling designs (``design:`` in a study config): checks, and the ordered design points.

SALib generates the unit-cube sample matrix; each column is mapped to its bounds the
way SALib's own ``scale_samples`` does (``u * (hi - lo) + lo``), so a continuous
column equals SALib's scaled matrix bit for bit; a column with ``step`` is quantised
to the levels ``lo + k * step``, ``k = min(floor(u * L), L - 1)`` with ``L`` levels
(each level equally likely). The row order is SALib's, and it is the contract its
estimators rely on:

- ``sobol`` (``SALib.sample.sobol``, scrambled Sobol' sequence, ``seed`` = scramble
  seed): per base sample ``j`` the rows ``A, AB_1 .. AB_D, [BA_1 .. BA_D,] B``, i.e.
  ``D + 2`` (``2 D + 2`` with ``second_order``) consecutive rows. The first ``n/4`` or
  ``n/2`` groups are themselves a valid Saltelli design (a prefix of the Sobol'
  sequence), which ``mcengine sensitivity`` uses for its convergence columns.
- ``morris`` (``SALib.sample.morris``, ``levels`` grid levels): ``n`` trajectories of
  ``D + 1`` rows, block ``traj_<t>``.
- ``latin`` (``SALib.sample.latin``): ``n`` rows, block ``LHS``.

Noise: ``common`` runs every design row with every seed of ``seeds`` (common random
numbers: differences between rows are parameter effects, paired; the analysis averages
over seeds per row); ``per_row`` runs design row ``i`` with seed ``seeds.start + i``
only (``seeds.count`` must stay 1), so the noise realisation is one more, unnamed,
factor of the model: its effect shows up as the part of the variance no parameter
explains (1 - sum S1 and inflated ST).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from mcengine.config.schema import (
    LEAVES,
    DesignConfig,
    Issue,
    _strip_value_error,
    _unknown_axis_message,
    describe_field,
    fmt_value,
    validate_leaf,
)

if TYPE_CHECKING:
    from mcengine.config.schema import StudyConfig

__all__ = [
    "DesignPoint",
    "design_issues",
    "design_points",
    "salib_problem",
    "unit_samples",
    "block_labels",
    "rows_per_group",
    "n_rows",
]

DESIGN_COLUMNS = ("design_row", "design_block")


@dataclass(frozen=True)
class DesignPoint:
    row: int  # index in SALib's sample matrix
    block: str
    values: Mapping[str, Any]  # dotted path -> value (quantised where a step is given)


# --------------------------------------------------------------------------- sampling


def salib_problem(design: DesignConfig) -> dict[str, Any]:
    """The SALib problem dict in the design's real bounds (parameter order = file order)."""
    return {
        "num_vars": len(design.parameters),
        "names": list(design.parameters),
        "bounds": [list(p.bounds) for p in design.parameters.values()],
    }


def rows_per_group(design: DesignConfig) -> int:
    """Rows per base sample (sobol) or per trajectory (morris); 1 for latin."""
    d = len(design.parameters)
    if design.method == "sobol":
        return 2 * d + 2 if design.second_order else d + 2
    if design.method == "morris":
        return d + 1
    return 1


def n_rows(design: DesignConfig) -> int:
    """The number of rows SALib's sampler returns, without sampling: ``n`` groups of
    :func:`rows_per_group` rows (latin: ``n`` rows). Lets the plan's size be checked
    before a huge ``design.n`` allocates its matrix."""
    return design.n * rows_per_group(design)


def unit_samples(design: DesignConfig) -> np.ndarray:
    """SALib's sample matrix on the unit cube, in SALib's row order."""
    d = len(design.parameters)
    unit = {"num_vars": d, "names": list(design.parameters), "bounds": [[0.0, 1.0]] * d}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SALib's Sobol' convergence notes; n was checked
        if design.method == "sobol":
            from SALib.sample import sobol

            return sobol.sample(unit, design.n, calc_second_order=design.second_order, scramble=True, seed=design.seed)
        if design.method == "morris":
            from SALib.sample import morris

            return morris.sample(unit, design.n, num_levels=design.levels, seed=design.seed)
        from SALib.sample import latin

        return latin.sample(unit, design.n, seed=design.seed)


def n_levels(lo: float, hi: float, step: float) -> int:
    return int(math.floor((hi - lo) / step + 1e-9)) + 1


def scale(design: DesignConfig, unit: np.ndarray) -> np.ndarray:
    """Unit samples -> parameter values (continuous: SALib's scaling; stepped: levels)."""
    out = np.empty_like(unit)
    for j, p in enumerate(design.parameters.values()):
        lo, hi = p.bounds
        if p.step is None:
            out[:, j] = unit[:, j] * (hi - lo) + lo  # as SALib.util.scale_samples
        else:
            L = n_levels(lo, hi, p.step)
            k = np.minimum(np.floor(unit[:, j] * L), L - 1)
            out[:, j] = lo + k * p.step
    return out


def block_labels(design: DesignConfig, n_rows: int) -> list[str]:
    """The block of each row of SALib's matrix (see the module docstring)."""
    d = len(design.parameters)
    if design.method == "sobol":
        group = ["A"] + [f"AB_{i + 1}" for i in range(d)]
        if design.second_order:
            group += [f"BA_{i + 1}" for i in range(d)]
        group += ["B"]
        return [group[r % len(group)] for r in range(n_rows)]
    if design.method == "morris":
        return [f"traj_{r // (d + 1)}" for r in range(n_rows)]
    return ["LHS"] * n_rows


def design_points(design: DesignConfig) -> list[DesignPoint]:
    """Every design point in SALib's row order, with its row index and block."""
    values = scale(design, unit_samples(design))
    blocks = block_labels(design, len(values))
    names = list(design.parameters)
    cast = [int if LEAVES[n].info.annotation is int else float for n in names]
    return [
        DesignPoint(r, blocks[r], {name: cast[j](values[r, j]) for j, name in enumerate(names)})
        for r in range(len(values))
    ]


# --------------------------------------------------------------------------- checks


def _numeric_type(leaf) -> type | None:
    """float or int for a numeric leaf (``float | None`` counts as float), else None."""
    import types
    import typing

    ann = leaf.info.annotation
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(ann) if a is not type(None)]
        ann = rest[0] if len(rest) == 1 else None
    return ann if ann in (float, int) else None


def _structure_keys(base: dict, path: str, value: Any, controllers: list[str]) -> list[Any] | None:
    from mcengine.config.plan import params_at
    from mcengine.rollout.batched import structure_key

    try:
        params = params_at(base, {path: value})
    except ValidationError:
        return None
    return [structure_key(params, c) for c in controllers]


def design_issues(config: StudyConfig, base: dict) -> list[Issue]:
    """Every problem of ``config.design`` in the context of the whole study (dotted paths)."""
    from mcengine.control.registry import CONTROLLERS
    from mcengine.metrics import metric_columns

    d = config.design
    assert d is not None
    issues: list[Issue] = []
    if config.grid or config.zip:
        given = ", ".join([f"grid.{k}" for k in config.grid] + [f"zip.{k}" for k in config.zip])
        issues.append(
            Issue(
                "design",
                f"a design replaces grid: and zip: (its rows are the points); remove {given} "
                "or sample them as design.parameters",
            )
        )
    if d.method == "sobol" and (d.n < 4 or d.n & (d.n - 1)):
        p2 = 1 << max(2, round(math.log2(max(d.n, 1))))
        issues.append(
            Issue(
                "design.n",
                f"given {d.n}: sobol needs a power of two >= 4 (the Sobol' sequence's balance "
                f"properties, and the n/4, n/2 convergence prefixes), e.g. {p2}",
            )
        )
    if d.method == "morris" and d.n < 2:
        issues.append(Issue("design.n", f"given {d.n}: morris needs at least 2 trajectories"))
    if d.method == "latin" and d.n < 2:
        issues.append(Issue("design.n", f"given {d.n}: a Latin hypercube needs at least 2 rows"))
    if d.second_order and d.method != "sobol":
        issues.append(Issue("design.second_order", f"second-order indices are a sobol option, not {d.method}"))
    if d.method == "sobol" and d.second_order and len(d.parameters) < 2:
        issues.append(Issue("design.second_order", "second-order indices need at least 2 parameters"))
    if d.noise == "per_row" and config.seeds.count != 1:
        issues.append(
            Issue(
                "seeds.count",
                f"given {config.seeds.count}: with design.noise: per_row, row i runs seed "
                "seeds.start + i, so seeds.count must be 1 (use noise: common to run every seed on every row)",
            )
        )

    known = [c for c in config.controllers if c in CONTROLLERS]
    for path, p in d.parameters.items():
        where = f"design.parameters.{path}"
        leaf = LEAVES.get(path)
        if leaf is None:
            issues.append(Issue(where, _unknown_axis_message(path).replace("grid axis", "design parameter")))
            continue
        kind = _numeric_type(leaf)
        if kind is None:
            issues.append(
                Issue(
                    where,
                    f"`{path}` is not a numeric key ({describe_field(leaf.info, path)}); "
                    "a design samples numbers only (use a separate study per choice)",
                )
            )
            continue
        lo, hi = p.bounds
        if not lo < hi:
            issues.append(
                Issue(where, f"bounds {fmt_value([lo, hi])} are empty or inverted; give [lo, hi] with lo < hi")
            )
            continue
        if kind is int and p.step is None:
            issues.append(Issue(where, f"`{path}` is an integer key; give {{bounds: [lo, hi], step: 1}}"))
            continue
        if p.step is not None and p.step > hi - lo:
            issues.append(
                Issue(f"{where}.step", f"step {fmt_value(p.step)} is larger than hi - lo = {fmt_value(hi - lo)}")
            )
            continue
        if p.step is not None and d.method == "morris" and n_levels(lo, hi, p.step) < d.levels:
            issues.append(
                Issue(
                    f"{where}.step",
                    f"gives {n_levels(lo, hi, p.step)} levels, fewer than design.levels = "
                    f"{d.levels}: some Morris steps would not move it (use a smaller step or fewer levels)",
                )
            )
            continue
        hi_value = hi if p.step is None else lo + (n_levels(lo, hi, p.step) - 1) * p.step
        bad = False
        for name, v in (("lo", lo), ("hi", hi_value)):
            try:
                validate_leaf(base, leaf, int(round(v)) if kind is int else v)
            except ValidationError as e:
                why = "; ".join(_strip_value_error(x["msg"]) for x in e.errors())
                issues.append(
                    Issue(
                        where,
                        f"{name} = {fmt_value(v)} is not a valid value: {why} "
                        f"(allowed: {describe_field(leaf.info, path)})",
                    )
                )
                bad = True
        if bad or not known:
            continue
        keys_lo = _structure_keys(base, path, lo, known)
        keys_hi = _structure_keys(base, path, hi_value, known)
        if keys_lo is not None and keys_hi is not None:
            differ = [c for c, a, b in zip(known, keys_lo, keys_hi) if a != b]
            if differ:
                issues.append(
                    Issue(
                        where,
                        f"`{path}` is structural for {', '.join(differ)}: each sampled value would "
                        "compile its own rollout (one compile per design row); sample only data keys, and "
                        "sweep this one with grid: in separate studies",
                    )
                )

    dofs = {CONTROLLERS[c].dof for c in known} or {config.plant.dof}
    allowed = [m for m in metric_columns(min(dofs)) if all(m in metric_columns(x) for x in dofs)]
    seen: set[str] = set()
    for i, name in enumerate(d.outputs):
        if name in seen:
            issues.append(Issue(f"design.outputs[{i}]", f"output {name!r} is listed twice"))
        seen.add(name)
        if name == "failed":
            issues.append(
                Issue(f"design.outputs[{i}]", "`failed` (the failure indicator) is always analysed; do not list it")
            )
        elif name not in allowed:
            import difflib

            close = difflib.get_close_matches(name, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            issues.append(
                Issue(
                    f"design.outputs[{i}]",
                    f"{name!r} is not a metric of the {'/'.join(map(str, sorted(dofs)))}-DOF "
                    f"controllers{hint}; metrics: {', '.join(allowed)}",
                )
            )
        else:
            issues += _window_issues(config, i, name)
    return issues


def _window_issues(config: StudyConfig, i: int, name: str) -> list[Issue]:
    """An output measured in a window that starts at or after the episode's end is NaN on
    every row (no tick in the window), so the analysis would have nothing to analyse; the
    boundary and gradient commands refuse such a metric the same way. With ``duration_s``
    sampled, its lower bound is the shortest episode."""
    from mcengine.metrics import METRICS

    windows = {m.window for m in METRICS if m.name == name} - {"all"}
    sampled = config.design.parameters.get("duration_s")
    shortest, which = (
        (sampled.bounds[0], "the lower bound of design.parameters.duration_s")
        if sampled is not None
        else (config.duration_s, "duration_s")
    )
    for w in sorted(windows):
        start = getattr(config.task, f"{w}_window_s")[0]
        if shortest <= start:
            return [
                Issue(
                    f"design.outputs[{i}]",
                    f"{name!r} is measured in the {w} window, which starts at "
                    f"task.{w}_window_s[0] = {start:g} s, but {which} = {shortest:g} s ends the episode "
                    "before it (the output would be NaN on every row); lengthen duration_s or move the window",
                )
            ]
    return []
