"""Kernels per control step and device-busy share of the batched rollout (issue 14, 1b).

Runs one structure group of a bench workload (``mcengine.bench.throughput``; ``--group``, the first by
default), compiled once, then once more under ``jax.profiler.trace`` and counts the device
events of that run from
the Perfetto trace JSON: events on each device stream thread (kernels and copies),
their summed duration, and both per control step. On a GPU the stream threads hold
one event per kernel launch; on the CPU the trace has host threads only, so the count
is of XLA:CPU thunks and is printed for reference.

Each event's time is also summed by where its HLO op came from (the compiled module's
stack-frame metadata: source file and line), into parts: plant, observers, qp, metrics,
controller, rollout. Caveats: a fusion counts for the line of its root op only; on the CPU
the tracer's cost per thunk inflates tiny thunks (the per-tick RNG came out at 18 % of a
1-DOF trace, against 1-2 % timed on its own); on the GPU, kernels inside CUDA graphs are
matched by name (``fusion_3`` for ``fusion.3``): on one H200 that left 8-12 % of the 1-DOF
kernel time unattributed and 24 % of the 3-DOF ``coupled_hard`` group's (the version before
the mapping left 45-60 %).

    python benchmarks/gpu_profile.py --workload ablation --sizes 120,1000 --duration-s 0.2 \
        --json-out results/bench/profile.json
    python benchmarks/gpu_profile.py --workload noise --sizes 15000 --group 1   # coupled_hard

``--forward-mode PATHS`` profiles the forward-mode derivative program instead (what a
gradient step of ``mcengine optimize`` / ``mcengine gradient`` runs,
:func:`mcengine.studies.derivatives.diff_fns`): the jvp of ``rms_e_contact_um`` along
each comma-separated config path's secant direction, every direction in one pass; it also
times the group's plain rollout in the same process and prints the ratio.

    python benchmarks/gpu_profile.py --sizes 1000 --duration-s 0.2 \
        --forward-mode controller.kf_q_um,controller.kf_r_um,controller.kf_p0_um
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time

import jax

from mcengine.bench import throughput as bench
from mcengine.rollout import batched, tick


def _events(log_dir: str) -> list:
    (path,) = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    data = json.load(gzip.open(path))
    return data["traceEvents"] if isinstance(data, dict) else data


def _names(events: list) -> tuple[dict, dict]:
    """The trace's process names by pid and thread names by (pid, tid)."""
    proc, thread = {}, {}
    for e in events:
        if e.get("ph") == "M" and e["name"] == "process_name":
            proc[e["pid"]] = e["args"].get("name", "")
        if e.get("ph") == "M" and e["name"] == "thread_name":
            thread[(e["pid"], e["tid"])] = e["args"].get("name", "")
    return proc, thread


def _trace_counts(events: list) -> dict:
    proc, thread = _names(events)
    count, busy = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            key = (proc.get(e["pid"], "?"), thread.get((e["pid"], e.get("tid")), "?"))
            count[key] += 1
            busy[key] += float(e.get("dur", 0.0))
    return {f"{p} | {t}": {"events": count[(p, t)], "busy_us": busy[(p, t)]} for p, t in count}


_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")
_PARTS = (
    ("plant", ("mujoco/mjx", "mcengine/plant", "mcengine/scenario")),
    ("observers", ("control/observers", "control/exosystem")),
    ("qp", ("mcengine/qp", "control/mpc")),
    ("metrics", ("mcengine/metrics",)),
    ("controller", ("mcengine/control",)),
    ("rollout", ("mcengine/rollout",)),
)


def _hlo_sources(hlo_text: str) -> dict:
    """HLO instruction name -> (source file, line), from the metadata's stack frame and the
    FileNames / FileLocations / StackFrames tables printed after the module."""
    tables, section = {"FileNames": {}, "FileLocations": {}, "StackFrames": {}}, None
    frame_of = {}
    for line in hlo_text.splitlines():
        if line.strip() in tables:
            section = line.strip()
            continue
        if section:
            m = re.match(r"^(\d+) (.*)$", line)
            if m:
                tables[section][int(m.group(1))] = m.group(2)
            elif line.strip():
                section = None
            continue
        m = _INSTR.match(line)
        if m:
            f = re.search(r"stack_frame_id=(\d+)", m.group(2))
            if f:
                frame_of[m.group(1)] = int(f.group(1))
    files = {k: v.strip('"') for k, v in tables["FileNames"].items()}

    def where(frame: int) -> tuple:
        loc = re.search(r"file_location_id=(\d+)", tables["StackFrames"].get(frame, ""))
        text = tables["FileLocations"].get(int(loc.group(1)), "") if loc else ""
        fid, ln = re.search(r"file_name_id=(\d+)", text), re.search(r"line=(\d+)", text)
        return (files.get(int(fid.group(1)), "") if fid else "", int(ln.group(1)) if ln else 0)

    return {name: where(frame) for name, frame in frame_of.items()}


