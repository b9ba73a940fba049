"""``mcengine bench --workload timing`` end to end at a tiny size (issue 10 part 4).

No timed assertions: the test checks the workload's bookkeeping (samples = QPs x
repetitions, order statistics consistent, the warm-started re-solve of a recorded
sequence reproduces the episode's own answers exactly, the ADMM solves of the nominal
QPs are usable) and that the JSON and the table carry the paper's numbers and the machine.
"""

from __future__ import annotations

import json

from mcengine.bench import qp_timing as bench_timing
from mcengine.bench import throughput as bench


def test_timing_workload_end_to_end(tmp_path, capsys):
    out_json = tmp_path / "timing.json"
    rc = bench.main(sizes="2", duration_s=0.04, workload="timing", reps=2, qps=5, json_out=str(out_json))
    assert rc == 0
    printed = capsys.readouterr().out
    out = json.loads(out_json.read_text())
    assert out["machine"]["cpu_count"] >= 1 and out["machine"]["cpu_model"]
    assert len(out["machine"]["loadavg_1_5_15"]) == 3
    for which, (ctrl, dof) in bench_timing.QPS.items():
        o = out["osqp"][which]
        assert o["controller"] == ctrl and o["episode_status"] == "ok"
        assert o["n_qp"] == 40 and o["reps"] == 2
        assert o["n_var"] == 25 * dof  # horizon 25, one input per axis
        for clock in ("osqp_solve_time", "wall"):
            s = o[clock]
            assert s["samples"] == 80
            assert 0 < s["median_us"] <= s["p95_us"] <= s["max_us"] and s["mean_us"] <= s["max_us"]
        assert o["wall"]["mean_us"] >= o["osqp_solve_time"]["mean_us"]  # the call includes the solve
        assert o["max_abs_dx_vs_recorded"] == 0.0  # same sequence, same warm starts: same answers
        assert list(o["paper_mean_p95_max_us"]) == list(bench_timing.PAPER_US[which])
        rows = out["admm"][which]
        assert [(r["batch"], r["mode"]) for r in rows] == [(2, "admm"), (2, "shortcut")] and all(
            r["n_qp"] == 5 for r in rows
        )
        for r in rows:
            assert r["usable_fraction"] == 1.0 and r["per_qp_us_min"] > 0 and r["iters"] == 50
            assert r["per_qp_us_min"] <= r["per_qp_us_median"]
    assert "45.8 / 51.7 / 201" in printed and "209.4 / 368.5 / 1626.5" in printed
    assert out["machine"]["cpu_model"] in printed
