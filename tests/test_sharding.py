"""The batch axis sharded over several local devices gives the rows of one device.

Runs in a subprocess with 4 forced host CPU devices (XLA_FLAGS must be set before JAX
starts). Tolerance: the chunk-size tolerance, 1e-12 relative (XLA's reduction order
depends on the per-device batch shape); statuses identical.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from mcengine.episode import EpisodeSpec
    from mcengine.rollout import run_episodes
    from mcengine.params import Params
    assert jax.local_device_count() == 4, jax.local_devices()
    short = {"duration_s": 0.4, "task": {"free_window_s": [0.1, 0.4]}, "sensor": {"noise_um": 8.0}}
    pts = [Params.model_validate(short),
           Params.model_validate({**short, "plant": {"mass_ratio": 0.5}}),  # fails: qp_infeasible
           Params.model_validate({**short, "plant": {"mass_ratio": 1.3}})]
    # 7 episodes: padded to 8 on 4 devices.
    specs = [EpisodeSpec(i, c, s, p) for i, (c, s, p) in enumerate(
        [("full", 0, pts[0]), ("neither", 1, pts[0]), ("full", 2, pts[1]), ("preview_only", 3, pts[2]),
         ("full", 4, pts[2]), ("offset_free_only", 5, pts[0]), ("full", 6, pts[1])])]
    out = {str(d): run_episodes(specs, "jax", d) for d in (1, "all")}
    json.dump(out, sys.stdout)
""")


@pytest.fixture(scope="module")
def rows():
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_sharded_rows_equal_one_device(rows):
    n = "all"
    one, many = rows["1"], rows[n]
    assert len(one) == len(many) == 7  # the padding episode is dropped
    assert [r["status"] for r in one] == [r["status"] for r in many]
    assert "qp_infeasible" in {r["status"] for r in one} and "ok" in {r["status"] for r in one}
    for a, b in zip(one, many):
        assert a["t_fail_s"] == b["t_fail_s"] or (a["t_fail_s"] != a["t_fail_s"] and b["t_fail_s"] != b["t_fail_s"])
        for k, v in a.items():
            if isinstance(v, float) and v == v and k != "t_fail_s":
                assert b[k] == pytest.approx(v, rel=1e-12, abs=1e-12), (n, k)
