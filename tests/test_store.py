"""Parquet store: layout, metadata, atomic parts, resume, refusal of foreign data (fast, fake runner)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import zlib

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import mcengine.rollout
from mcengine.cli import app
from mcengine.config.plan import make_plan
from mcengine.config.schema import StudyConfig
from mcengine.results.provenance import config_hash
from mcengine.results.store import MANIFEST_NAME, ResultsDirError, SweepStore, read_metadata, read_results
from mcengine.studies.sweep import SweepError, run_sweep

RAW = {
    "study": "st",
    "controllers": ["lab_pd", "impedance"],
    "grid": {"sensor.noise_um": [5, 10], "surface.ectopic": [False, True]},
    "seeds": {"start": 3, "count": 2},
    "backend": "cpu",
    "chunk_size": 3,
    "duration_s": 0.3,
}
N = 2 * 4 * 2  # controllers x points x seeds


def cfg(**changes) -> StudyConfig:
    return StudyConfig.model_validate({**RAW, **changes})


class FakeRunner:
    """Deterministic rows from (controller, seed, point) only; counts calls."""

    def __init__(self, fail_at_call: int | None = None):
        self.calls = 0
        self.episodes: list[int] = []
        self.fail_at_call = fail_at_call

    def __call__(self, specs, backend):
        self.calls += 1
        if self.fail_at_call is not None and self.calls >= self.fail_at_call:
            raise RuntimeError("simulated runner crash")
        rows = []
        for s in specs:
            self.episodes.append(s.episode_id)
            key = zlib.crc32(repr((s.controller, s.seed, sorted(s.point.items()))).encode())
            rng = np.random.default_rng(key)
            diverged = s.controller == "impedance" and s.seed == 4 and s.point["surface.ectopic"]
            rows.append(
                {
                    "status": "diverged" if diverged else "ok",
                    "t_fail_s": 0.125 if diverged else math.nan,
                    "rms_e_free_um": math.nan if diverged else float(rng.uniform(1, 300)),
                    "peak_force_contact_mN": np.float64(rng.uniform(0, 4)),
                    "steps": np.int64(125 if diverged else 300),
                }
            )
        return rows


def run(config, out, runner=None, **kw):
    return run_sweep(config, out, runner=runner or FakeRunner(), quiet=True, print_summary=False, **kw)


def test_layout_columns_and_pandas_reads_dir(tmp_path):
    out = tmp_path / "o"
    df = run(cfg(), out)
    names = sorted(os.listdir(out))
    assert names == [MANIFEST_NAME] + [f"part-{i:05d}.parquet" for i in range(6)]  # ceil(16/3)
    back = pd.read_parquet(out).sort_values("episode_id").reset_index(drop=True)
    pd.testing.assert_frame_equal(back, df)
    assert list(df.columns) == [
        "study",
        "episode_id",
        "controller",
        "seed",
        "sensor.noise_um",
        "surface.ectopic",
        "backend",
        "status",
        "t_fail_s",
        "rms_e_free_um",
        "peak_force_contact_mN",
        "steps",
    ]
    assert list(df.episode_id) == list(range(N)) and df.episode_id.is_unique
    assert set(df.seed) == {3, 4} and set(df.backend) == {"cpu"} and set(df.study) == {"st"}
    assert df["surface.ectopic"].dtype == bool and df["sensor.noise_um"].dtype == np.float64
    assert df["steps"].dtype == np.int64
    assert (df.status == "diverged").sum() == 2 and df.loc[df.status == "diverged", "t_fail_s"].eq(0.125).all()
    m = json.loads((out / MANIFEST_NAME).read_text())
    assert m["completed_chunks"] == list(range(6)) and m["complete"] and m["total_episodes"] == N
    assert m["chunk_size"] == 3 and m["config_hash"] == config_hash(cfg())
    assert m["format"] == "mcengine-results/2" and list(m["parts"]) == [f"part-{i:05d}.parquet" for i in range(6)]
    for name, entry in m["parts"].items():  # each committed part: its rows and the sha256 of its bytes
        assert entry == {
            "rows": pq.ParquetFile(out / name).metadata.num_rows,
            "sha256": hashlib.sha256((out / name).read_bytes()).hexdigest(),
        }


def test_metadata_config_hash_and_provenance(tmp_path):
    out = tmp_path / "o"
    run(cfg(), out)
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    for part in sorted(out.glob("part-*.parquet")):
        meta = read_metadata(part)
        assert meta["config_hash"] == manifest["config_hash"]
        # the stored config is the resolved one: it validates back to the same hash
        assert config_hash(StudyConfig.model_validate(meta["config"])) == manifest["config_hash"]
        assert meta["config"]["sensor"]["latency_ms"] == 15.0  # defaults are spelled out
        prov = meta["provenance"]
        assert prov["mcengine_version"] and prov["python"]
        for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "osqp", "numpy"):
            assert pkg in prov["versions"]
        assert "git_commit" in prov and prov["device"] == "cpu"
        assert prov["device"] and prov["written_at"] and prov["sweep_started_at"]
    raw = pq.read_schema(out / "part-00000.parquet").metadata
    json.loads(raw[b"mcengine.config"])  # plain json.loads works too


def test_rerun_skips_completed_chunks(tmp_path):
    out = tmp_path / "o"
    first = run(cfg(), out)
    again = FakeRunner()
    second = run(cfg(), out, again)
    assert again.calls == 0
    pd.testing.assert_frame_equal(first, second)


def test_resume_after_interruption_recomputes_only_missing(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(SweepError, match="simulated runner crash"):
        run(cfg(), out, FakeRunner(fail_at_call=3))
    assert sorted(p.name for p in out.glob("part-*")) == ["part-00000.parquet", "part-00001.parquet"]
    rest = FakeRunner()
    df = run(cfg(), out, rest)
    assert rest.episodes == list(range(6, N))
    ref = run(cfg(), tmp_path / "ref")
    pd.testing.assert_frame_equal(df, ref)


def test_part_not_in_manifest_is_verified_not_duplicated(tmp_path):
    out = tmp_path / "o"
    run(cfg(), out)
    m = json.loads((out / MANIFEST_NAME).read_text())
    full = dict(m["parts"])
    m["completed_chunks"] = [0, 1]  # crash between rename of parts 2.. and the manifest update
    m["parts"] = {k: v for k, v in m["parts"].items() if k < "part-00002"}
    m["complete"] = False
    (out / MANIFEST_NAME).write_text(json.dumps(m))
    again = FakeRunner()
    df = run(cfg(), out, again)
    assert again.calls == 0 and df.episode_id.is_unique and len(df) == N
    m = json.loads((out / MANIFEST_NAME).read_text())
    assert m["completed_chunks"] == list(range(6)) and m["parts"] == full  # verified, then recorded with checksums


def test_corrupt_or_foreign_part_is_recomputed_and_temp_files_removed(tmp_path):
    out = tmp_path / "o"
    ref = run(cfg(), out)
    (out / "part-00002.parquet").write_bytes(b"PAR1 truncated")
    (out / "part-00004.parquet").unlink()
    (out / ".tmp-part-00005.parquet.12345").write_bytes(b"half a file")
    (out / ".tmp-_manifest.json.999").write_text("{")
    again = FakeRunner()
    df = run(cfg(), out, again)
    assert again.episodes == [6, 7, 8, 12, 13, 14]
    assert not [p for p in os.listdir(out) if p.startswith(".tmp-")]
    pd.testing.assert_frame_equal(df, ref)


def test_different_config_refused_then_force(tmp_path):
    out = tmp_path / "o"
    run(cfg(), out)
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    with pytest.raises(ResultsDirError, match="different config"):
        run(cfg(seeds={"start": 0, "count": 1}), out)
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # untouched
    df = run(cfg(seeds={"start": 0, "count": 1}), out, force=True)
    assert len(df) == 8 and set(df.seed) == {0}
    assert len(list(out.glob("part-*"))) == 3  # old parts gone
    assert config_hash(StudyConfig.model_validate(read_metadata(out / "part-00000.parquet")["config"])) == config_hash(
        cfg(seeds={"start": 0, "count": 1})
    )


def test_cli_refuses_different_config_exit_2_and_force_accepts(tmp_path, monkeypatch):
    monkeypatch.setattr(mcengine.rollout, "run_episodes", FakeRunner())
    c = tmp_path / "c.yaml"
    c.write_text("study: st\ncontrollers: [lab_pd]\nbackend: cpu\nduration_s: 0.3\nseeds: {count: 2}\n")
    out = tmp_path / "o"
    runner = CliRunner()
    assert runner.invoke(app, ["sweep", str(c), "--out", str(out), "-q"]).exit_code == 0
    r = runner.invoke(app, ["sweep", str(c), "seeds.count=3", "--out", str(out), "-q"])
    assert r.exit_code == 2 and "different config" in r.stderr and "--force" in r.stderr and "Traceback" not in r.output
    r = runner.invoke(app, ["sweep", str(c), "seeds.count=3", "--out", str(out), "-q", "--force"])
    assert r.exit_code == 0, r.output
    assert len(pd.read_parquet(out)) == 3


def test_chunk_size_change(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(SweepError):
        run(cfg(), out, FakeRunner(fail_at_call=2))
    with pytest.raises(ResultsDirError, match="chunk_size=3"):
        run(cfg(chunk_size=5), out)
    full = run(cfg(), out)  # resumes with the stored chunk size
    again = FakeRunner()
    df = run(cfg(chunk_size=5), out, again)  # complete: read back, nothing recomputed
    assert again.calls == 0
    pd.testing.assert_frame_equal(df, full)


def test_foreign_files_and_lock_refused(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ResultsDirError, match="notes.txt"):
        run(cfg(), out, force=True)
    assert os.listdir(out) == ["notes.txt"]
    (out / "notes.txt").unlink()
    (out / ".hidden").write_text("pyarrow ignores me")  # allowed: not read by pandas
    plan = make_plan(cfg())
    with SweepStore(out, plan):
        with pytest.raises(ResultsDirError, match="another mcengine sweep"):
            SweepStore(out, plan)


def test_runner_failure_in_first_chunk_leaves_only_the_manifest(tmp_path):
    out = tmp_path / "new" / "o"
    with pytest.raises(SweepError, match="chunk 0"):
        run(cfg(), out, FakeRunner(fail_at_call=1))
    assert os.listdir(out) == [MANIFEST_NAME]  # the lock and config hash came before the first chunk
    m = json.loads((out / MANIFEST_NAME).read_text())
    assert m["config_hash"] == config_hash(cfg()) and m["parts"] == {} and not m["complete"]
    with pytest.raises(ResultsDirError, match="no committed parts yet"):
        read_results(out)
    other = FakeRunner()  # nothing committed, nothing to mix: another config takes the directory over
    df = run(cfg(seeds={"start": 0, "count": 1}), out, other)
    assert len(df) == 8 and other.episodes == list(range(8))
    assert json.loads((out / MANIFEST_NAME).read_text())["config_hash"] == config_hash(
        cfg(seeds={"start": 0, "count": 1})
    )


def test_cli_runtime_failures_exit_1(tmp_path, monkeypatch):
    c = tmp_path / "c.yaml"
    c.write_text("study: st\ncontrollers: [lab_pd]\nbackend: cpu\nseeds: {count: 2}\n")
    monkeypatch.setattr(mcengine.rollout, "run_episodes", lambda specs, backend: [{"status": "ok"}])  # 1 row for 2
    r = CliRunner().invoke(app, ["sweep", str(c), "--out", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 1 and "1 rows for 2 episodes" in r.stderr
    assert os.listdir(tmp_path / "o") == [MANIFEST_NAME]  # backend=ray without Ray (exit 2): tests/test_ray.py


def test_keyboard_interrupt_keeps_whole_chunks(tmp_path):
    out = tmp_path / "o"

    class Interrupt(FakeRunner):
        def __call__(self, specs, backend):
            if self.calls == 2:
                raise KeyboardInterrupt
            return super().__call__(specs, backend)

    with pytest.raises(KeyboardInterrupt):
        run(cfg(), out, Interrupt())
    assert len(list(out.glob("part-*"))) == 2 and not list(out.glob(".tmp-*"))
    df, meta = read_results(out)
    assert list(df.episode_id) == list(range(6)) and meta["config_hash"] == config_hash(cfg())
    (out / ".tmp-part-00002.parquet.4242").write_bytes(b"half")  # as a SIGKILL mid-write leaves it
    assert len(pd.read_parquet(out)) == 6  # pandas ignores the manifest and temp files


def test_runner_columns_that_come_and_go_keep_one_schema(tmp_path):
    out = tmp_path / "o"

    class Varying(FakeRunner):
        def __call__(self, specs, backend):
            rows = super().__call__(specs, backend)
            if self.calls % 2 == 0:  # every other chunk: one metric missing, keys reordered, one extra
                rows = [{"extra_us": 1.5, **{k: v for k, v in r.items() if k != "rms_e_free_um"}} for r in rows]
            return rows

    run(cfg(), out, Varying())
    schemas = {tuple(pq.read_schema(p).names[:12]) for p in out.glob("part-*.parquet")}
    assert len(schemas) == 1  # same leading columns, same order, in every part
    df = pd.read_parquet(out)
    assert len(df) == N and df["rms_e_free_um"].isna().sum() >= 7  # chunks 1, 3, 5: 3 + 3 + 1 rows
    full, _ = read_results(out)
    assert "extra_us" in full.columns and full["extra_us"].notna().sum() == 7
