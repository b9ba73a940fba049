"""``benchmarks/ab_bench.py``: a git revision's mcengine is imported as its own package beside
the working tree's, and both versions' compiled rollouts are timed (no timed assertion)."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow  # imports and compiles two versions of the rollout in a subprocess
def test_ab_bench_times_a_revision_beside_the_working_tree():
    probe = (
        "import sys, runpy\n"
        "sys.argv = ['ab_bench.py', '--base', 'HEAD', '--workload', 'lab_pd', '--episodes', '2',"
        " '--duration-s', '0.02', '--reps', '1']\n"
        "try:\n    runpy.run_path('benchmarks/ab_bench.py', run_name='__main__')\n"
        "except SystemExit:\n    pass\n"
        "import mcengine, mcengine_base.rollout.batched as b\n"
        "print('BASE', b.__file__)\nprint('TREE', mcengine.__file__)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert any(line.startswith("  HEAD: lab_pd ") for line in lines), out.stdout
    assert any(line.startswith("  working tree: lab_pd ") for line in lines), out.stdout
    base = next(line for line in lines if line.startswith("BASE ")).split(" ", 1)[1]
    tree = next(line for line in lines if line.startswith("TREE ")).split(" ", 1)[1]
    # the revision's package is its own copy, not the working tree's modules under a new name
    assert "mcengine_ab_" in base and not base.startswith(str(ROOT))
    assert tree.startswith(str(ROOT))


def test_compare_reports_identity_and_the_metric_change():
    import runpy

    import numpy as np

    compare = runpy.run_path(str(ROOT / "benchmarks" / "ab_bench.py"))["compare"]
    base = {"acc": {"sum": np.array([2.0, 4.0])}, "n_admm": np.array([3, 0])}
    assert compare(base, {"acc": {"sum": np.array([2.0, 4.0])}, "n_admm": np.array([3, 0])}) == "bit-identical"
    out = compare(base, {"acc": {"sum": np.array([2.0, 4.004])}, "n_admm": np.array([5, 0])})
    assert out.startswith("2 of 2 leaves differ, largest |difference| 2 (in ['n_admm'])"), out
    assert out.endswith("metric accumulators: largest relative difference 0.001 (in ['acc']['sum'])"), out
    # a QP solver state of another structure (e.g. one factor cache per QP block): the rest is compared
    from collections import namedtuple

    C = namedtuple("C", "qp acc")
    out = compare(C((np.zeros(2), np.ones(3)), {"s": np.array([2.0])}), C(np.zeros(2), {"s": np.array([2.0])}))
    assert out == "QP solver state differs in structure; the rest: bit-identical", out
