"""backend: ray -- config and validation, the actor layout, out-of-order commits, a ray sweep
equal to a jax sweep, a worker killed mid-chunk, a failing chunk, a killed driver.

One local Ray instance (``ray.init(num_cpus=2)``) serves the whole module. The real-numerics
test runs 4 short 1-DOF episodes; the fault tests ship a deterministic fake runner to the
actors (this module is pickled by value, so the actors need not import it). Every test that
starts a live Ray cluster is marked slow: ``python -m pytest -q -m slow tests/test_ray.py``.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from mcengine.backends.ray_backend import actor_layout  # imports no Ray
from mcengine.cli import app
from mcengine.config.plan import make_plan
from mcengine.config.schema import ConfigError, RaySettings, StudyConfig
from mcengine.results.provenance import config_hash
from mcengine.results.store import MANIFEST_NAME, SweepStore, read_metadata
from mcengine.studies.sweep import SweepError, run_sweep

REPO = Path(__file__).resolve().parents[1]
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray not installed (the [ray] extra)")

RAW = {
    "study": "raytest",
    "controllers": ["impedance"],
    "duration_s": 0.3,
    "task": {"free_window_s": [0.1, 0.2], "contact_window_s": [0.2, 0.3]},
    "seeds": {"start": 0, "count": 4},
    "chunk_size": 2,
}


def cfg(**changes) -> StudyConfig:
    return StudyConfig.model_validate({**RAW, **changes})


def fake_rows(specs, backend):
    """Deterministic rows from (controller, seed) only."""
    rows = []
    for s in specs:
        rng = np.random.default_rng(zlib.crc32(repr((s.controller, s.seed)).encode()))
        rows.append({"status": "ok", "t_fail_s": math.nan, "x": float(rng.normal()), "inner": backend})
    return rows


class SlowFake:
    """fake_rows after a marker file ``start-<episode>-<pid>`` and a pause (so a kill lands mid-chunk)."""

    def __init__(self, marks: Path, delay_s: float, fail_episode: int | None = None):
        self.marks, self.delay_s, self.fail_episode = str(marks), delay_s, fail_episode

    def __call__(self, specs, backend):
        Path(self.marks, f"start-{specs[0].episode_id}-{os.getpid()}-{time.monotonic_ns()}").touch()
        if self.fail_episode is not None and any(s.episode_id == self.fail_episode for s in specs):
            raise ValueError(f"simulated failure at episode {self.fail_episode}")
        time.sleep(self.delay_s)
        return fake_rows(specs, backend)


def frame(d) -> pd.DataFrame:
    return pd.read_parquet(d).sort_values("episode_id").reset_index(drop=True)


@pytest.fixture(scope="module")
def cluster():
    ray = pytest.importorskip("ray")  # the tests above this fixture's users run without Ray
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


# --------------------------------------------------------------------------- no Ray needed


def test_backend_ray_without_ray_exits_2_naming_the_extra(tmp_path, monkeypatch):
    c = tmp_path / "c.yaml"
    c.write_text("study: st\ncontrollers: [lab_pd]\n")
    monkeypatch.setitem(sys.modules, "ray", None)  # importlib.util.find_spec("ray") -> None
    r = CliRunner().invoke(app, ["sweep", str(c), "backend=ray", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2, r.output
    assert "`backend`" in r.stderr and 'pip install -e ".[ray]"' in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "override, key",
    [
        ("ray.actors=0", "`ray.actors`"),
        ("ray.inner_backend=gpu", "`ray.inner_backend`"),
        ("ray.cpus_per_actor=0", "`ray.cpus_per_actor`"),
        ("ray.gpus_per_actor=2", "`ray.gpus_per_actor`"),
        ("ray.max_restarts=-2", "`ray.max_restarts`"),
        ("ray.adress=auto", "`ray.adress`"),
        ("ray=3", "`ray`"),
        ("ray.address=''", "`ray.address`"),
        ("ray.actors=1.5", "`ray.actors`"),
    ],
)
def test_bad_ray_section_exits_2_naming_the_key(tmp_path, override, key):
    c = tmp_path / "c.yaml"
    c.write_text("study: st\ncontrollers: [lab_pd]\nbackend: ray\n")
    r = CliRunner().invoke(app, ["sweep", str(c), override, "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and key in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


@needs_ray
def test_empty_ray_section_is_the_defaults():
    assert cfg(backend="ray", ray=None).ray == RaySettings()


@needs_ray
def test_inner_cpu_backend_keeps_the_cpu_rules():
    with pytest.raises(ConfigError, match=r"`dtype`.*float64 only"):
        cfg(backend="ray", ray={"inner_backend": "cpu"}, dtype="float32")
    with pytest.raises(ConfigError, match=r"`controller.solver`.*ray.inner_backend=cpu"):
        cfg(backend="ray", ray={"inner_backend": "cpu"}, controller={"solver": "admm"})
    assert cfg(backend="ray", ray={"inner_backend": "cpu"}, controller={"solver": "osqp"}).numerics_backend == "cpu"


@needs_ray
def test_ray_is_hashed_as_its_inner_backend():
    jax_hash = config_hash(cfg(backend="jax"))
    assert config_hash(cfg(backend="ray")) == jax_hash
    assert config_hash(cfg(backend="ray", ray={"actors": 7, "address": "auto", "max_restarts": 0})) == jax_hash
    cpu_hash = config_hash(cfg(backend="cpu"))
    assert config_hash(cfg(backend="ray", ray={"inner_backend": "cpu"})) == cpu_hash != jax_hash


def test_actor_layout():
    n, o = actor_layout(RaySettings(), {"CPU": 16, "GPU": 4})
    assert n == 4 and o["num_gpus"] == 1 and o["num_cpus"] == 1
    env = o["runtime_env"]["env_vars"]
    assert "JAX_PLATFORMS" not in env and "XLA_PYTHON_CLIENT_PREALLOCATE" not in env
    assert str(REPO) in env["PYTHONPATH"].split(os.pathsep)
    n, o = actor_layout(RaySettings(gpus_per_actor=0.5), {"CPU": 16, "GPU": 2})
    assert n == 4 and o["runtime_env"]["env_vars"]["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    n, o = actor_layout(RaySettings(cpus_per_actor=2), {"CPU": 7})
    assert n == 3 and o["num_gpus"] == 0 and o["runtime_env"]["env_vars"]["JAX_PLATFORMS"] == "cpu"
    n, o = actor_layout(
        RaySettings(gpus_per_actor=0, actors=2, max_restarts=5, max_task_retries=-1), {"CPU": 2, "GPU": 1}
    )
    assert n == 2 and o["runtime_env"]["env_vars"]["JAX_PLATFORMS"] == "cpu"
    assert (o["max_restarts"], o["max_task_retries"]) == (5, -1)
    with pytest.raises(ConfigError, match="`ray.actors`.*do not fit"):
        actor_layout(RaySettings(actors=3), {"CPU": 2})
    with pytest.raises(ConfigError, match="`ray.gpus_per_actor`"):
        actor_layout(RaySettings(gpus_per_actor=1), {"CPU": 2})


def test_store_takes_chunks_out_of_order_and_resumes_the_holes(tmp_path):
    plan = make_plan(cfg(seeds={"count": 7}))  # chunks 0..3, the last one short
    rows = {i: fake_rows(plan.chunk(i), "jax") for i in range(plan.n_chunks)}
    with SweepStore(tmp_path / "o", plan) as store:
        store.start()
        for i in (2, 0):
            store.write_chunk(i, rows[i], {"git_commit": None})
    manifest = json.loads((tmp_path / "o" / MANIFEST_NAME).read_text())
    assert manifest["completed_chunks"] == [0, 2] and not manifest["complete"]
    with SweepStore(tmp_path / "o", plan) as store:
        assert store.pending == [1, 3] and store.done_episodes == 4
        store.start()
        for i in (3, 1):
            store.write_chunk(i, rows[i], {"git_commit": None})
        df = store.read()
    assert list(df.episode_id) == list(range(7))
    assert json.loads((tmp_path / "o" / MANIFEST_NAME).read_text())["complete"]
    assert list(df.x) == [r["x"] for i in range(plan.n_chunks) for r in rows[i]]


# --------------------------------------------------------------------------- on the local Ray


# The tests on a live local Ray instance run with `-m slow` (a cluster start and real
# rollouts: outside CI's time budget): `python -m pytest -q -m slow tests/test_ray.py`.
@pytest.mark.slow
def test_ray_sweep_equals_jax_sweep_real_numerics(cluster, tmp_path, capsys):
    ray_df = run_sweep(cfg(backend="ray"), tmp_path / "ray", quiet=True)
    ray_out = capsys.readouterr().out
    jax_df = run_sweep(cfg(backend="jax"), tmp_path / "jax", quiet=True)
    jax_out = capsys.readouterr().out
    pd.testing.assert_frame_equal(ray_df, jax_df, check_exact=True)  # every column, bit for bit
    pd.testing.assert_frame_equal(frame(tmp_path / "ray"), frame(tmp_path / "jax"), check_exact=True)
    assert ray_out == jax_out and "impedance" in ray_out  # the summary, byte for byte
    assert ray_df.rms_e_free_um.nunique() == 4 and set(ray_df.status) == {"ok"}  # not vacuous
    assert set(ray_df.backend) == {"jax"}
    for part in sorted((tmp_path / "ray").glob("part-*.parquet")):
        prov = read_metadata(part)["provenance"]
        w = prov["worker"]
        assert prov["backend"] == "ray" and prov["ray"]["actors"] == 2 and prov["ray"]["inner_backend"] == "jax"
        assert w["pid"] != os.getpid() and w["hostname"] and w["chunk_seconds"] > 0
        assert prov["device"] == w["device"] == "cpu:cpu"
    # a jax sweep resumes a ray sweep's directory (same hash): nothing left to run
    again = run_sweep(
        cfg(backend="jax", seeds={"start": 0, "count": 4}), tmp_path / "ray", quiet=True, print_summary=False
    )
    pd.testing.assert_frame_equal(again, jax_df, check_exact=True)


@pytest.mark.slow
def test_worker_killed_mid_chunk_is_retried(cluster, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    config = cfg(backend="ray", seeds={"count": 4}, chunk_size=1)
    killed: list[tuple[int, int]] = []

    def killer():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            started = sorted(marks.glob("start-*"))
            if started:
                _, episode, pid, _ = started[0].name.split("-")
                os.kill(int(pid), signal.SIGKILL)  # the actor's worker process, by the pid it reported
                killed.append((int(episode), int(pid)))
                return
            time.sleep(0.02)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    df = run_sweep(config, tmp_path / "o", quiet=True, print_summary=False, runner=SlowFake(marks, 0.5))
    t.join(timeout=5)
    assert killed, "no chunk started"
    episode, pid = killed[0]
    assert list(df.episode_id) == list(range(4)) and df.episode_id.is_unique  # nothing lost, nothing twice
    expected = fake_rows(make_plan(config).episodes, "jax")
    assert list(df.x) == [r["x"] for r in expected] and set(df.inner) == {"jax"}
    reruns = [m for m in marks.glob(f"start-{episode}-*")]
    assert len(reruns) >= 2, "the killed chunk was not run again"
    w = read_metadata(tmp_path / "o" / f"part-{episode:05d}.parquet")["provenance"]["worker"]
    assert w["pid"] != pid  # written by the restarted actor
    manifest = json.loads((tmp_path / "o" / MANIFEST_NAME).read_text())
    assert manifest["complete"] and manifest["completed_chunks"] == list(range(4))


@pytest.mark.slow
def test_failing_chunk_stops_the_sweep_and_a_rerun_resumes(cluster, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    config = cfg(backend="ray", seeds={"count": 6}, chunk_size=2)
    with pytest.raises(SweepError, match=r"chunk 1 \(episodes 2\.\.3\).*ValueError: simulated failure at episode 3"):
        run_sweep(config, tmp_path / "o", quiet=True, print_summary=False, runner=SlowFake(marks, 0.2, fail_episode=3))
    assert len(list(marks.glob("start-2-*"))) == 1  # an exception is not retried
    done = {p.name for p in (tmp_path / "o").glob("part-*.parquet")}
    assert "part-00001.parquet" not in done
    df = run_sweep(config, tmp_path / "o", quiet=True, print_summary=False, runner=SlowFake(marks, 0.0))
    assert list(df.episode_id) == list(range(6))
    assert list(df.x) == [r["x"] for r in fake_rows(make_plan(config).episodes, "jax")]


DRIVER = """\
import sys, atexit
from mcengine.config.schema import StudyConfig
from mcengine.studies.sweep import run_sweep
sys.path.insert(0, {tests!r})
import ray, test_ray
ray.cloudpickle.register_pickle_by_value(test_ray)  # Ray itself is started by run_sweep
def jax_state():
    jax = sys.modules.get("jax")
    from jax._src import xla_bridge
    print("driver jax initialised:", bool(jax and xla_bridge.backends_are_initialized()), flush=True)
