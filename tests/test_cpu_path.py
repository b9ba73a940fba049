"""The fast CPU reference loop (mcengine.rollout.cpu) runs the shared tick exactly.

``_plain_episode`` below is the straightforward loop: ``jax.jit`` of ``tick.pre`` and
``tick.post`` on pytrees, ``vmap``-ed over ``cpu.WIDTH`` copies of the episode (the
fast path always runs that many slots), :class:`CPlant` read/step,
:class:`OSQPSolver`. The fast path (AOT executables, packed vectors, unrolled
threefry, episodes in lockstep) must give the same trace bit for bit, on a QP
structure, on a structure without QP (one call per tick) and on an episode that ends at
its first tick, and an episode's row must not depend on the episodes it runs with.
"""

import json
import math

import jax
import numpy as np
import pytest

from mcengine.bench import throughput as bench
from mcengine.bench.timing import GroupTiming
from mcengine.params import ControllerParams, Params
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.rollout import cpu, tick

FIELDS = ("p", "v", "s", "sdot", "qfrc", "u", "d_hat", "slack", "fallback", "f_hat")


def _plain_episode(params, controller, seed):
    ep = cpu._Episode.start(params, controller, seed)  # structure, constants, initial state, plant
    S, plant, ((cc, ec), ts) = ep.st, ep.plant, ep.layout.value
    W = cpu.WIDTH

    def wide(tree):  # W copies along a new leading axis
        return jax.tree.map(lambda a: np.stack([np.asarray(a)] * W), tree)

    def first(tree):
        return jax.tree.map(lambda a: np.asarray(a)[0], tree)

    pre = jax.jit(jax.vmap(lambda cc, ec, ts, rd, k: tick.pre(S, cc, ec, ts, rd, k)[:3], in_axes=(0, 0, 0, 0, None)))
    post = jax.jit(
        jax.vmap(
            lambda cc, ec, ts, ud, x, usable, k: tick.post(S, cc, ec, ts, ud, x, usable, k),
            in_axes=(0, 0, 0, 0, 0, 0, None),
        )
    )
    cc, ec, ts = wide(cc), wide(ec), wide(ts)
    solver = OSQPSolver(S.qp.P, S.qp.A, params.controller.osqp_eps) if S.qp is not None else None
    tr = {f: [] for f in FIELDS}
    for k in range(tick.n_steps(params)):
        p, v, s, sdot, bad = plant.read()
        ts, qp, ud = pre(cc, ec, ts, wide(tick.Reading(p, v, s, sdot, bad)), k)
        if int(first(ts).status) != tick.STATUS_OK:
            break
        x, usable = None, True
        if solver is not None:
            qp = first(qp)
            sol, usable = solver.solve(qp.q, qp.l, qp.u)
            x = wide(sol.x)
        ts, u_cmd, servo, aux = first(post(cc, ec, ts, ud, x, wide(usable), k))
        if int(ts.status) != tick.STATUS_OK:
            break
        ts = wide(ts)
        plant.step(u_cmd, servo)
        for f, val in zip(
            FIELDS, (p, v, s, sdot, plant.tip_force(), u_cmd, aux.d_hat, aux.slack, aux.fallback, aux.f_hat)
        ):
            tr[f].append(np.asarray(val))
    ts = first(ts)
    return tick.STATUS_NAMES[int(ts.status)], float(ts.t_fail), {f: np.array(v) for f, v in tr.items()}


def _assert_same(params, controller, seed=0, on_qp=None):
    status, t_fail, ref = _plain_episode(params, controller, seed)
    row = cpu.run_episode(params, controller, seed, record=True, on_qp=on_qp)
    assert row["status"] == status
    np.testing.assert_array_equal(row["t_fail_s"], t_fail)
    assert row["steps"] == len(ref["p"])
    for f in FIELDS:
        got = row["trace"][f].reshape(ref[f].shape)
        np.testing.assert_array_equal(got, ref[f], err_msg=f"{controller}: {f}")
    return row


def test_qp_structure_bit_identical_to_plain_loop():
    seen = []
    row = _assert_same(
        Params.model_validate({"duration_s": 0.4}),
        "full",
        on_qp=lambda k, qp, x: seen.append((k, [np.array(v) for v in qp], np.array(x))),
    )
    assert row["status"] == "ok" and row["steps"] == 400 and row["solve_mean_us"] > 0
    assert [k for k, _, _ in seen] == list(range(400))
    (_, (q, lo, hi), x), n = seen[-1], 25  # 1-DOF MPC: n = 25 moves, 2n rows
    assert q.shape == (n,) and lo.shape == hi.shape == (2 * n,) and x.shape == (n,)
    assert np.all(lo <= hi) and np.any(q != 0)


