"""Boundary search by batched k-section (issue 12 part 3): convergence, round counts,
no-flip, metric thresholds, grids, seed rules, bad input (exit 2, nothing written)."""

from __future__ import annotations

import math
import textwrap

import pandas as pd
import pytest
from typer.testing import CliRunner

import mcengine.rollout
from mcengine.cli import app
from mcengine.config.load import load_config
from mcengine.config.schema import ConfigError, parse_condition
from mcengine.studies import boundary as bnd
from mcengine.studies.boundary import Bracket, advance, points, run_boundary, start

BASE = """\
study: bt
controllers: [preview_mpc]
boundary:
  parameter: plant.mass_ratio
  bracket: [0.3, 0.8]
  condition: status != ok
  tol: 1.0e-4
  k: 8
seeds: {start: 0, count: 1}
backend: cpu
"""

TRUE_X = 0.5123


def _cfg(tmp_path, text=BASE, overrides=(), name="c.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return load_config(p, list(overrides))


class FakeRunner:
    """status != ok iff mass_ratio < boundary(point, seed); rms_e_contact_um = 100 x."""

    def __init__(self, edge=lambda point, seed: TRUE_X):
        self.edge = edge
        self.calls: list[int] = []

    def __call__(self, specs, backend):
        self.calls.append(len(specs))
        rows = []
        for s in specs:
            x = s.params.plant.mass_ratio
            assert s.point["plant.mass_ratio"] == x
            bad = x < self.edge(s.point, s.seed)
            rows.append(
                {
                    "status": "qp_infeasible" if bad else "ok",
                    "t_fail_s": 0.1 if bad else math.nan,
                    "rms_e_contact_um": math.nan if bad else 100.0 * x,
                    "steps": 1,
                }
            )
        return rows


def _rounds(width, tol, k):
    """The smallest r with width / (k+1)^r < tol."""
    r = 0
    while width / (k + 1) ** r >= tol:
        r += 1
    return r


# --------------------------------------------------------------------------- pure functions


def test_points_and_advance_keep_first_change_from_lower_end():
    b = start(1, (0.0, 1.0))[0]
    assert points(b, 3) == (0.0, 1.0)
    b = advance(b, (0.0, 1.0), (True, False), 2, tol=1e-3, max_rounds=10)
    assert b.state == bnd.OPEN and (b.c_lo, b.c_hi) == (True, False)
    assert points(b, 3) == pytest.approx((0.25, 0.5, 0.75))
    # Two flips inside (T F T F at the interior): the first change from lo is kept.
    b2 = advance(b, (0.25, 0.5, 0.75), (False, True, False), 3, tol=1e-3, max_rounds=10)
    assert (b2.lo, b2.hi, b2.c_lo, b2.c_hi, b2.rounds, b2.episodes) == (0.0, 0.25, True, False, 1, 5)
    b3 = advance(b, (0.25, 0.5, 0.75), (True, True, True), 3, tol=1e-3, max_rounds=10)
    assert (b3.lo, b3.hi) == (0.75, 1.0)
    # Narrower than tol closes it; so does max_rounds.
    assert advance(b, (0.25, 0.5, 0.75), (True, False, False), 3, tol=0.3, max_rounds=10).state == bnd.CONVERGED
    assert advance(b, (0.25, 0.5, 0.75), (True, False, False), 3, tol=1e-3, max_rounds=1).state == bnd.MAX_ROUNDS
    with pytest.raises(ValueError):
        advance(b2.__class__(0, 1, True, True, state=bnd.NO_FLIP), (), (), 0, 1e-3, 10)


def test_no_flip_closes_at_round_zero():
    b = advance(Bracket(0.0, 1.0), (0.0, 1.0), (False, False), 2, 1e-3, 10)
    assert b.state == bnd.NO_FLIP and not b.found and points(b, 4) == ()


def test_condition_parser():
    c = parse_condition("  rms_e_contact_um>=20.5 ")
    assert (c.lhs, c.op, c.rhs) == ("rms_e_contact_um", ">=", 20.5)
    assert str(parse_condition("status != ok")) == "status != ok"
    for bad in ("status > ok", "status != fine", "rms_e_contact_um == 3", "rms > abc", "x > nan", "status", ""):
        with pytest.raises(ValueError):
            parse_condition(bad)


def test_seed_rules():
    cond = parse_condition("status != ok")
    rows = [{"status": "ok"}, {"status": "diverged"}]
    assert bnd.holds(cond, rows, "any") and not bnd.holds(cond, rows, "all")
    m = parse_condition("rms_e_contact_um > 20")
    assert bnd.episode_holds(m, {"status": "qp_infeasible", "rms_e_contact_um": math.nan}, on_fail=True)
    assert not bnd.episode_holds(m, {"status": "qp_infeasible", "rms_e_contact_um": math.nan}, on_fail=False)
    assert not bnd.episode_holds(m, {"status": "ok", "rms_e_contact_um": 20.0})
    with pytest.raises(bnd.BoundaryError, match="NaN"):
        bnd.episode_holds(m, {"status": "ok", "rms_e_contact_um": math.nan})


# --------------------------------------------------------------------------- driver with a fake runner


@pytest.mark.parametrize("k", [1, 3, 8])
def test_converges_within_tol_in_log_rounds(tmp_path, k):
    cfg = _cfg(tmp_path, overrides=[f"boundary.k={k}"])
    fake = FakeRunner()
    df = run_boundary(cfg, tmp_path / "out", runner=fake, quiet=True, print_summary=False)
    (row,) = df.to_dict("records")
    assert row["found"] and row["converged"] and row["note"] == ""
    assert row["lo"] <= TRUE_X <= row["hi"] and row["hi"] - row["lo"] < 1e-4
    assert abs(row["boundary"] - TRUE_X) < 1e-4
    assert row["holds_lo"] is True and row["holds_hi"] is False
    r = _rounds(0.5, 1e-4, k)
    assert row["rounds"] == r
    assert math.ceil(math.log(0.5 / 1e-4) / math.log(k + 1)) == r  # the docstring's closed form
    assert fake.calls == [2] + [k] * r  # round 0 + one batched call per round
    assert row["episodes"] == 2 + k * r
    back = pd.read_parquet(tmp_path / "out" / "boundary.parquet")
    pd.testing.assert_frame_equal(back, df)
    assert back.attrs["mcengine.config"]["boundary"]["k"] == k
    assert back.attrs["mcengine.provenance"]["backend"] == "cpu"
    assert back.attrs["mcengine.config"]["controller"]["f_max_mN"] == math.inf
    eps = pd.read_parquet(tmp_path / "out" / "boundary_episodes.parquet")
    assert len(eps) == row["episodes"] and sorted(eps["round"].unique()) == list(range(r + 1))
    assert not list((tmp_path / "out").glob(".tmp-*"))


def test_no_flip_reports_and_stops(tmp_path):
    cfg = _cfg(tmp_path, overrides=["boundary.bracket=[0.6, 0.8]"])
    fake = FakeRunner()
    (row,) = run_boundary(cfg, tmp_path / "o", runner=fake, quiet=True, print_summary=False).to_dict("records")
    assert not row["found"] and math.isnan(row["boundary"]) and row["rounds"] == 0 and row["episodes"] == 2
    assert "false at both ends" in row["note"] and fake.calls == [2]
    assert (row["lo"], row["hi"]) == (0.6, 0.8)


def test_metric_threshold_condition(tmp_path):
    # rms = 100 x on ok episodes (x >= 0.5123), so `rms_e_contact_um > 60` flips at x = 0.6 when
    # failed episodes (x < 0.5123) count as not holding (on_fail: false) ...
    cfg = _cfg(
        tmp_path, overrides=["boundary.condition=rms_e_contact_um > 60", "boundary.tol=1e-6", "boundary.on_fail=false"]
    )
    (row,) = run_boundary(cfg, tmp_path / "o", runner=FakeRunner(), quiet=True, print_summary=False).to_dict("records")
    assert row["found"] and row["lo"] <= 0.6 <= row["hi"] and row["hi"] - row["lo"] < 1e-6
    assert row["holds_lo"] is False and row["holds_hi"] is True and row["condition"] == "rms_e_contact_um > 60"
    # ... and `<= 60` flips there too when they count as holding (the default)
    cfg = _cfg(tmp_path, overrides=["boundary.condition=rms_e_contact_um <= 60"])
    (row,) = run_boundary(cfg, tmp_path / "o2", runner=FakeRunner(), quiet=True, print_summary=False).to_dict("records")
    assert row["found"] and row["lo"] <= 0.6 <= row["hi"] and row["holds_lo"] is True
    # `> 60` with failures holding is true at both ends: no flip, nothing bisected.
    cfg = _cfg(tmp_path, overrides=["boundary.condition=rms_e_contact_um > 60"])
    fake = FakeRunner()
    (row,) = run_boundary(cfg, tmp_path / "o3", runner=fake, quiet=True, print_summary=False).to_dict("records")
    assert not row["found"] and "true at both ends" in row["note"] and fake.calls == [2]


def test_grid_over_second_parameter_one_call_per_round(tmp_path):
    text = BASE + "grid: {sensor.latency_ms: [10, 15, 20, 25]}\ncontrollers: [preview_mpc, offset_free_only]\n"
    text = text.replace("controllers: [preview_mpc]\n", "")
    cfg = _cfg(tmp_path, text)
    edge = lambda point, seed: 0.45 + 0.004 * point["sensor.latency_ms"]  # noqa: E731
    fake = FakeRunner(edge)
    df = run_boundary(cfg, tmp_path / "o", runner=fake, quiet=True, print_summary=False)
    assert list(df["sensor.latency_ms"]) == [10.0, 15.0, 20.0, 25.0] * 2
    assert list(df["controller"]) == ["preview_mpc"] * 4 + ["offset_free_only"] * 4
    for row in df.to_dict("records"):
        true = 0.45 + 0.004 * row["sensor.latency_ms"]
        assert row["found"] and row["lo"] <= true <= row["hi"] and row["hi"] - row["lo"] < 1e-4
    r = _rounds(0.5, 1e-4, 8)
    assert fake.calls == [2 * 8] + [8 * 8] * r  # every open bracket in each round's one call


def test_grid_mixed_no_flip_and_seed_rule(tmp_path):
    text = BASE + "grid: {sensor.noise_um: [1, 9]}\n"
    text = text.replace("count: 1", "count: 2")
    # noise 9: seed 1 fails below 0.55, seed 0 below 0.5; noise 1: never fails in the bracket.
    edge = lambda point, seed: 0.0 if point["sensor.noise_um"] == 1 else (0.5 if seed == 0 else 0.55)  # noqa: E731
    for rule, want in (("any", 0.55), ("all", 0.5)):
        fake = FakeRunner(edge)
        cfg = _cfg(tmp_path, text, [f"boundary.seeds_rule={rule}"])
        df = run_boundary(cfg, tmp_path / rule, runner=fake, quiet=True, print_summary=False)
        quiet_pt, noisy = df.to_dict("records")
        assert not quiet_pt["found"] and quiet_pt["episodes"] == 4
        assert noisy["found"] and abs(noisy["boundary"] - want) < 1e-4
        assert noisy["episodes"] == 2 * (2 + 8 * noisy["rounds"])
        assert fake.calls[0] == 2 * 2 * 2 and set(fake.calls[1:]) == {8 * 2}


def test_jax_rounds_padded_to_one_batch_size(tmp_path):
    text = BASE.replace("backend: cpu", "backend: jax") + "grid: {sensor.noise_um: [1, 9]}\n"
    edge = lambda point, seed: 0.0 if point["sensor.noise_um"] == 1 else TRUE_X  # noqa: E731
    fake = FakeRunner(edge)
    df = run_boundary(_cfg(tmp_path, text), tmp_path / "o", runner=fake, quiet=True, print_summary=False)
    r = _rounds(0.5, 1e-4, 8)
    assert fake.calls == [2 * 8] * (r + 1)  # one compiled batch size for the whole search
    unpadded = FakeRunner(edge)
    ref = run_boundary(
        _cfg(tmp_path, text), tmp_path / "o2", runner=unpadded, quiet=True, print_summary=False, pad=False
    )
    assert unpadded.calls == [4] + [8] * r
    pd.testing.assert_frame_equal(df.drop(columns="wall_s"), ref.drop(columns="wall_s"))
    assert list(df["episodes"]) == [2, 2 + 8 * r]


def test_max_rounds_noted(tmp_path):
    cfg = _cfg(tmp_path, overrides=["boundary.max_rounds=2"])
    (row,) = run_boundary(cfg, tmp_path / "o", runner=FakeRunner(), quiet=True, print_summary=False).to_dict("records")
    assert row["found"] and not row["converged"] and row["rounds"] == 2 and "max_rounds" in row["note"]
    assert row["lo"] <= TRUE_X <= row["hi"] and row["hi"] - row["lo"] == pytest.approx(0.5 / 81)


def test_cli_prints_table_and_writes(tmp_path, monkeypatch):
    p = tmp_path / "c.yaml"
    p.write_text(BASE)
    monkeypatch.setattr(mcengine.rollout, "run_episodes", FakeRunner())
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["boundary", str(p), "boundary.tol=1e-3"])
    assert r.exit_code == 0, r.output
    assert "boundary" in r.stdout and "0.512" in r.stdout
    df = pd.read_parquet(tmp_path / "results" / "bt" / "boundary.parquet")
    assert abs(df["boundary"].iloc[0] - TRUE_X) < 1e-3


