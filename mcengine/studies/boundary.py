"""Boundary search: where a condition flips along one parameter, by batched k-section.

A ``boundary:`` config (:class:`mcengine.config.schema.BoundarySpec`) names a numeric
``parameter``, a ``bracket`` [lo, hi] and a ``condition`` on an episode's row
(``status != ok``, or a metric threshold such as ``rms_e_contact_um > 20``). Every
*target* -- one controller at one grid point (``grid``/``zip`` over other
parameters) -- gets its own bracket, and all targets advance together:

- **Round 0** evaluates both ends of every bracket. Where the condition has the same
  value at both ends, that target is closed (``found`` false, ``boundary`` NaN, the
  ``note`` says which value): k-section assumes a bracket with exactly **one flip**;
  an even number of flips inside it is not detected.
- **Each later round** evaluates ``k`` equally spaced interior points of every open
  bracket (width ``w`` -> ``w / (k + 1)``) and keeps the sub-bracket of the *first*
  change from the lower end (if the bracket holds several flips, the lowest one the
  points resolve is followed). A bracket closes when narrower than ``tol``
  (``converged``) or after ``max_rounds`` rounds. So a search takes
  ``ceil(log(width / tol) / log(k + 1))`` rounds (the smallest r with
  ``width / (k+1)^r < tol``) and each round is **one** call of the runner
  (``mcengine.rollout.run_episodes(specs, backend)``) with every open bracket's
  points x seeds in it: the JAX backend batches the whole round.
- **Seeds**: at a point, the condition holds if it holds for ``any`` seed (default;
  ``seeds_rule: all`` for every seed). Seeds are paired: every point uses the same
  seeds, so the noise realisation does not move with the parameter.
- **Metric conditions on failed episodes**: an episode whose status is not ok has NaN
  metrics; the condition is then ``on_fail`` (default true: a failed episode counts
  as satisfying e.g. ``rms_e_contact_um > 20``).

The search itself is pure (:func:`start`, :func:`points`, :func:`advance`,
:func:`holds`); :func:`run_boundary` is the driver: it validates every target's
Params at both ends *before* any compute, runs the rounds, and writes one Parquet row
per target (``boundary`` = midpoint of the final bracket, ``lo``, ``hi``, ``found``,
``converged``, ``rounds``, ``episodes``, ...) atomically. There is no resume: an
interrupted search writes nothing and is rerun from the start.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import pandas as pd

from mcengine.config.paths import with_param
from mcengine.config.plan import make_plan
from mcengine.config.schema import (
    BoundarySpec,
    Condition,
    ConfigError,
    Issue,
    StudyConfig,
    fmt_value,
    issues_from_validation_error,
)
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.studies import common

__all__ = [
    "BOUNDARY_FILE",
    "EPISODES_FILE",
    "Bracket",
    "BoundaryError",
    "advance",
    "episode_holds",
    "holds",
    "points",
    "run_boundary",
    "start",
    "summary_text",
    "boundary_dry_run",
]

BOUNDARY_FILE = "boundary.parquet"
EPISODES_FILE = "boundary_episodes.parquet"

Runner = Callable[[Sequence[EpisodeSpec], str], Sequence[Mapping[str, Any]]]

NEW, OPEN, CONVERGED, NO_FLIP, MAX_ROUNDS = "new", "open", "converged", "no_flip", "max_rounds"


class BoundaryError(RuntimeError):
    """A runtime failure of a boundary search (CLI exit 1; nothing is written)."""


# --------------------------------------------------------------------------- the search (pure)


@dataclass(frozen=True)
class Bracket:
    """One target's search state. ``c_lo``/``c_hi``: the condition at ``lo``/``hi``
    (None before round 0); ``rounds``: k-section rounds done (round 0 not counted)."""

    lo: float
    hi: float
    c_lo: bool | None = None
    c_hi: bool | None = None
    rounds: int = 0
    episodes: int = 0
    state: str = NEW

    @property
    def is_open(self) -> bool:
        return self.state in (NEW, OPEN)

    @property
    def found(self) -> bool:
        return self.state in (OPEN, CONVERGED, MAX_ROUNDS)


def start(n: int, bracket: tuple[float, float]) -> tuple[Bracket, ...]:
    """``n`` fresh brackets over ``bracket``."""
    lo, hi = (float(x) for x in bracket)
    return tuple(Bracket(lo, hi) for _ in range(n))


def points(b: Bracket, k: int) -> tuple[float, ...]:
    """The parameter values to evaluate next: both ends (round 0), ``k`` equally spaced
    interior points (open), or none (closed)."""
    if b.state == NEW:
        return (b.lo, b.hi)
    if b.state == OPEN:
        w = b.hi - b.lo
        return tuple(b.lo + w * i / (k + 1) for i in range(1, k + 1))
    return ()


def _close(b: Bracket, tol: float, max_rounds: int) -> Bracket:
    if b.hi - b.lo < tol:
        return replace(b, state=CONVERGED)
    if b.rounds >= max_rounds:
        return replace(b, state=MAX_ROUNDS)
    return replace(b, state=OPEN)


def advance(
    b: Bracket, xs: Sequence[float], cs: Sequence[bool], n_episodes: int, tol: float, max_rounds: int
) -> Bracket:
    """The bracket after evaluating ``points(b, k)`` = ``xs`` with condition values ``cs``."""
    if not b.is_open:
        raise ValueError("advance() of a closed bracket")
    if len(xs) != len(cs):
        raise ValueError(f"{len(xs)} points but {len(cs)} condition values")
    b = replace(b, episodes=b.episodes + n_episodes)
    if b.state == NEW:
        c_lo, c_hi = (bool(c) for c in cs)
        b = replace(b, c_lo=c_lo, c_hi=c_hi)
        return replace(b, state=NO_FLIP) if c_lo == c_hi else _close(b, tol, max_rounds)
    xx = (b.lo, *xs, b.hi)
    cc = (b.c_lo, *(bool(c) for c in cs), b.c_hi)
    i = next(j for j in range(1, len(cc)) if cc[j] != cc[0])  # exists: cc[-1] != cc[0]
    b = replace(b, lo=xx[i - 1], hi=xx[i], c_lo=cc[i - 1], c_hi=cc[i], rounds=b.rounds + 1)
    return _close(b, tol, max_rounds)


def episode_holds(cond: Condition, row: Mapping[str, Any], on_fail: bool = True) -> bool:
    """The condition for one episode's row."""
    status = row["status"]
    if cond.on_status:
        return (status == cond.rhs) if cond.op == "==" else (status != cond.rhs)
    if status != "ok":
        return on_fail
    v = float(row[cond.lhs])
    if math.isnan(v):
        raise BoundaryError(
            f"{cond.lhs} is NaN in an episode with status ok (a metric window the episode "
            "did not reach?); the condition cannot be evaluated"
        )
    ops = {">": v.__gt__, ">=": v.__ge__, "<": v.__lt__, "<=": v.__le__}
    return bool(ops[cond.op](float(cond.rhs)))