def test_no_qp_structure_bit_identical_and_first_tick_failure():
    row = _assert_same(Params.model_validate({"duration_s": 0.4}), "lab_pd")
    assert row["status"] == "ok" and np.isnan(row["solve_mean_us"])
    # A start gap beyond the divergence limit ends the episode in its first pre.
    far = Params.model_validate({"duration_s": 0.4, "task": {"start_gap_mm": 60.0}})
    row = _assert_same(far, "lab_pd")
    assert row["status"] == "diverged" and row["steps"] == 0 and row["t_fail_s"] == 0.0


def _without_timing(row):
    return {k: v for k, v in row.items() if not k.startswith("solve_") and k != "trace"}


@pytest.mark.parametrize("controller", ["full", "lab_pd"])
def test_an_episode_row_does_not_depend_on_its_lockstep_group(controller):
    """Alone, in a group of several (other seeds, an off-nominal point, one that diverges at
    once) and in a group longer than ``WIDTH`` (two passes): the same rows and traces, bit
    for bit, in the order given."""
    p = Params.model_validate({"duration_s": 0.3})
    heavy = p.model_copy(update={"plant": p.plant.model_copy(update={"mass_ratio": 1.5})})
    far = Params.model_validate({"duration_s": 0.3, "task": {"start_gap_mm": 60.0}})
    items = [(p, controller, 0), (heavy, controller, 1), (far, controller, 2)] + [
        (p, controller, s) for s in range(3, 3 + cpu.WIDTH)
    ]
    together = cpu.run_cpu(items, record=True)
    alone = [cpu.run_episode(*it, record=True) for it in (items[0], items[1], items[2], items[-1])]
    for a, b in zip([together[0], together[1], together[2], together[-1]], alone):
        np.testing.assert_equal(_without_timing(a), _without_timing(b))  # NaN == NaN here
        for f in FIELDS:
            np.testing.assert_array_equal(a["trace"][f], b["trace"][f], err_msg=f)
    assert [r["status"] for r in together[:3]] == ["ok", "ok", "diverged"]
    assert len({r["rms_e_free_um"] for r in together if r["status"] == "ok"}) == len(items) - 1


def test_repack_writes_the_changed_leaves_and_equals_a_fresh_ravel():
    from jax.flatten_util import ravel_pytree

    state = {"a": np.arange(3.0), "b": np.array([True, False]), "c": np.array(7, np.int32), "d": np.ones((2, 2))}
    flat, unravel = ravel_pytree(state)

    def step(flat):
        ts = unravel(flat)
        new = dict(ts, a=ts["a"] * 2.0, c=ts["c"] + 1)  # b and d pass through
        return cpu._repack(flat, ts, new), ravel_pytree(new)[0]

    lowered = jax.jit(step).lower(flat)
    repacked, fresh = lowered.compile()(flat)
    np.testing.assert_array_equal(repacked, fresh)
    np.testing.assert_array_equal(unravel(repacked)["a"], [0.0, 2.0, 4.0])
    assert lowered.as_text().count("dynamic_update_slice") == 2  # a and c only

    def reshaped(flat):  # a leaf that changes shape: a fresh ravel, not a write in place
        ts = unravel(flat)
        return cpu._repack(flat, ts, dict(ts, a=ts["a"][:2]))

    assert jax.jit(reshaped)(flat).shape == (flat.shape[0] - 1,)


def test_unrolled_threefry_draws_are_bit_identical_and_scoped():
    def draws(key, k):
        return jax.random.normal(jax.random.fold_in(key, k), (3,))

    key = jax.random.PRNGKey(7)
    # A fresh function object for each lowering (as each compiled tick is): jit caches
    # the lowering of one function object. The nested random jits were lowered rolled
    # first, as in a process where the batched path ran before.
    plain = jax.jit(lambda key, k: draws(key, k)).lower(key, 5)
    with cpu._unrolled_threefry():
        unrolled = jax.jit(lambda key, k: draws(key, k)).lower(key, 5)
    after = jax.jit(lambda key, k: draws(key, k)).lower(key, 5)
    assert "while" in plain.as_text() and "while" in after.as_text()
    assert "while" not in unrolled.as_text()
    np.testing.assert_array_equal(unrolled.compile()(key, 5), plain.compile()(key, 5))


