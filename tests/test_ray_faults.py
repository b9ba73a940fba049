"""backend: ray on a live local Ray instance -- a chunk that hangs (timed out, run again on a fresh
actor), a chunk that always hangs, an actor with other versions than the driver, parts returned as
bytes instead of written by the actors.

One local Ray instance (``ray.init(num_cpus=2)``) serves the module; the runners are this module's
fakes, pickled by value. All are slow (the hang test alone, a cluster start, four actor starts and a
4 s timeout, took 87 s on a loaded 2-core VM): ``python -m pytest -q -m slow tests/test_ray_faults.py``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from mcengine.backends import SweepError, ray_backend
from mcengine.config.plan import make_plan
from mcengine.results.store import SweepStore, read_metadata, verify_dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_ray import cfg, fake_rows, frame  # noqa: E402

pytest.importorskip("ray")


class NullBar:
    def update(self, n: int) -> None:
        pass


class HangOnce:
    """fake_rows, except that the first attempt at ``hang_episode`` never returns (or every one, ``always``)."""

    def __init__(self, marks: Path, hang_episode: int, always: bool = False, delay_s: float = 0.1):
        self.marks, self.hang_episode, self.always, self.delay_s = str(marks), hang_episode, always, delay_s

    def __call__(self, specs, backend):
        first = specs[0].episode_id
        tried = list(Path(self.marks).glob(f"start-{first}-*"))
        Path(self.marks, f"start-{first}-{os.getpid()}-{time.monotonic_ns()}").touch()
        if any(s.episode_id == self.hang_episode for s in specs) and (self.always or not tried):
            time.sleep(3600)
        time.sleep(self.delay_s)
        return fake_rows(specs, backend)


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.cloudpickle.register_pickle_by_value(sys.modules["test_ray"])
    try:
        yield ray
    finally:
        ray.shutdown()


def _ray_run(config, out: Path, runner, **kw) -> pd.DataFrame:
    with SweepStore(out, make_plan(config)) as store:
        store.start()
        ray_backend.run_chunks(store, store.pending, NullBar(), runner, quiet=True, **kw)
        return store.read()


def _jax_run(config, out: Path) -> pd.DataFrame:
    """The same runner's rows committed as the local jax path commits them: what a ray sweep must equal."""
    plan = make_plan(config)
    with SweepStore(out, plan) as store:
        store.start()
        for i in store.pending:
            store.write_chunk(i, fake_rows(plan.chunk(i), "jax"), {})
        return store.read()


@pytest.mark.slow
def test_hung_chunk_is_timed_out_and_run_on_a_fresh_actor(local_ray, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    config = cfg(backend="ray", seeds={"count": 6}, chunk_size=1, ray={"actors": 2})
    t0 = time.monotonic()
    # episode 4: not an actor's first chunk (a first chunk also compiles, and is given more time)
    df = _ray_run(config, tmp_path / "o", HangOnce(marks, hang_episode=4), chunk_timeout_s=4.0)
    assert time.monotonic() - t0 < 120
    ref = _jax_run(cfg(backend="jax", seeds={"count": 6}, chunk_size=1), tmp_path / "jax")
    pd.testing.assert_frame_equal(df, ref, check_exact=True)  # every chunk once, the jax path's rows
    tries = sorted(marks.glob("start-4-*"))
    assert len(tries) == 2 and tries[0].name.split("-")[2] != tries[1].name.split("-")[2]  # another actor
    w = read_metadata(tmp_path / "o" / "part-00004.parquet")["provenance"]["worker"]
    assert str(w["pid"]) == tries[1].name.split("-")[2]
    assert "complete" in verify_dataset(tmp_path / "o")
    assert not [p for p in os.listdir(tmp_path / "o") if p.startswith(".tmp-")]


@pytest.mark.slow
def test_chunk_that_always_hangs_stops_the_sweep_and_keeps_the_rest(local_ray, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    config = cfg(backend="ray", seeds={"count": 6}, chunk_size=1, ray={"actors": 2, "max_task_retries": 1})
    with pytest.raises(SweepError, match=r"chunk 4 \(episodes 4\.\.4\) did not return within chunk_timeout_s=3 s on 2"):
        _ray_run(config, tmp_path / "o", HangOnce(marks, hang_episode=4, always=True), chunk_timeout_s=3.0)
    assert len(list(marks.glob("start-4-*"))) == 2
    with SweepStore(tmp_path / "o", make_plan(config)) as store:
        assert 4 not in store.done and {0, 1, 2, 3} <= store.done


@pytest.mark.slow
def test_actor_with_other_versions_is_refused_naming_them(local_ray, tmp_path, monkeypatch):
    real = ray_backend.driver_environment()
    monkeypatch.setattr(ray_backend, "driver_environment", lambda: {**real, "jax": "0.0.1"})
    config = cfg(backend="ray", seeds={"count": 2}, chunk_size=1, ray={"actors": 1})
    with pytest.raises(SweepError) as err:
        _ray_run(config, tmp_path / "o", fake_rows)
    msg = str(err.value)
    assert f"runs jax {real['jax']}; the driver runs jax 0.0.1" in msg and "docs/ray.md" in msg
    assert "mcengine" not in msg.split(";")[0]
    assert not list((tmp_path / "o").glob("part-*"))


@pytest.mark.slow
def test_parts_as_bytes_equal_parts_written_by_the_actors(local_ray, tmp_path):
    config = cfg(backend="ray", seeds={"count": 5}, chunk_size=2, ray={"actors": 2})
    as_bytes = _ray_run(config, tmp_path / "b", fake_rows, actor_writes=False)
    as_files = _ray_run(config, tmp_path / "f", fake_rows)
    ref = _jax_run(cfg(backend="jax", seeds={"count": 5}, chunk_size=2), tmp_path / "jax")
    pd.testing.assert_frame_equal(as_bytes, ref, check_exact=True)
    pd.testing.assert_frame_equal(as_files, ref, check_exact=True)
    pd.testing.assert_frame_equal(frame(tmp_path / "b"), frame(tmp_path / "jax"), check_exact=True)
    for d in ("b", "f"):
        assert "complete" in verify_dataset(tmp_path / d)