def hlo_loops(hlo_text: str) -> dict:
    """The compiled module's ``while`` loops: all of them and those XLA knows the trip count
    of (a ``lax.scan`` / ``fori_loop``: on a GPU these run without reading their test back);
    each of the others copies its test to the host once per trip (issue 39)."""
    loops = [ln for ln in hlo_text.splitlines() if " while(" in ln and "=" in ln]
    known = sum("known_trip_count" in ln for ln in loops)
    return {
        "while_loops": len(loops),
        "while_loops_known_trip": known,
        "while_loops_data_dependent": len(loops) - known,
    }


def _host_copies(events: list) -> int:
    """Device-to-host copies in the trace (a data-dependent loop's test is one per trip)."""
    names = ("dtoh", "d2h", "devicetohost", "device to host")
    return sum(
        1
        for e in events
        if e.get("ph") == "X" and any(k in str(e.get("name", "")).lower().replace("_", "") for k in names)
    )


def _part(source_file: str) -> str:
    for name, keys in _PARTS:
        if any(k in source_file for k in keys):
            return name
    return "other" if source_file else "unattributed"


def _attribute(events: list, sources: dict, device_only: bool) -> dict:
    """Busy time of the device (or, on the CPU, thunk) events by source part and line."""
    proc, _ = _names(events)
    by_part, by_line, by_kernel, sample = (collections.Counter(), collections.Counter(), collections.Counter(), [])
    n_part = collections.Counter()
    for e in events:
        if e.get("ph") != "X" or (device_only and "/device:" not in proc.get(e["pid"], "")):
            continue
        args = e.get("args", {}) or {}
        if len(sample) < 3:
            sample.append({"name": e.get("name"), "args": {k: str(v)[:200] for k, v in args.items()}})
        name = str(e.get("name", ""))
        # a kernel of a CUDA graph (command buffer) carries its fusion's name with "_N" for ".N"
        keys = [args.get("hlo_op"), name, re.sub(r"_(\d+)$", r".\1", name), re.sub(r"_(\d+)(_impl)?$", r".\1", name)]
        src = next((sources[k] for k in keys if isinstance(k, str) and k in sources), None)
        if src is None and not device_only:
            continue  # host events that are not thunks
        dur = float(e.get("dur", 0.0))
        f, n = src if src else ("", 0)
        by_part[_part(f)] += dur
        n_part[_part(f)] += 1
        by_line[f"{re.sub(r'^.*?/(?=(mcengine|mujoco)/)', '', f)}:{n}"] += dur
        by_kernel[name] += dur
    return {
        "busy_us_by_part": dict(by_part.most_common()),
        "events_by_part": dict(n_part.most_common()),
        "busy_us_by_line": dict(by_line.most_common(25)),
        "busy_us_by_kernel": dict(by_kernel.most_common(25)),
        "sample_events": sample,
    }


def profile(
    workload: str,
    size: int,
    duration_s: float,
    dtype: str,
    shortcut: bool,
    admm_buffer: float | None = None,
    group_index: int = 0,
    forward_paths: tuple[str, ...] = (),
) -> dict:
    points = bench.workload_params(workload, duration_s, None, dtype, shortcut, admm_buffer=admm_buffer)
    specs = bench._specs(workload, size, points)
    group = [specs[i] for i in list(batched.groups(specs).values())[group_index]]
    prep = batched.prepare_group(group, group[0].params)
    compiled = prep.fn.lower(*prep.args).compile()
    args = prep.args
    extra = {}
    if forward_paths:
        extra["rollout_s"] = _timed(compiled, args)
        compiled, args = _forward_program(prep, group, forward_paths)
        extra["forward_s"] = _timed(compiled, args)
        extra["forward_over_rollout"] = extra["forward_s"] / extra["rollout_s"]
        extra["forward_paths"] = list(forward_paths)
    hlo_text = compiled.as_text()
    sources = _hlo_sources(hlo_text)
    jax.block_until_ready(compiled(*args))  # warm
    steps = tick.n_steps(points[0])
    with tempfile.TemporaryDirectory() as log_dir:
        t0 = time.perf_counter()
        with jax.profiler.trace(log_dir, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*args))
        wall = time.perf_counter() - t0
        events = _events(log_dir)
    lines = _trace_counts(events)
    parts = _attribute(events, sources, jax.default_backend() == "gpu")
    device = {k: v for k, v in lines.items() if "/device:" in k and "Stream" in k}
    kernels = sum(v["events"] for v in device.values())
    busy = sum(v["busy_us"] for v in device.values())
    return {
        "workload": workload,
        "episodes": len(group),
        "control_steps": steps,
        "dtype": dtype,
        "qp_shortcut": shortcut,
        "wall_s_traced": wall,
        "ms_per_control_step": wall / steps * 1e3,
        "device_kernels_per_step": kernels / steps,
        "device_busy_us_per_step": busy / steps,
        "device_busy_share": busy * 1e-6 / wall if wall else float("nan"),
        **hlo_loops(hlo_text),
        "host_copies_per_step": _host_copies(events) / steps,
        "lines": lines,
        **extra,
        **parts,
    }