def test_bench_sizes_zero_runs_the_cpu_path_only(monkeypatch, tmp_path):
    monkeypatch.setattr(bench, "bench_jax", lambda *a: pytest.fail("JAX path ran for --sizes 0"))
    fake = {
        "backend": "cpu",
        "episodes": 1,
        "compile_s": 1.0,
        "run_s": 1.0,
        "episodes_per_s": 1.0,
        "steps_per_s": 1e3,
        "ok": 1,
        "osqp_solve_mean_us": 50.0,
        "mj_step_us": 3.0,
        "tick_us": 120.0,
        "tick_us_alone": 400.0,
        "setup_s": 0.0,
        "end_to_end_episodes_per_s": 0.5,
    }
    monkeypatch.setattr(bench, "bench_cpu", lambda *a: dict(fake))
    assert bench.main(sizes="0", cpu_episodes=1, duration_s=0.1, json_out=str(tmp_path / "b.json")) == 0
    assert [r["backend"] for r in bench.run([], 1, 0.1)["results"]] == ["cpu"]
    assert "2.4x OSQP" in bench.format_table(bench.run([], 1, 0.1))


def test_bench_reports_device_count_and_per_device_throughput(monkeypatch):
    """bench_jax's row carries the local device count and steps/s per device, and the
    table prints them when there are several (one device: no extra column)."""
    import jax

    captured = {}

    def fake_group(group):
        captured["n"] = len(group)
        return GroupTiming(0.1, 0.2, 2.0, [{"status": "ok", "admm_fraction": 0.25}] * len(group))

    monkeypatch.setattr(bench, "time_group", fake_group)
    monkeypatch.setattr(jax, "local_device_count", lambda: 4)
    pts = bench.workload_params("lab_pd", 0.1, None)
    r = bench.bench_jax("lab_pd", 8, pts)
    assert r["devices"] == 4 and r["steps_per_s"] == pytest.approx(8 * 100 / 2.0)
    assert r["steps_per_s_per_device"] == pytest.approx(r["steps_per_s"] / 4)
    out = {
        "workload": "lab_pd",
        "duration_s": 0.1,
        "admm_iters": 50,
        "dtype": "float64",
        "qp_shortcut": True,
        "device": bench.device_info(),
        "results": [{**r, "speedup_vs_cpu": None}],
    }
    assert "(4 devices, 100 steps/s each)" in bench.format_table(out)
    out["results"][0]["devices"] = 1
    assert "devices" not in bench.format_table(out).splitlines()[-1]


def _fake_groups(monkeypatch, run_s, share=lambda group: 0.0):
    """Replace ``bench.time_group``: a group "runs" ``run_s(group)`` seconds (no set-up or
    compile) and gives ok rows with the ADMM share ``share(group)``."""

    def fake_group(group):
        return GroupTiming(0.0, 0.0, run_s(group), [{"status": "ok", "admm_fraction": share(group)}] * len(group))

    monkeypatch.setattr(bench, "time_group", fake_group)


def test_bench_compares_several_runs_in_one_process(monkeypatch, tmp_path, capsys):
    """``--workload ablation,lab_pd --active-rounds 4,0``: three runs in this process (lab_pd
    once), each with its own settings, and their run-time ratios to the last."""
    seen = []

    def run_s(group):
        c = group[0].params.controller
        seen.append((group[0].controller, c.qp_active_set_rounds))
        return 1.0 if group[0].controller == "lab_pd" else (2.0 if c.qp_active_set_rounds else 4.0)

    _fake_groups(monkeypatch, run_s)
    path = tmp_path / "b.json"
    assert (
        bench.main(
            sizes="8",
            cpu_episodes=0,
            duration_s=0.1,
            workload="ablation,lab_pd",
            active_rounds="4,0",
            json_out=str(path),
        )
        == 0
    )
    runs = json.loads(path.read_text())["runs"]
    assert [r["qp_active_set_rounds"] for r in runs] == [4, 0, ControllerParams().qp_active_set_rounds]
    assert runs[2]["workload"].startswith("lab_pd")
    assert {r for _, r in seen if _ != "lab_pd"} == {4, 0}
    out = capsys.readouterr().out
    assert "ablation (active set x4) 2.00 (2.00x), ablation (active set x0) 4.00 (4.00x), lab_pd 1.00 (1.00x)" in out
    with pytest.raises(SystemExit, match="active-rounds"):
        bench.main(sizes="8", cpu_episodes=0, workload="ablation", active_rounds="4,x", json_out=None)
    with pytest.raises(SystemExit, match="several workloads"):
        bench.main(sizes="8", cpu_episodes=0, workload="ablation,timing", json_out=None)