# --------------------------------------------------------------------------- bad input


@pytest.fixture
def no_compute(monkeypatch):
    def boom(specs, backend="cpu"):
        raise AssertionError("a bad config must not reach the runner")

    monkeypatch.setattr(mcengine.rollout, "run_episodes", boom)


BAD = [
    ("unknown-parameter", ["boundary.parameter=plant.mass_ration"], ["`boundary.parameter`", "plant.mass_ratio"]),
    ("non-numeric", ["boundary.parameter=plant.tip"], ["`boundary.parameter`", "must be a number"]),
    ("integer-key", ["boundary.parameter=controller.horizon"], ["`boundary.parameter`", "integer"]),
    (
        "tick-key",
        ["boundary.parameter=sensor.latency_ms", "boundary.bracket=[10, 20]"],
        ["`boundary.parameter`", "ticks"],
    ),
    (
        "timestep-key",
        ["boundary.parameter=plant.timestep_s", "boundary.bracket=[0.001, 0.005]"],
        ["`boundary.parameter`", "ticks"],
    ),
    ("bracket-decreasing", ["boundary.bracket=[0.8, 0.3]"], ["`boundary.bracket`", "increasing"]),
    ("bracket-equal", ["boundary.bracket=[0.5, 0.5]"], ["`boundary.bracket`", "increasing"]),
    ("bracket-out-of-range", ["boundary.bracket=[-0.1, 0.8]"], ["`boundary.bracket[0]`", "-0.1", "> 0"]),
    (
        "bracket-hi-out-of-range",
        ["boundary.parameter=controller.facet_backoff", "boundary.bracket=[0.5, 1.5]"],
        ["`boundary.bracket[1]`", "<= 1"],
    ),
    ("bracket-one-item", ["boundary.bracket=[0.5]"], ["`boundary.bracket`", "missing"]),
    ("also-grid-axis", ["grid.plant.mass_ratio=[0.5, 0.6]"], ["`grid.plant.mass_ratio`", "boundary parameter"]),
    ("also-zip-axis", ["zip.plant.mass_ratio=[0.5, 0.6]"], ["`zip.plant.mass_ratio`", "boundary parameter"]),
    ("unparsable-condition", ["boundary.condition=status is bad"], ["`boundary.condition`", "cannot parse"]),
    ("status-op", ["boundary.condition=status > ok"], ["`boundary.condition`", "== or !="]),
    ("unknown-status", ["boundary.condition=status != fine"], ["`boundary.condition`", "qp_infeasible"]),
    (
        "unknown-metric",
        ["boundary.condition=rms_e_contactt_um > 20"],
        ["`boundary.condition`", "not a metric of the 1-DOF", "rms_e_contact_um"],
    ),
    (
        "other-dof-metric",
        ["boundary.condition=peak_shear_contact_mm_s > 0.8"],
        ["`boundary.condition`", "1-DOF", "peak_edot_contact_mm_s"],
    ),
    (
        "metric-window-after-end",
        ["boundary.condition=rms_e_contact_um > 20", "duration_s=1"],
        ["`boundary.condition`", "contact window", "duration_s"],
    ),
    ("tol-zero", ["boundary.tol=0"], ["`boundary.tol`", "> 0"]),
    ("tol-negative", ["boundary.tol=-1e-3"], ["`boundary.tol`", "> 0"]),
    ("tol-wider-than-bracket", ["boundary.tol=1"], ["`boundary.tol`", "bracket width"]),
    ("k-zero", ["boundary.k=0"], ["`boundary.k`", ">= 1"]),
    ("k-float", ["boundary.k=2.5"], ["`boundary.k`", "integer"]),
    ("max-rounds-zero", ["boundary.max_rounds=0"], ["`boundary.max_rounds`", ">= 1"]),
    ("seeds-rule", ["boundary.seeds_rule=most"], ["`boundary.seeds_rule`", "any"]),
    ("unknown-key", ["boundary.tolerance=1e-3"], ["`boundary.tolerance`", "unknown key"]),
    ("ray-backend", ["backend=ray"], ["`backend`", "ray"]),
]