def holds(cond: Condition, rows: Sequence[Mapping[str, Any]], rule: str = "any", on_fail: bool = True) -> bool:
    """The condition at one point, over its seeds' rows: ``any`` or ``all`` of them."""
    values = [episode_holds(cond, r, on_fail) for r in rows]
    if not values:
        raise ValueError("no rows")
    return any(values) if rule == "any" else all(values)


# --------------------------------------------------------------------------- targets and specs


@dataclass(frozen=True)
class Target:
    """One independent search: a controller at a grid point."""

    controller: str
    point: Mapping[str, Any]
    params: Params


def targets(config: StudyConfig) -> list[Target]:
    """Every (controller, grid point), with both bracket ends validated as full Params
    (ConfigError naming the grid point otherwise), before anything runs."""
    from pydantic import ValidationError

    b = _spec(config)
    plan = make_plan(config)  # validates every grid point
    out: list[Target] = []
    issues: list[Issue] = []
    for point, params in zip(plan.points, plan.params):
        for i, x in enumerate(b.bracket):
            try:
                with_param(params, {b.parameter: x})
            except ValidationError as err:
                label = ", ".join(f"{k}={fmt_value(v)}" for k, v in point.items()) or "the base config"
                why = "; ".join(str(e) for e in issues_from_validation_error(err))
                issues.append(Issue(f"boundary.bracket[{i}]", f"{b.parameter}={x:g} is invalid at {label}: {why}"))
    if issues:
        raise ConfigError(issues[:10])
    for controller in config.controllers:
        for point, params in zip(plan.points, plan.params):
            out.append(Target(controller, point, params))
    return out


def _spec(config: StudyConfig) -> BoundarySpec:
    return common.section(
        config, "boundary", "parameter, bracket, condition, ...", "; for a plain sweep use `mcengine sweep`"
    )


# --------------------------------------------------------------------------- driver


def default_out_dir(config: StudyConfig, out: str | Path | None = None) -> Path:
    """``out`` argument > ``out:`` config key > ``results/<study>/`` (an empty one is refused)."""
    return out_target(config, out).path