def test_bench_compares_admm_buffers(monkeypatch, tmp_path, capsys):
    """``--admm-buffer 0.25,1``: one run per buffer, each group prepared with it, labelled by it."""
    seen = []

    def run_s(group):
        seen.append(group[0].params.controller.admm_buffer)
        return 3.0 if seen[-1] < 1 else 1.5

    _fake_groups(monkeypatch, run_s)
    path = tmp_path / "b.json"
    assert (
        bench.main(
            sizes="8", cpu_episodes=0, duration_s=0.1, workload="ablation", admm_buffer="0.25,1", json_out=str(path)
        )
        == 0
    )
    runs = json.loads(path.read_text())["runs"]
    assert [r["admm_buffer"] for r in runs] == [0.25, 1.0] and set(seen) == {0.25, 1.0}
    rounds = ControllerParams().qp_active_set_rounds
    assert (
        f"buffer 0.25) 3.00 (2.00x), ablation (active set x{rounds}, buffer 1) 1.50 (1.00x)" in capsys.readouterr().out
    )
    for bad in ("0", "1.5", "x"):
        with pytest.raises(SystemExit, match="admm-buffer"):
            bench.main(sizes="8", cpu_episodes=0, workload="ablation", admm_buffer=bad, json_out=None)


def test_bench_reports_each_structure_groups_run_time(monkeypatch, tmp_path, capsys):
    """``--workload noise,lab_pd3``: the 3-DOF run's three structure groups each get their run
    time and ADMM share (JSON and table); the no-QP 3-DOF baseline runs once, without rounds."""
    times = {"no_row": 1.0, "coupled_hard": 5.0, "coupled_soft": 6.0, "lab_pd_3axis": 0.5}

    _fake_groups(
        monkeypatch,
        lambda group: times[group[0].controller],
        lambda group: math.nan if group[0].controller == "lab_pd_3axis" else 0.125,
    )
    path = tmp_path / "b.json"
    assert (
        bench.main(
            sizes="30", cpu_episodes=0, duration_s=0.1, workload="noise,lab_pd3", active_rounds="4", json_out=str(path)
        )
        == 0
    )
    noise, pd3 = json.loads(path.read_text())["runs"]
    assert [(g["controller"], g["run_s"]) for g in noise["results"][0]["groups"]] == [
        ("no_row", 1.0),
        ("coupled_hard", 5.0),
        ("coupled_soft", 6.0),
    ]
    assert noise["results"][0]["run_s"] == 12.0 and pd3["results"][0]["run_s"] == 0.5
    out = capsys.readouterr().out
    assert "no_row 1.00 (0.125), coupled_hard 5.00 (0.125), coupled_soft 6.00 (0.125)" in out
    assert "noise (active set x4) 12.00 (24.00x), lab_pd3 0.50 (1.00x)" in out


def test_bench_solver_runs_the_mpc_closed_form_beside_the_qp(monkeypatch, tmp_path, capsys):
    """``--solver admm,unconstrained``: the ablation once with each JAX solver (the controller
    setting reaches the groups), lab_pd once; a wrong name is refused before any run."""
    seen = []

    def run_s(group):
        c = group[0].params.controller
        seen.append((group[0].controller, c.solver))
        return {"admm": 3.0, "unconstrained": 2.0, None: 1.0}[c.solver]

    _fake_groups(monkeypatch, run_s)
    path = tmp_path / "b.json"
    assert (
        bench.main(
            sizes="8",
            cpu_episodes=0,
            duration_s=0.1,
            workload="ablation,lab_pd",
            solver="admm,unconstrained",
            json_out=str(path),
        )
        == 0
    )
    assert [r["solver"] for r in json.loads(path.read_text())["runs"]] == ["admm", "unconstrained", "admm"]
    assert {v for c, v in seen if c != "lab_pd"} == {"admm", "unconstrained"} and ("lab_pd", None) in seen
    out = capsys.readouterr().out
    assert "MPC closed form -H^-1 q, no constraints" in out
    rounds = ControllerParams().qp_active_set_rounds
    assert (
        f"ablation (active set x{rounds}) 3.00 (3.00x), ablation (closed form, no constraints) 2.00 (2.00x), "
        "lab_pd 1.00 (1.00x)"
    ) in out
    with pytest.raises(SystemExit, match="--solver"):
        bench.main(sizes="8", cpu_episodes=0, workload="ablation", solver="osqp", json_out=None)
