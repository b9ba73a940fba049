"""The checks every front-end runs before any compute: the config's runtime keys and the output.

``sweep``, ``boundary``, ``gradient``, ``run`` and ``reproduce`` all call
:func:`check_runtime` (what a loaded, validated config can still get wrong only
against this machine, e.g. ``devices: 4`` on a one-GPU host), so a value one command
refuses is refused by every command; :func:`preflight` adds the output-directory
policy of :mod:`mcengine.results.outdir`. Both raise before anything is computed or
written (CLI exit 2).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from mcengine.config.schema import ConfigError, Issue, StudyConfig
from mcengine.results import outdir
from mcengine.results.outdir import OutDir

__all__ = ["check_runtime", "preflight", "writing"]


def check_runtime(config: StudyConfig) -> None:
    """ConfigError naming the key for what the schema cannot see: ``devices`` (backend jax)
    against this machine's local devices. Imports JAX only when devices are chosen."""
    if config.backend == "jax" and config.devices != "all":
        from mcengine.rollout.devices import local_devices

        try:
            local_devices(config.devices)
        except ValueError as e:
            raise ConfigError([Issue("devices", str(e))]) from None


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
    and each of its points, ``devices``, the output directory, and what a dataset already
    there holds: a different config is refused unless ``force``, as the sweep would), with
    nothing created, locked beyond the read or written; the plan as text.

    No JAX compile: how many compiled rollouts the plan needs is not computed here."""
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


def plan_text(plan, out: OutDir, state: str = "new") -> str:
    """What a sweep of ``plan`` would run, in a few lines."""
    cfg = plan.config
    design = cfg.design
    if design is not None:
        points = f"{len(plan.points)} design rows ({design.method}, n {design.n}, noise {design.noise})"
    else:
        axes = ", ".join(f"{a} ({len(v)})" for a, v in [*cfg.grid.items(), *cfg.zip.items()]) or "no axes"
        points = f"{len(plan.points)} grid points ({axes})"
    devices = f", devices {cfg.devices}" if cfg.backend == "jax" else ""
    return "\n".join(
        [
            f"study {cfg.study} (dry run: nothing computed or written)",
            f"  controllers {len(cfg.controllers)}: {', '.join(cfg.controllers)}",
            f"  {points}",
            f"  seeds {cfg.seeds.count} from {cfg.seeds.start}",
            f"  episodes {plan.n_episodes} in {plan.n_chunks} chunks of {plan.chunk_size}",
            f"  backend {cfg.backend}{devices}, dtype {cfg.dtype}",
            f"  output {out.path} ({out.origin}): {state}",
        ]
    )