atexit.register(jax_state)
address = {{"actors": 1, "address": sys.argv[4]}} if len(sys.argv) > 4 else {{"actors": 1}}  # else RAY_ADDRESS
cfg = test_ray.cfg(backend="ray", seeds={{"count": 6}}, chunk_size=1, ray=address)
run_sweep(cfg, sys.argv[1], quiet=True, print_summary=False, runner=test_ray.SlowFake(sys.argv[2], float(sys.argv[3])))
"""


def _parts(d: Path) -> int:
    return len(list(d.glob("part-*.parquet"))) if d.exists() else 0


@pytest.mark.slow  # a second driver process joining the cluster, twice: ~15 s more
def test_killed_driver_resumes(cluster, tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(DRIVER.format(tests=str(REPO / "tests")))
    out, marks = tmp_path / "o", tmp_path / "marks"
    marks.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    # the first driver finds the module's cluster through RAY_ADDRESS, the second through ray.address
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), str(marks), "0.5"],
        env={**env, "RAY_ADDRESS": cluster},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    try:
        while _parts(out) < 2:
            assert proc.poll() is None, f"driver ended early: {proc.returncode}\n{proc.stderr.read()}"
            assert time.monotonic() < deadline, "timed out waiting for part files"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
        proc.stdout.close()
        proc.stderr.close()
    before = _parts(out)
    assert 2 <= before < 6
    env.pop("RAY_ADDRESS", None)
    r = subprocess.run(
        [sys.executable, str(script), str(out), str(marks), "0", cluster],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr
    assert "driver jax initialised: False" in r.stdout  # Ray came first and the driver never started JAX
    df = frame(out)
    assert list(df.episode_id) == list(range(6)) and df.episode_id.is_unique
    config = cfg(seeds={"count": 6}, chunk_size=1)
    assert list(df.x) == [r["x"] for r in fake_rows(make_plan(config).episodes, "jax")]
    assert not [p for p in os.listdir(out) if p.startswith(".tmp-")]
    assert json.loads((out / MANIFEST_NAME).read_text())["complete"]
    provs = [read_metadata(p)["provenance"] for p in sorted(out.glob("part-*.parquet"))]
    assert {p["ray"]["address"] for p in provs} == {p["ray"]["gcs_address"] for p in provs} == {cluster}
    assert len({p["worker"]["pid"] for p in provs}) == 2  # one actor per driver
