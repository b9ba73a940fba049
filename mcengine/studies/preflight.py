"""The checks every front-end runs before any compute: the config's runtime keys and the output.

``sweep``, ``boundary``, ``gradient``, ``run`` and ``reproduce`` all call
:func:`check_runtime` (what a loaded, validated config can still get wrong only
against this machine, e.g. ``devices: 4`` on a one-GPU host), so a value one command
refuses is refused by every command; :func:`preflight` adds the output-directory
policy of :mod:`mcengine.results.outdir`. Both raise before anything is computed or
written (CLI exit 2).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from mcengine.config.schema import ConfigError, Issue, StudyConfig
from mcengine.params import Params
from mcengine.results import outdir
from mcengine.results.outdir import OutDir

__all__ = [
    "check_runtime",
    "structure_issues",
    "preflight",
    "writing",
    "sweep_dry_run",
    "plan_text",
    "Group",
    "structure_groups",
    "carry_bytes",
    "groups_text",
]


def check_runtime(config: StudyConfig) -> None:
    """ConfigError naming the key for what the schema cannot see: ``devices`` (backend jax)
    against this machine's local devices, and a design parameter that would change the
    compiled rollout (:func:`structure_issues`). Imports JAX only when devices are chosen
    or the config has a design."""
    if config.backend == "jax" and config.devices != "all":
        from mcengine.rollout.devices import local_devices

        try:
            local_devices(config.devices)
        except ValueError as e:
            raise ConfigError([Issue("devices", str(e))]) from None
    issues = structure_issues(config)
    if issues:
        raise ConfigError(issues)


def compile_key():
    """The rollout's compile key, ``(params, controller) -> key``: episodes with equal keys
    share one compiled rollout."""
    from mcengine.rollout import batched

    return batched.compile_key


def structure_issues(config: StudyConfig) -> list[Issue]:
    """A sampled design parameter whose lowest and highest values give a public controller
    different compile keys is structural: every design row would compile its own rollout.
    One issue per such ``design.parameters.<path>``; [] without a design."""
    from pydantic import ValidationError

    from mcengine.config.design import extremes
    from mcengine.config.paths import with_param
    from mcengine.control.registry import BUILTINS

    design = config.design
    known = [c for c in config.controllers if c in BUILTINS]
    if design is None or not known:
        return []
    key = compile_key()
    base = config.base_params()
    issues: list[Issue] = []
    for path, p in design.parameters.items():
        try:
            lo, hi = (with_param(base, {path: v}) for v in extremes(p))
        except ValidationError:  # a bound the schema refused already
            continue
        differ = [c for c in known if key(lo, c) != key(hi, c)]
        if differ:
            issues.append(
                Issue(
                    f"design.parameters.{path}",
                    f"`{path}` is structural for {', '.join(differ)}: each sampled value would "
                    "compile its own rollout (one compile per design row); sample only data keys, and "
                    "sweep this one with grid: in separate studies",
                )
            )
    return issues


def preflight(config: StudyConfig, out: OutDir | None, dry_run: bool = False) -> OutDir | None:
    """:func:`check_runtime`, then the output policy: :func:`~mcengine.results.outdir.check`
    for a dry run (nothing created), else :func:`~mcengine.results.outdir.prepare`
    (created and probe-written). ``out`` None: a command that writes no directory."""
    check_runtime(config)
    if out is None:
        return None
    return outdir.check(out) if dry_run else outdir.prepare(out)


@contextmanager
def writing(config: StudyConfig, out: OutDir) -> Iterator[OutDir]:
    """``with writing(config, out) as o: compute; write``: :func:`check_runtime`, then
    :func:`mcengine.results.outdir.writing` (prepared now; the directories it created are
    removed again if the body fails while they are still empty)."""
    check_runtime(config)
    with outdir.writing(out) as o:
        yield o


def sweep_dry_run(config: StudyConfig, out: OutDir, force: bool = False) -> str:
    """``mcengine sweep --dry-run``: every check a sweep makes before its first chunk (the plan
    and each of its points, ``devices``, a structural design key, the output directory, and
    what a dataset already there holds: a different config is refused unless ``force``, as
    the sweep would), with nothing created, locked beyond the read or written; the plan as
    text (:func:`plan_text`), with its compiles and an estimate of device memory on the
    batched path. Nothing is compiled or run (the estimate traces shapes only)."""
    from mcengine.config.plan import make_plan

    plan = make_plan(config)
    check_runtime(config)
    outdir.check(out, allow_dataset=True)
    state = "new"
    if out.path.is_dir() and outdir.is_dataset(out.path):
        from mcengine.results.store import SweepStore

        with SweepStore(out.path, plan, force=force) as store:  # reads (and briefly locks); writes nothing
            plan = store.plan
            if store.resuming:
                state = f"{len(store.done)}/{plan.n_chunks} chunks already done, {len(store.pending)} to run"
            elif getattr(store, "_clear", False):
                state = "holds results of another config: --force deletes them when the sweep starts"
            else:
                state = "nothing done yet"
    return plan_text(plan, out, state)


GROUP_PAIRS = 500
"""A dry run finds the compiles of at most this many (controller, point) pairs: each distinct
structure is built on the host (a few ms), so a plan of 10^5 points is counted in part."""


@dataclass(frozen=True)
class Group:
    """Episodes of a plan that share one compiled rollout (equal :func:`compile_key`)."""

    controllers: tuple[str, ...]
    dof: int
    episodes: int
    steps: int  # ticks per episode
    qp: tuple[int, int] | None  # (variables, rows) of the QP solved each tick; None: no QP
    solver: str
    dtype: str
    carry_bytes: int  # per episode: see carry_bytes


def structure_groups(pairs: Sequence[tuple[Params, str, int]]) -> list[Group]:
    """``(params, controller, episodes)`` -> the compiled-rollout groups of the batched path,
    in first-seen order: one compile each. Imports JAX; builds each distinct structure on
    the host (NumPy) and compiles nothing."""
    from mcengine.rollout import batched, tick

    found: dict[Any, dict[str, Any]] = {}
    for params, controller, n in pairs:
        group = batched.group_structure(params, controller)
        k = group.key
        g = found.get(k)
        if g is None:
            S = group.st
            qp = None if S.qp is None else (int(S.qp.A.shape[1]), int(S.qp.A.shape[0]))
            g = found[k] = {
                "controllers": {},
                "dof": S.dof,
                "episodes": 0,
                "steps": tick.n_steps(params),
                "qp": qp,
                "solver": "none" if qp is None else params.controller.solver or "admm",
                "dtype": params.dtype,
                "carry_bytes": carry_bytes(params, qp),
            }
        g["controllers"][controller] = None
        g["episodes"] += n
    return [Group(**{**g, "controllers": tuple(g["controllers"])}) for g in found.values()]


def carry_bytes(params: Params, qp: tuple[int, int] | None) -> int:
    """Bytes one episode adds to the batched rollout's carry, at the params' dtype: the MJX
    ``Data`` of its plant (shapes traced, nothing run), the ADMM iterate of its QP and the
    metric accumulator. Not counted: the controller's, observer's and sensor's own state (a
    few kB at most in the shipped families), the compiled program's temporaries, the solver
    factors and the models, which do not grow with the batch the same way."""
    import jax
    import mujoco
    from mujoco import mjx

    from mcengine.metrics import _STAT_KEYS, WINDOWS
    from mcengine.plant.mjcf import build_mjcf

    itemsize = 8 if params.dtype == "float64" else 4
    model = mujoco.MjModel.from_xml_string(build_mjcf(params.plant))
    with jax.enable_x64(params.dtype == "float64"):
        data = jax.eval_shape(lambda: mjx.make_data(model))
    total = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(data))
    if qp is not None:
        n, m = qp
        total += (n + 2 * m) * itemsize  # x, z, y of the ADMM warm start
    return total + len(WINDOWS) * (1 + len(_STAT_KEYS)) * itemsize


def _mib(n: float) -> str:
    return f"{n / 2**20:.3g} MiB" if n >= 2**20 else f"{n / 2**10:.3g} kB"


def groups_text(groups: Sequence[Group], batch: int, per_group: bool = True) -> list[str]:
    """The compiles of a plan and the device-memory estimate of a batch of ``batch`` episodes
    (``per_group``: at most a group's episodes run at once, else ``batch``), as the lines of
    a dry run."""
    lines = [f"  compiles {len(groups)} (structure groups of the batched path):"]
    for i, g in enumerate(groups):
        qp = "no QP" if g.qp is None else f"QP {g.qp[0]} variables x {g.qp[1]} rows ({g.solver})"
        lines.append(
            f"    [{i}] {', '.join(g.controllers)}: {g.dof}-DOF, {g.episodes} episodes, {g.steps} steps, "
            f"{qp}, {g.dtype}"
        )
    if groups:
        size = (lambda g: min(batch, g.episodes)) if per_group else (lambda g: batch)
        peak = max(groups, key=lambda g: g.carry_bytes * size(g))
        n = size(peak)
        lines.append(
            f"  device memory at least ~{_mib(peak.carry_bytes * n)}: the batched carry (MJX data, ADMM iterate, "
            f"metric accumulator) of {peak.carry_bytes} bytes an episode x {n} episodes at once "
            f"(group [{groups.index(peak)}]); not counted: the compiled program's temporaries, solver "
            "factors, models and the controllers' own state"
        )
    return lines


def plan_text(plan, out: OutDir, state: str = "new") -> str:
    """What a sweep of ``plan`` would run, in a few lines: episodes, chunks and, on the
    batched path, its compiles (:func:`structure_groups`) and a device-memory estimate."""
    cfg = plan.config
    design = cfg.design
    if design is not None:
        points = f"{len(plan.points)} design rows ({design.method}, n {design.n}, noise {design.noise})"
    else:
        axes = ", ".join(f"{a} ({len(v)})" for a, v in [*cfg.grid.items(), *cfg.zip.items()]) or "no axes"
        points = f"{len(plan.points)} grid points ({axes})"
    devices = f", devices {cfg.devices}" if cfg.backend == "jax" else ""
    lines = [
        f"study {cfg.study} (dry run: nothing computed or written)",
        f"  controllers {len(cfg.controllers)}: {', '.join(cfg.controllers)}",
        f"  {points}",
        f"  seeds {cfg.seeds.count} from {cfg.seeds.start}",
        f"  episodes {plan.n_episodes} in {plan.n_chunks} chunks of {plan.chunk_size}",
        f"  backend {cfg.backend}{devices}, dtype {cfg.dtype}",
    ]
    if cfg.numerics_backend == "jax":
        per_point = 1 if plan.per_row else cfg.seeds.count
        pairs = [(p, c, per_point) for c in cfg.controllers for p in plan.params]
        found = groups_text(structure_groups(pairs[:GROUP_PAIRS]), plan.chunk_size)
        if len(pairs) > GROUP_PAIRS:  # each distinct structure is built on the host: bounded
            found[0] = found[0].replace("compiles ", "compiles at least ", 1).removesuffix(":") + (
                f", counted over the first {GROUP_PAIRS} of {len(pairs)} controller x point pairs "
                f"({GROUP_PAIRS * per_point} of {plan.n_episodes} episodes):"
            )
        lines += found
    else:
        lines.append("  compiles none: the CPU reference runs each episode on MuJoCo C + OSQP")
    lines.append(f"  output {out.path} ({out.origin}): {state}")
    return "\n".join(lines)
