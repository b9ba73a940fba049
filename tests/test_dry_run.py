"""Dry runs (``mcengine sweep --dry-run``, ``boundary --dry-run``): every check, the plan
with its counts, compiles and memory estimate, exit 0, nothing written or computed."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

import mcengine.rollout
from mcengine.cli import app
from mcengine.config.load import load_config
from mcengine.studies.boundary import boundary_dry_run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_compute(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a dry run must not reach the runner")

    monkeypatch.setattr(mcengine.rollout, "run_episodes", boom)


def _files(d: Path) -> list[Path]:
    return sorted(p for p in d.rglob("*"))


def test_sweep_dry_run_of_the_ablation_prints_the_plan_and_writes_nothing(tmp_path, monkeypatch, no_compute):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["sweep", str(ROOT / "configs" / "ablation.yaml"), "--dry-run", "--out", str(out)])
    assert r.exit_code == 0, r.output
    text = r.stdout
    assert "dry run: nothing computed or written" in text
    assert "controllers 4: neither, preview_only, offset_free_only, full" in text
    assert "episodes 120 in 2 chunks of 64" in text
    # the 2x2 ablation variants are data switches of one family: one compile for all four
    assert "compiles 1 (structure groups of the batched path)" in text
    assert "[0] neither, preview_only, offset_free_only, full: 1-DOF, 120 episodes, 8000 steps, QP 25" in text
    assert "device memory at least ~" in text and "x 64 episodes at once" in text and "not counted" in text
    assert not out.exists() and _files(tmp_path) == []


def test_sweep_dry_run_on_cpu_has_no_compiles(tmp_path, monkeypatch, no_compute):
    monkeypatch.chdir(tmp_path)
    args = ["sweep", str(ROOT / "configs" / "ablation.yaml"), "--dry-run", "--out", "o", "backend=cpu"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "episodes 120" in r.stdout and "compiles none" in r.stdout and "device memory" not in r.stdout
    assert _files(tmp_path) == []


def test_boundary_dry_run_reports_targets_rounds_and_compiles(tmp_path, monkeypatch, no_compute):
    monkeypatch.chdir(tmp_path)
    config = load_config(ROOT / "configs" / "mass_boundary.yaml")
    text = boundary_dry_run(config, tmp_path / "out")
    assert "controllers 1 (preview_mpc) x grid points 12 = 12 targets; seeds 1 (any)" in text
    # round 0: both ends of 12 brackets; width 0.5 to tol 1e-4 with k = 7 takes 5 rounds of 12 x 7
    assert "round 0: 24 episodes; then at most 5 rounds of 84 episodes" in text
    assert "at most 444 episodes" in text
    assert "compiles 1 (structure groups of the batched path) at the bracket ends:" in text
    assert "[0] preview_mpc: 1-DOF, 24 episodes, 3000 steps" in text
    assert "x 84 episodes at once" in text  # one round, padded to k points of every target
    assert _files(tmp_path) == []


def test_boundary_dry_run_from_the_command_line_exits_0_and_writes_nothing(tmp_path, monkeypatch, no_compute):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    r = CliRunner().invoke(
        app, ["boundary", str(ROOT / "configs" / "mass_boundary.yaml"), "--dry-run", "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "12 targets" in r.stdout and "compiles 1" in r.stdout
    assert _files(tmp_path) == []
