"""Time to result of the shipped user commands, end to end, on whatever device JAX finds.

Each config runs as its own process, exactly as ``mcengine sweep CONFIG --out DIR --quiet
--force`` (the command's own entry point, with the persistent compilation cache that it
turns on: ``$MCENGINE_COMPILE_CACHE``, else the default directory), and reports, in seconds:

- ``wall_s``: the process from start to exit, as a user waits for it;
- ``import_s``: interpreter start, JAX's import and its backend's start (the study's own
  modules, MJX and pandas among them, are imported by the command, as for a user, and count
  in ``setup_s``: a command starts loading its stored programs before them);
- ``compile_s``: the rollout programs' tracing, lowering and XLA compile (or persistent-cache
  load), with the number of programs (``compiles``), or the wait for their loads as stored
  executables (``programs_loaded``; ``load_wait_s``; ``load_s``, the loads' own time, part of
  it beside the set-up: :mod:`mcengine.rollout.executables`);
- ``setup_s``: config, the study's imports, plan, checks, each group's models, initial
  states and solver factors (their small programs' compiles or loads included: counted in
  ``entries``, with any load that failed), the summary;
- ``run_s``: the rollouts on the device, from dispatch to the rows;
- ``write_s``: the Parquet parts and the manifest;
- ``wall_s`` less ``total_s``: the interpreter's start before the script's first line and
  the process's end (:func:`mcengine.cli.leave`, as the command's);

and JAX's own compile-pipeline events summed by name (``jax.monitoring``).

    python benchmarks/e2e_profile.py --out /tmp/e2e.json                      # ablation.yaml, noise.yaml
    python benchmarks/e2e_profile.py configs/table3.yaml --out /tmp/t3.json --set seeds.count=2

Run it twice with the same ``MCENGINE_COMPILE_CACHE`` (an empty directory, then the one the
first run filled) for the cold and the warm figures. The results go to a temporary
directory (``--results`` to keep them), deleted before each command.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import collections  # noqa: E402
import importlib.abc  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CONFIGS = ("configs/ablation.yaml", "configs/noise.yaml")


class _AfterImport(importlib.abc.MetaPathFinder):
    """Calls ``then(module)`` once the module ``name`` is first imported (and not before)."""

    def __init__(self, name: str, then) -> None:
        self.name, self.then = name, then

    def find_spec(self, name, path, target=None):
        if name != self.name:
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module

        def exec_module(module) -> None:
            run(module)
            self.then(module)

        spec.loader.exec_module = exec_module
        return spec


def after_import(name: str, then) -> None:
    if name in sys.modules:
        then(sys.modules[name])
    else:
        sys.meta_path.insert(0, _AfterImport(name, then))


def child(config: str, out: str, overrides: list[str], json_out: str) -> None:
    """One ``mcengine sweep`` in this process, instrumented."""
    from mcengine.rollout import compile_cache

    compile_cache.enable()
    import jax

    events: dict[str, float] = collections.defaultdict(float)
    counts: dict[str, int] = collections.defaultdict(int)

    def listen(event: str, seconds: float, **_) -> None:
        events[event] += seconds
        counts[event] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    devices = jax.devices()  # starts the backend: counted with the imports
    from mcengine import cli

    t_import = time.perf_counter() - T0
    writes = [0.0]

    def time_writes(store) -> None:
        write_chunk = store.SweepStore.write_chunk

        def timed_write(self, *a, **kw):
            t = time.perf_counter()
            try:
                return write_chunk(self, *a, **kw)
            finally:
                writes[0] += time.perf_counter() - t

        store.SweepStore.write_chunk = timed_write

    # The study's modules (MJX, pandas, the store) are imported by the command itself, as for
    # a user: its stored programs start loading before those imports (executables.preload).
    after_import("mcengine.results.store", time_writes)
    shutil.rmtree(out, ignore_errors=True)
    sys.argv = ["mcengine", "sweep", config, *overrides, "--out", out, "--quiet", "--force"]
    t = time.perf_counter()
    code = 0
    try:
        cli.app(prog_name="mcengine")  # main() without its leave(): the report is written first
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    t_command = time.perf_counter() - t
    from mcengine.rollout import batched, executables

    s = batched.stats
    compile_s = s.lower_s + s.compile_s + s.load_wait_s
    result = {
        "config": config,
        "overrides": overrides,
        "exit_code": code,
        "device": f"{devices[0].platform}:{devices[0].device_kind}",
        "n_devices": len(devices),
        "jax": jax.__version__,
        "compile_cache": compile_cache.active(),
        "total_s": time.perf_counter() - T0,
        "import_s": t_import,
        "command_s": t_command,
        "compile_s": compile_s,
        "compiles": s.compiles,
        "programs_reused": s.reused,
        "programs_loaded": s.loaded,
        "load_s": s.load_s,
        "load_wait_s": s.load_wait_s,
        "lower_s": s.lower_s,
        "xla_compile_s": s.compile_s,
        "prepare_s": s.prepare_s,
        "entries": dict(executables.counts),  # set-up programs loaded, compiled, stored; failed loads
        "setup_s": t_command - compile_s - s.run_s - writes[0],
        "run_s": s.run_s,
        "write_s": writes[0],
        "jax_events_s": dict(events),
        "jax_event_counts": dict(counts),
    }
    Path(json_out).write_text(json.dumps(result))
    cli.leave(0)  # and the process ends as the command's does


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=list(DEFAULT_CONFIGS), help="study configs (default: %(default)s)")
    ap.add_argument("--out", help="the JSON report (required)")
    ap.add_argument("--results", help="keep each sweep's dataset under this directory (default: a temporary one)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a config override, for every config"
    )
    ap.add_argument("--child", nargs=3, metavar=("CONFIG", "OUT", "JSON"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child[0], a.child[1], a.set, a.child[2])
        return 0
    if not a.out:
        ap.error("the following arguments are required: --out")

    base = Path(a.results) if a.results else Path(tempfile.mkdtemp(prefix="mcengine-e2e-"))
    report = []
    for config in a.configs:
        out = base / Path(config).stem
        fd, tmp = tempfile.mkstemp(suffix=".json")
        os.close(fd)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", config, str(out), tmp]
        cmd += [f"--set={kv}" for kv in a.set]
        t = time.perf_counter()
        proc = subprocess.run(cmd, cwd=REPO)
        wall = time.perf_counter() - t
        row = json.loads(Path(tmp).read_text()) if Path(tmp).stat().st_size else {"config": config}
        os.unlink(tmp)
        row.update(wall_s=wall, returncode=proc.returncode)
        report.append(row)
        if not a.results:
            shutil.rmtree(out, ignore_errors=True)
        keys = ("wall_s", "import_s", "compile_s", "setup_s", "run_s", "write_s")
        print(
            f"{config}: "
            + ", ".join(f"{k[:-2]} {row[k]:.2f} s" for k in keys if k in row)
            + f" ({row.get('compiles', '?')} compiles, {row.get('programs_loaded', 0)} loaded; "
            + f"{row.get('device', '?')}; cache {row.get('compile_cache')})",
            flush=True,
        )
    if not a.results:
        shutil.rmtree(base, ignore_errors=True)
    text = json.dumps(report, indent=1)
    print(text)
    Path(a.out).write_text(text)
    return 0 if all(r.get("returncode") == 0 and r.get("exit_code", 1) == 0 for r in report) else 1


if __name__ == "__main__":
    sys.exit(main())