def _timed(compiled, args) -> float:
    """Seconds of a second call of ``compiled`` (the first warms it)."""
    jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    return time.perf_counter() - t0


def _forward_program(prep, group, paths: tuple[str, ...]):
    """The compiled forward-mode derivative of the group's ``rms_e_contact_um`` along each
    path's secant direction (as :func:`mcengine.studies.derivatives.batch_jacobian` builds
    them), and its arguments."""
    from mcengine.studies import derivatives

    flt0, ints0, layout = derivatives.split(prep.args)
    p0 = group[0].params
    _, forward, _ = derivatives.diff_fns(prep.fn.fn, (("rms_e_contact_um",), p0.plant.dof, p0.task.hover_only), layout)
    with jax.enable_x64(True):
        tangents = [derivatives.tangent(group, path, 1e-3, prep) for path in paths]
        args = (flt0, ints0, derivatives.directions(tangents))
        return forward.lower(*args).compile(), args


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="ablation", choices=sorted(bench.WORKLOADS))
    ap.add_argument("--sizes", default="120")
    ap.add_argument("--duration-s", type=float, default=0.2)
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--no-shortcut", action="store_true")
    ap.add_argument("--admm-buffer", type=float, default=None)
    ap.add_argument(
        "--group", type=int, default=0, help="which structure group of the workload to profile (0: the first)"
    )
    ap.add_argument(
        "--forward-mode",
        default="",
        metavar="PATHS",
        help="profile the forward-mode derivative along these comma-separated config paths (float64)",
    )
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    if jax.default_backend() == "gpu":
        jax.config.update("jax_default_matmul_precision", "highest")
    out = {"device": bench.device_info(), "results": []}
    for n in (int(s) for s in a.sizes.split(",") if s):
        paths = tuple(p for p in a.forward_mode.split(",") if p)
        r = profile(a.workload, n, a.duration_s, a.dtype, not a.no_shortcut, a.admm_buffer, a.group, paths)
        out["results"].append(r)
        if paths:
            print(
                f"forward mode along {len(paths)} directions: {r['forward_s']:.3f} s against the rollout's "
                f"{r['rollout_s']:.3f} s ({r['forward_over_rollout']:.2f}x)",
                flush=True,
            )
        print(
            f"{a.workload} B={r['episodes']} {a.dtype} shortcut={r['qp_shortcut']}: "
            f"{r['ms_per_control_step']:.3f} ms/step traced, {r['device_kernels_per_step']:.1f} device "
            f"events/step, device busy {r['device_busy_us_per_step']:.1f} us/step "
            f"({100 * r['device_busy_share']:.0f} % of wall); while loops {r['while_loops']} "
            f"({r['while_loops_data_dependent']} data-dependent), {r['host_copies_per_step']:.1f} "
            "device-to-host copies/step",
            flush=True,
        )
        top = sorted(r["lines"].items(), key=lambda kv: -kv[1]["events"])[:6]
        for k, v in top:
            print(f"    {v['events']:8d} events {v['busy_us'] / 1e3:9.1f} ms  {k}")
        total = sum(r["busy_us_by_part"].values()) or 1.0
        print("    busy by part: " + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in r["busy_us_by_part"].items()))
        steps = r["control_steps"]
        print("    events a step by part: " + ", ".join(f"{k} {v / steps:.0f}" for k, v in r["events_by_part"].items()))
        for k, v in list(r["busy_us_by_line"].items())[:10]:
            print(f"    {100 * v / total:5.1f} %  {k}")
    if a.json_out:
        os.makedirs(os.path.dirname(a.json_out) or ".", exist_ok=True)
        with open(a.json_out, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