def out_target(config: StudyConfig, out: str | Path | None = None):
    """The output directory and how it was named (:func:`mcengine.studies.common.out_target`)."""
    return common.out_target(config, out)


def _check_runner(config: StudyConfig, runner: Runner | None) -> None:
    if config.backend == "ray" and runner is None:
        raise ConfigError(
            [
                Issue(
                    "backend",
                    "backend 'ray' is not implemented for `mcengine boundary` yet; "
                    "use backend=jax (batched) or backend=cpu",
                )
            ]
        )


_default_runner = common.default_runner
_note = common.note


def _note_text(b: Bracket, cond: Condition) -> str:
    if b.state == NO_FLIP:
        return f"no flip in the bracket: the condition is {str(b.c_lo).lower()} at both ends"
    if b.state == MAX_ROUNDS:
        return "max_rounds reached before tol"
    return ""


def search(
    config: StudyConfig,
    runner: Runner | None = None,
    quiet: bool = True,
    pad: bool | None = None,
) -> tuple[list[Target], tuple[Bracket, ...], list[dict[str, Any]]]:
    """Run the rounds: (targets, final brackets, one log row per evaluated episode).

    ``pad`` (default: on for backend jax) pads each round's batch to the largest one
    (targets x max(2, k) x seeds) with repeats of its last episode, whose rows are
    dropped: one compile for the whole search, at the price of computing the repeats.
    The ``episodes`` counts are real evaluations only."""
    b = _spec(config)
    cond = b.parsed
    tgts = targets(config)
    _check_runner(config, runner)
    run = runner or partial(_default_runner, devices=config.devices)
    seeds = list(config.seeds.values)
    state = start(len(tgts), b.bracket)
    # jax compiles one rollout per batch size: pad every round to one size (repeats of its
    # last episode, discarded) so that the whole search compiles once.
    pad_to = len(tgts) * max(2, b.k) * len(seeds) if (pad if pad is not None else config.backend == "jax") else 0
    log: list[dict[str, Any]] = []
    rnd = 0
    while any(s.is_open for s in state):
        asked = [(t, points(s, b.k)) for t, s in enumerate(state)]
        specs: list[EpisodeSpec] = []
        where: list[tuple[int, int]] = []  # (target, point index) per spec
        for t, xs in asked:
            tg = tgts[t]
            for j, x in enumerate(xs):
                params = with_param(tg.params, {b.parameter: x})
                point = {**tg.point, b.parameter: x}
                for seed in seeds:
                    specs.append(EpisodeSpec(len(specs), tg.controller, seed, params, point))
                    where.append((t, j))
        n_open = sum(1 for _, xs in asked if xs)
        n_real = len(specs)
        if pad_to:
            specs += [replace(specs[-1], episode_id=n_real + i) for i in range(max(0, pad_to - n_real))]
        t0 = time.perf_counter()
        try:
            rows = list(run(specs, config.backend))[:n_real]
        except (KeyboardInterrupt, BoundaryError):
            raise
        except Exception as err:
            raise BoundaryError(f"round {rnd} ({len(specs)} episodes) failed: {type(err).__name__}: {err}") from err
        specs = specs[:n_real]
        if len(rows) != len(specs):
            raise BoundaryError(f"round {rnd}: the runner returned {len(rows)} rows for {len(specs)} episodes")
        padded = f", padded to {pad_to}" if pad_to and pad_to > n_real else ""
        _note(
            f"round {rnd}: {n_real} episodes ({n_open} open brackets x "
            f"{'2 ends' if rnd == 0 else f'{b.k} points'} x {len(seeds)} seeds{padded}) in "
            f"{time.perf_counter() - t0:.1f} s",
            quiet,
        )
        per: dict[tuple[int, int], list[Mapping[str, Any]]] = {}
        for (t, j), spec, row in zip(where, specs, rows):
            per.setdefault((t, j), []).append(row)
            log.append(
                {
                    "target": t,
                    "round": rnd,
                    "controller": spec.controller,
                    **tgts[t].point,
                    b.parameter: spec.point[b.parameter],
                    "seed": spec.seed,
                    **dict(row),
                    "holds": episode_holds(cond, row, b.on_fail),
                }
            )
        new = []
        for t, xs in asked:
            s = state[t]
            if xs:
                cs = [holds(cond, per[(t, j)], b.seeds_rule, b.on_fail) for j in range(len(xs))]
                s = advance(s, xs, cs, len(xs) * len(seeds), b.tol, b.max_rounds)
            new.append(s)
        state = tuple(new)
        rnd += 1
    return tgts, state, log


