"""backend: ray losing a whole node mid-sweep (``ray.cluster_utils.Cluster``: several raylets on
this machine). The head node has no CPUs, so the actors live on the three 1-CPU worker nodes;
the node of the first chunk to start is removed while its chunk runs. Ray restarts that actor
on the spare node and re-runs its chunks: the sweep completes with every chunk exactly once and
the rows of a jax sweep. Slow (four raylets): ``python -m pytest -q -m slow tests/test_ray_nodes.py``.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from mcengine.results.store import MANIFEST_NAME, read_metadata, verify_dataset
from mcengine.studies.sweep import run_sweep

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_ray import cfg, fake_rows  # noqa: E402
from test_ray_faults import _jax_run  # noqa: E402

pytest.importorskip("ray")


class NodeMarks:
    """fake_rows after a marker ``start-<episode>-<pid>-<node id>-<ns>`` and a pause."""

    def __init__(self, marks: Path, delay_s: float):
        self.marks, self.delay_s = str(marks), delay_s

    def __call__(self, specs, backend):
        import ray

        node = ray.get_runtime_context().get_node_id()
        Path(self.marks, f"start-{specs[0].episode_id}-{os.getpid()}-{node}-{time.monotonic_ns()}").touch()
        time.sleep(self.delay_s)
        return fake_rows(specs, backend)


@pytest.fixture
def nodes():
    import ray
    from ray.cluster_utils import Cluster

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.cloudpickle.register_pickle_by_value(sys.modules["test_ray"])
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        for _ in range(3):
            c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


@pytest.mark.slow
def test_node_removed_mid_chunk_sweep_completes_exactly_once(nodes, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    config = cfg(backend="ray", seeds={"count": 8}, chunk_size=1, ray={"actors": 2, "address": nodes.address})
    removed: list[tuple[int, str]] = []

    def remover():
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            started = sorted(marks.glob("start-*"))
            if started:
                _, episode, _, node_id, _ = started[0].name.split("-")
                for node in nodes.list_all_nodes():
                    if node.node_id == node_id:
                        nodes.remove_node(node, allow_graceful=False)  # its raylet and workers, at once
                        removed.append((int(episode), node_id))
                        return
            time.sleep(0.02)

    t = threading.Thread(target=remover, daemon=True)
    t.start()
    df = run_sweep(config, tmp_path / "ray", quiet=True, print_summary=False, runner=NodeMarks(marks, 1.0))
    t.join(timeout=5)
    assert removed, "no chunk started on a worker node"
    episode, node_id = removed[0]
    ref = _jax_run(cfg(backend="jax", seeds={"count": 8}, chunk_size=1), tmp_path / "jax")
    pd.testing.assert_frame_equal(df, ref, check_exact=True)  # every chunk once, the jax path's rows
    assert len(list(marks.glob(f"start-{episode}-*"))) >= 2, "the lost node's chunk was not run again"
    nodes_used = {read_metadata(p)["provenance"]["worker"]["node_id"] for p in (tmp_path / "ray").glob("part-*")}
    rerun = read_metadata(tmp_path / "ray" / f"part-{episode:05d}.parquet")["provenance"]["worker"]
    assert rerun["node_id"] != node_id  # committed from the node it moved to
    assert len(nodes_used) >= 2
    manifest = json.loads((tmp_path / "ray" / MANIFEST_NAME).read_text())
    assert manifest["complete"] and manifest["completed_chunks"] == list(range(8))
    assert "complete" in verify_dataset(tmp_path / "ray")