@pytest.mark.parametrize("overrides,expected", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_exits_2_names_key_writes_nothing(tmp_path, no_compute, overrides, expected):
    p = tmp_path / "c.yaml"
    p.write_text(BASE)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["boundary", str(p), *overrides, "--out", str(out)])
    assert r.exit_code == 2, r.output
    for s in expected:
        assert s in r.stderr, (s, r.stderr)
    assert not out.exists()


def test_sweep_refuses_boundary_config_and_boundary_needs_section(tmp_path, no_compute):
    p = tmp_path / "c.yaml"
    p.write_text(BASE)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["sweep", str(p), "--out", str(out)])
    assert r.exit_code == 2 and "`boundary`" in r.stderr and "mcengine boundary" in r.stderr
    q = tmp_path / "plain.yaml"
    q.write_text("study: p\ncontrollers: [preview_mpc]\n")
    r = CliRunner().invoke(app, ["boundary", str(q), "--out", str(out)])
    assert r.exit_code == 2 and "`boundary`" in r.stderr and "mcengine sweep" in r.stderr
    f = tmp_path / "afile"
    f.write_text("x")
    r = CliRunner().invoke(app, ["boundary", str(p), "--out", str(f)])
    assert r.exit_code == 2 and "--out" in r.stderr and "not a directory" in r.stderr
    assert not out.exists()