def flips_seen(xs: Sequence[float], cs: Sequence[bool]) -> tuple[int, float, float]:
    """Changes of the condition along the evaluated points sorted by x: (count, lower point
    of the lowest change, upper point of the highest change); (0, nan, nan) if none.
    More than one change means the one-flip assumption does not hold in the bracket."""
    pts = sorted(dict(zip(xs, cs)).items())
    at = [i for i in range(1, len(pts)) if pts[i][1] != pts[i - 1][1]]
    if not at:
        return 0, math.nan, math.nan
    return len(at), pts[at[0] - 1][0], pts[at[-1]][0]


def result_frame(
    config: StudyConfig, tgts: Sequence[Target], state: Sequence[Bracket], log: Sequence[Mapping[str, Any]] = ()
) -> pd.DataFrame:
    """One row per target: grid axes, controller, boundary, final bracket, counts, condition,
    and the flips seen among all evaluated points (``flips_seen``, ``span_lo``, ``span_hi``)."""
    b = _spec(config)
    cond = b.parsed
    seen: dict[int, dict[float, list[bool]]] = {}
    for r in log:
        seen.setdefault(r["target"], {}).setdefault(r[b.parameter], []).append(r["holds"])
    agg = any if b.seeds_rule == "any" else all
    rows = []
    for t, (tg, s) in enumerate(zip(tgts, state)):
        pts = seen.get(t, {})
        n_flips, span_lo, span_hi = flips_seen(list(pts), [agg(v) for v in pts.values()])
        note = _note_text(s, cond)
        if n_flips > 1:
            note = "; ".join(
                x
                for x in (
                    note,
                    f"{n_flips} flips seen in [{span_lo:.6g}, {span_hi:.6g}]: not one flip, the boundary is that band",
                )
                if x
            )
        rows.append(
            {
                "study": config.study,
                "controller": tg.controller,
                **dict(tg.point),
                "parameter": b.parameter,
                "boundary": (s.lo + s.hi) / 2 if s.found else math.nan,
                "lo": s.lo,
                "hi": s.hi,
                "found": s.found,
                "converged": s.state == CONVERGED,
                "holds_lo": s.c_lo,
                "holds_hi": s.c_hi,
                "rounds": s.rounds,
                "episodes": s.episodes,
                "condition": str(cond),
                "seeds_rule": b.seeds_rule,
                "seeds": config.seeds.count,
                "tol": b.tol,
                "k": b.k,
                "backend": config.backend,
                "flips_seen": n_flips,
                "span_lo": span_lo,
                "span_hi": span_hi,
                "note": note,
            }
        )
    return pd.DataFrame(rows)


def provenance_attrs(config: StudyConfig, wall_s: float) -> dict[str, Any]:
    """What the Parquet files carry in their metadata (``pd.read_parquet(f).attrs``):
    the resolved config with its ``boundary`` section, versions, commit, device."""
    from mcengine.results import provenance

    cfg = json.loads(provenance.config_json(config))  # inf stays inf (controller.f_max_mN)
    cfg["boundary"] = _spec(config).model_dump(mode="python")
    from mcengine.results import outdir

    return {
        "mcengine.config": cfg,
        "mcengine.config_hash": provenance.config_hash(config),
        outdir.RESULT_HASH_KEY: outdir.result_hash(config, "boundary"),
        "mcengine.provenance": {
            **provenance.collect(config.backend, config),
            "finished_at": provenance.now(),
            "wall_s": wall_s,
        },
    }


def summary_text(df: pd.DataFrame, config: StudyConfig) -> str:
    b = _spec(config)
    cols = [
        "controller",
        *config.axes,
        "boundary",
        "lo",
        "hi",
        "found",
        "rounds",
        "episodes",
        "flips_seen",
        "span_lo",
        "span_hi",
        "note",
    ]
    head = (
        f"study {config.study}: boundary of `{b.condition}` along {b.parameter} in "
        f"[{b.bracket[0]:g}, {b.bracket[1]:g}], tol {b.tol:g}, k {b.k}, seeds {config.seeds.count} "
        f"({b.seeds_rule}), backend {config.backend}"
    )
    return common.table_text(df, cols, head, six_digits=("boundary", "lo", "hi", "span_lo", "span_hi"))


