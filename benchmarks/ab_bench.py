"""Run times of two versions of mcengine in one process, interleaved (performance A/B).

This VM's speed drifts by ±25 % between processes, so two `mcengine bench` runs of two
commits cannot resolve a 20 % change. This script puts a git revision's `mcengine/`
beside the working tree's as the package `mcengine_base`, prepares the same workload's
structure groups with both, then times the compiled calls in turn (A, B, A, B, ...)
and prints each group's best and median run time per version.

    python benchmarks/ab_bench.py --base HEAD~1 --workload ablation,lab_pd --duration-s 8 --reps 3
    python benchmarks/ab_bench.py --base HEAD~1 --workload ablation --solver unconstrained
    python benchmarks/ab_bench.py --base HEAD~1 --workload noise,lab_pd3 --episodes 150 --duration-s 2

Run it from the repository root, with the package importable (``pip install -e .``).
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time


def export_base(rev: str, root: pathlib.Path) -> pathlib.Path:
    """``git archive`` of ``rev``'s mcengine/ into a temporary folder, renamed mcengine_base."""
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="mcengine_ab_"))
    atexit.register(shutil.rmtree, tmp, True)
    tar = subprocess.run(["git", "-C", str(root), "archive", rev, "mcengine"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    pkg = tmp / "mcengine"
    for path in pkg.rglob("*.py"):
        text = path.read_text()
        text = re.sub(r"\bfrom mcengine(\.|\s)", r"from mcengine_base\1", text)
        text = re.sub(r"\bimport mcengine\b", "import mcengine_base", text)
        text = re.sub(r"\bmcengine\.(?=[a-z_])", "mcengine_base.", text)
        path.write_text(text)
    pkg.rename(tmp / "mcengine_base")
    return tmp


def prepare(pkg: str, workloads: list[str], episodes: int, duration_s: float, solver: str | None):
    """Every structure group of the workloads, prepared, compiled and run once; with each
    group's first call (compile and one run) in seconds."""
    try:  # the benches' module since the package's layers (mcengine/bench/), before it mcengine/bench.py
        bench = importlib.import_module(pkg + ".bench.throughput")
    except ModuleNotFoundError:
        bench = importlib.import_module(pkg + ".bench")
    batched = importlib.import_module(pkg + ".rollout.batched")
    import jax

    out, first = {}, {}
    for workload in workloads:
        points = bench.workload_params(workload, duration_s, None, solver=solver if bench.has_qp(workload) else None)
        specs = bench._specs(workload, episodes, points)
        for members in batched.groups(specs).values():
            group = [specs[i] for i in members]
            prep = batched.prepare_group(group, group[0].params)
            t = time.perf_counter()
            jax.block_until_ready(prep.fn(*prep.args))  # compile and warm up
            first[group[0].controller] = time.perf_counter() - t
            out[group[0].controller] = prep
    return out, first


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="git revision to compare the working tree with")
    ap.add_argument("--workload", default="ablation", help="comma list, e.g. ablation,lab_pd")
    ap.add_argument("--solver", default=None, help="controller.solver (admm | unconstrained)")
    ap.add_argument("--episodes", type=int, default=120)
    ap.add_argument("--duration-s", type=float, default=8.0)
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    root = pathlib.Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(export_base(a.base, root)))
    import jax

    jax.config.update("jax_enable_x64", True)
    prepared = {
        name: prepare(pkg, a.workload.split(","), a.episodes, a.duration_s, a.solver)
        for name, pkg in ((a.base, "mcengine_base"), ("working tree", "mcengine"))
    }
    versions = {v: groups for v, (groups, _) in prepared.items()}
    times = {(v, g): [] for v, groups in versions.items() for g in groups}
    outputs = {}
    for _ in range(a.reps):
        for v, groups in versions.items():
            for g, prep in groups.items():
                t = time.perf_counter()
                outputs[(v, g)] = jax.block_until_ready(prep.fn(*prep.args))
                times[(v, g)].append(time.perf_counter() - t)
    print(
        f"{a.workload}, solver {a.solver or 'default'}, {a.episodes} episodes x {a.duration_s} s, "
        f"{a.reps} interleaved reps, run s:"
    )
    for v in versions:
        best = [min(times[(v, g)]) for g in versions[v]]
        cells = ", ".join(
            f"{g} {min(times[(v, g)]):.2f} (median {sorted(times[(v, g)])[a.reps // 2]:.2f})" for g in versions[v]
        )
        print(f"  {v}: {cells}; sum of bests {sum(best):.2f}")
    from mcengine.rollout import compile_cache

    cache = compile_cache.active()
    note = f"; the persistent compilation cache {cache} is on: a hit is a load" if cache else ""
    for v, (_, first) in prepared.items():
        print(
            f"  {v}, first call (compile and one run{note}) s: " + ", ".join(f"{g} {s:.1f}" for g, s in first.items())
        )
    for g in versions["working tree"]:
        base = versions[a.base].get(g)
        print(
            f"  outputs of {g}: "
            + compare(
                None if base is None else by_episode(outputs[(a.base, g)], base),
                by_episode(outputs[("working tree", g)], versions["working tree"][g]),
            )
        )
    return 0


def by_episode(out, prep):
    """The rollout's outputs with every batched leaf's rows in episode order (``episode_id``),
    padding dropped: two versions may order (or shard) a group's batch differently."""
    import jax
    import numpy as np

    ids = [s.episode_id for s in prep.specs]
    rows, n, batch = np.argsort(ids), len(ids), np.shape(out.ts.status)[0]  # batch: padded length
    return jax.tree.map(lambda x: np.asarray(x)[:n][rows] if np.ndim(x) and np.shape(x)[0] == batch else x, out)


def compare(base, tree) -> str:
    """Whether two versions' rollout outputs are bit-identical (NaN equal to NaN), else how
    many leaves differ and the largest absolute difference, with its leaf."""
    import jax
    import numpy as np

    if base is None:
        return "no such group in the base revision"
    a, b = jax.tree_util.tree_leaves_with_path(base), jax.tree.leaves(tree)
    if len(a) != len(b) or any(np.shape(x) != np.shape(y) for (_, x), y in zip(a, b)):
        if hasattr(base, "_replace") and hasattr(tree, "_replace") and "qp" in base._fields:
            # e.g. a new QP solver state: compare the rest (plant, tick state, metrics)
            return "QP solver state differs in structure; the rest: " + compare(
                base._replace(qp=None), tree._replace(qp=None)
            )
        return "different output structure"
    differ = [
        (path, np.asarray(x, np.float64), np.asarray(y, np.float64))
        for (path, x), y in zip(a, b)
        if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
    ]
    if not differ:
        return "bit-identical"
    with np.errstate(invalid="ignore", divide="ignore"):
        size, path = max(
            (float(np.nanmax(np.abs(x - y), initial=0.0)), jax.tree_util.keystr(path)) for path, x, y in differ
        )
        # the metric accumulators (sums, extrema): the change relative to the base
        rel = [
            (float(np.nanmax(np.abs(x - y) / np.maximum(np.abs(x), 1e-300), initial=0.0)), jax.tree_util.keystr(p))
            for p, x, y in differ
            if getattr(p[0], "name", getattr(p[0], "key", None)) == "acc"
        ]
    out = f"{len(differ)} of {len(a)} leaves differ, largest |difference| {size:.3g} (in {path})"
    return out + ("; metric accumulators: largest relative difference {:.3g} (in {})".format(*max(rel)) if rel else "")


if __name__ == "__main__":
    sys.exit(main())