def test_failing_runner_writes_nothing(tmp_path):
    cfg = _cfg(tmp_path)
    calls = []

    def flaky(specs, backend):
        calls.append(len(specs))
        if len(calls) == 3:
            raise RuntimeError("device lost")
        return FakeRunner()(specs, backend)

    with pytest.raises(bnd.BoundaryError, match="round 2"):
        run_boundary(cfg, tmp_path / "o", runner=flaky, quiet=True, print_summary=False)
    assert not (tmp_path / "o").exists()


def test_config_error_is_before_runner(tmp_path):
    with pytest.raises(ConfigError):
        _cfg(tmp_path, overrides=["boundary.bracket=[0.8, 0.3]"])


# --------------------------------------------------------------------------- the real CPU runner


def test_real_cpu_boundary_of_mass_ratio(tmp_path):
    """Real episodes (CPU reference path, 0.3 s): the preview MPC's QP fails early below a
    mass ratio of about 0.51 (0.45: within 0.03 s) and tracks above (0.6)."""
    text = (
        BASE.replace("bracket: [0.3, 0.8]", "bracket: [0.45, 0.6]")
        .replace("tol: 1.0e-4", "tol: 0.04")
        .replace("k: 8", "k: 3")
        + "duration_s: 0.3\n"
    )
    cfg = _cfg(tmp_path, text)
    (row,) = run_boundary(cfg, tmp_path / "o", quiet=True, print_summary=False).to_dict("records")
    assert row["found"] and row["converged"] and row["rounds"] == 1 and row["episodes"] == 5
    assert row["holds_lo"] is True and row["holds_hi"] is False
    assert row["hi"] - row["lo"] == pytest.approx(0.0375)
    assert 0.45 < row["boundary"] < 0.6
    eps = pd.read_parquet(tmp_path / "o" / "boundary_episodes.parquet").set_index("plant.mass_ratio")
    assert eps.loc[0.45, "status"] == "qp_infeasible" and eps.loc[0.45, "t_fail_s"] < 0.05
    assert eps.loc[0.6, "status"] == "ok" and eps.loc[0.6, "steps"] == 300