def boundary_dry_run(config: StudyConfig, out_dir: str | Path | None = None, force: bool = False) -> str:
    """``mcengine boundary --dry-run``: every check of :func:`run_boundary` (config, targets
    at both bracket ends, devices, the output directory and its files' owner), nothing
    created, compiled or run; the plan as text: targets, rounds and episodes, and on the
    batched path the compiles at the bracket ends and a device-memory estimate of one round
    (:func:`mcengine.studies.preflight.groups_text`)."""
    from mcengine.studies import preflight

    b = _spec(config)
    tgts = targets(config)
    _check_runner(config, None)
    target = out_target(config, out_dir)
    preflight.preflight(config, target, dry_run=True)
    _check_owners(config, target.path, force)
    seeds = config.seeds.count
    width = b.bracket[1] - b.bracket[0]
    rounds = _rounds_to_tol(width, b.tol, b.k, b.max_rounds)
    per_round = len(tgts) * b.k * seeds
    first = len(tgts) * 2 * seeds
    lines = [
        f"study {config.study}: boundary of `{b.condition}` along {b.parameter} in "
        f"[{b.bracket[0]:g}, {b.bracket[1]:g}] (dry run: nothing computed or written)",
        f"  controllers {len(config.controllers)} ({', '.join(config.controllers)}) x grid points "
        f"{len(tgts) // max(1, len(config.controllers))} = {len(tgts)} targets; seeds {seeds} ({b.seeds_rule})",
        f"  round 0: {first} episodes; then at most {rounds} rounds of {per_round} episodes "
        f"(k {b.k}, tol {b.tol:g}, max_rounds {b.max_rounds}): at most {first + rounds * per_round} episodes",
        f"  backend {config.backend}, dtype {config.dtype}",
    ]
    if config.backend == "jax":
        ends = [(with_param(t.params, {b.parameter: x}), t.controller, seeds) for t in tgts for x in b.bracket]
        groups = preflight.structure_groups(ends)
        found = preflight.groups_text(groups, len(tgts) * max(2, b.k) * seeds, per_group=False)  # a padded round
        lines += [found[0].removesuffix(":") + " at the bracket ends:", *found[1:]]
    else:
        lines.append("  compiles none: the CPU reference runs each episode on MuJoCo C + OSQP")
    lines.append(f"  output {target.path} ({target.origin}): {BOUNDARY_FILE}, {EPISODES_FILE}")
    return "\n".join(lines)


dry_run_text = boundary_dry_run  # the name the command line calls


def _rounds_to_tol(width: float, tol: float, k: int, max_rounds: int) -> int:
    """The smallest r with width / (k+1)^r < tol, capped at max_rounds."""
    r = 0
    while width / (k + 1) ** r >= tol and r < max_rounds:
        r += 1
    return r


def _check_owners(config: StudyConfig, out: Path, force: bool) -> None:
    """Another config's boundary files in ``out`` are kept unless ``force`` (the same config overwrites)."""
    from mcengine.results import outdir

    h = outdir.result_hash(config, "boundary")
    for name in (BOUNDARY_FILE, EPISODES_FILE):
        outdir.check_owner(out / name, h, force)


def run_boundary(
    config: StudyConfig,
    out_dir: str | Path | None = None,
    runner: Runner | None = None,
    quiet: bool = False,
    print_summary: bool = True,
    pad: bool | None = None,
    force: bool = False,
) -> pd.DataFrame:
    """Search, then write ``<out>/boundary.parquet`` (one row per target) and
    ``<out>/boundary_episodes.parquet`` (every evaluated episode, with its round);
    return the boundary frame.

    Before any compute: ConfigError on bad input (config, targets, ``devices``);
    ResultsDirError on an output that cannot be written (created and probe-written
    now) or that holds another config's boundary files (unless ``force``). A failed
    search removes the directories it created."""
    from mcengine.results import outdir
    from mcengine.results.store import write_table
    from mcengine.studies import preflight

    _spec(config)
    targets(config)
    _check_runner(config, runner)
    target = out_target(config, out_dir)
    preflight.check_runtime(config)
    outdir.check(target)
    _check_owners(config, target.path, force)
    with preflight.writing(config, target) as o:
        out = o.path
        t0 = time.perf_counter()
        tgts, state, log = search(config, runner, quiet, pad)
        wall = time.perf_counter() - t0
        df = result_frame(config, tgts, state, log)
        df["wall_s"] = wall
        df.attrs = provenance_attrs(config, wall)
        eps = pd.DataFrame(log)
        eps.attrs = df.attrs
        write_table(eps, out / EPISODES_FILE)
        write_table(df, out / BOUNDARY_FILE)
    if print_summary:
        print(summary_text(df, config), flush=True)
        _note(f"{int(df['episodes'].sum())} episodes in {wall:.1f} s; wrote {out / BOUNDARY_FILE}", quiet)
    return df
