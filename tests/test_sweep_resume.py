"""End to end with the real CPU runner: chunk invariance, and resume after SIGKILL (SPEC §7-§8).

The SIGKILL test runs ``mcengine sweep`` in subprocesses on 8 short episodes with
chunk_size 1, kills it twice (once after the first part file appears, once after the
third), reruns it to completion and compares with an uninterrupted run: the same
rows, bit for bit, no duplicate episodes, no temp files.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import mcengine.rollout.cpu  # noqa: F401 - the real runner: a move fails these tests, never skips them
from mcengine.cli import app
from mcengine.config.load import load_config
from mcengine.results.store import MANIFEST_NAME, read_metadata
from mcengine.studies.sweep import run_sweep

REPO = Path(__file__).resolve().parents[1]

# Short episodes with the metric windows moved inside them, cheap controllers, CPU path.
CONFIG = """\
study: killtest
controllers: [lab_pd, impedance]
duration_s: 0.3
task: {free_window_s: [0.1, 0.2], contact_window_s: [0.2, 0.3]}
grid: {sensor.noise_um: [5, 10]}
seeds: {start: 0, count: 2}
backend: cpu
chunk_size: 1
"""
TOTAL = 8

# The real runner, slowed after each chunk so that a kill lands while a chunk is in flight.
SLOW_CLI = """\
import os, sys, time
import mcengine.rollout as ep
from mcengine.cli import main
real = ep.run_episodes
def slow(specs, backend):
    rows = real(specs, backend)
    time.sleep(float(os.environ["MCENGINE_TEST_DELAY_S"]))
    return rows
ep.run_episodes = slow
sys.argv[0] = "mcengine"
main()
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["MCENGINE_TEST_DELAY_S"] = "0.4"
    return env


def _parts(d: Path) -> int:
    return len(list(d.glob("part-*.parquet"))) if d.exists() else 0


def _kill_after_parts(cmd, out: Path, n: int, cwd: Path) -> int:
    proc = subprocess.Popen(cmd, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    try:
        while _parts(out) < n:
            if proc.poll() is not None:
                pytest.fail(f"sweep ended before {n} parts: rc={proc.returncode}\n{proc.stderr.read().decode()}")
            if time.monotonic() > deadline:
                pytest.fail("timed out waiting for part files")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return _parts(out)


def _frame(d: Path) -> pd.DataFrame:
    return pd.read_parquet(d).sort_values("episode_id").reset_index(drop=True)


def test_resume_after_sigkill_matches_uninterrupted_run(tmp_path):
    cfg = tmp_path / "kill.yaml"
    cfg.write_text(CONFIG)
    slow = tmp_path / "slow_cli.py"
    slow.write_text(SLOW_CLI)
    ref, out = tmp_path / "ref", tmp_path / "res"
    plain = [sys.executable, "-m", "mcengine.cli", "sweep", str(cfg)]

    r = subprocess.run(
        [*plain, "--out", str(ref), "-q"], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    assert "lab_pd" in r.stdout and "impedance" in r.stdout  # summary table on stdout

    killed = [
        _kill_after_parts([sys.executable, str(slow), "sweep", str(cfg), "--out", str(out)], out, 1, tmp_path),
        _kill_after_parts([sys.executable, str(slow), "sweep", str(cfg), "--out", str(out)], out, 3, tmp_path),
    ]
    assert 1 <= killed[0] < TOTAL and 3 <= killed[1] < TOTAL, killed
    print(f"SIGKILLed with {killed[0]} and then {killed[1]} of {TOTAL} parts on disk")

    r = subprocess.run(
        [*plain, "--out", str(out)], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    assert "already done" in r.stderr

    a, b = _frame(ref), _frame(out)
    assert list(b.episode_id) == list(range(TOTAL)) and b.episode_id.is_unique
    pd.testing.assert_frame_equal(a, b, check_exact=True)  # bit-identical metrics
    assert not [p for p in os.listdir(out) if p.startswith(".tmp-")]
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["complete"] and manifest["completed_chunks"] == list(range(TOTAL))
    for part in out.glob("part-*.parquet"):
        meta = read_metadata(part)
        assert meta["config_hash"] == manifest["config_hash"] and meta["config"]["study"] == "killtest"
        assert meta["provenance"]["device"] == "cpu"

    rep = CliRunner().invoke(app, ["report", str(out)])
    assert rep.exit_code == 0 and "lab_pd" in rep.stdout and "impedance" in rep.stdout and "±" in rep.stdout


def test_chunking_does_not_change_rows_real_runner(tmp_path):
    base = tmp_path / "c.yaml"
    base.write_text(CONFIG)
    cfg1 = load_config(base, ["controllers=[impedance]", "grid={}", "seeds.count=3", "chunk_size=1"])
    cfg3 = load_config(base, ["controllers=[impedance]", "grid={}", "seeds.count=3", "chunk_size=10"])
    a = run_sweep(cfg1, tmp_path / "a", quiet=True, print_summary=False)
    b = run_sweep(cfg3, tmp_path / "b", quiet=True, print_summary=False)
    assert len(list((tmp_path / "a").glob("part-*"))) == 3 and len(list((tmp_path / "b").glob("part-*"))) == 1
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert a.rms_e_free_um.nunique() == 3  # seeds differ, so the check is not vacuous


# slow: two more compiles (batch 1 and 6); tests/test_sharding.py checks the same tolerance between batch shapes
@pytest.mark.slow
def test_chunking_changes_jax_rows_only_by_reduction_order(tmp_path):
    """On the JAX path a chunk is one batch; XLA's reduction order depends on the batch
    shape, so another chunk_size may change rows by ~1e-12 relative (not bit for bit)."""
    base = tmp_path / "c.yaml"
    base.write_text(CONFIG)
    common = [
        "backend=jax",
        "controllers=[full,neither]",
        "grid={}",
        "seeds.count=3",
        "duration_s=0.4",
        "task.free_window_s=[0.1,0.4]",
    ]
    a = run_sweep(load_config(base, common + ["chunk_size=1"]), tmp_path / "a", quiet=True, print_summary=False)
    b = run_sweep(load_config(base, common + ["chunk_size=6"]), tmp_path / "b", quiet=True, print_summary=False)
    assert (a["status"] == b["status"]).all() and a["rms_e_free_um"].nunique() == 6
    for m in ("rms_e_free_um", "peak_edot_free_mm_s"):
        np.testing.assert_allclose(a[m], b[m], rtol=1e-12, atol=0)
