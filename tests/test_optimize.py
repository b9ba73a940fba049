"""mcengine optimize: bad input refused before any compute, statistics and their weights,
resume after an interruption, and (slow) a known answer recovered by both methods.

The default run computes one small CMA-ES run twice (the impedance baseline, whose program
compiles quickly; 0.8 s episodes, one seed, four candidates a generation, three
generations): once straight through, once stopped after the first generation and resumed;
the two tables must be equal. Targets by controller are checked on their scores and bad
input; the agreement of the two methods and a binding constraint on a smooth closed-form
model of the episodes (the rollout replaced, so the optimisers, transforms, scoring and
outputs run in seconds). The known-answer tests
(``slow``: 3 s episodes, a jvp compile and tens of batched rollouts) calibrate
``sensor.noise_um`` and ``plant.k_env_ratio`` to target RMS errors the engine produced at
a hidden point (7 um, 1.3) from the defaults (5 um, 1.0): the recovered values must be
within 5 % (noise) and 10 % (contact stiffness, which moves only the contact-window error).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from mcengine.cli import app
from mcengine.config.load import load_config
from mcengine.studies import optimize as O

ROBUST = "configs/optimize_robust.yaml"
KNOWN = "configs/optimize_known.yaml"
SMALL = [  # the impedance baseline (no QP in its program: a compile a fraction of the MPC's)
    "controllers=[impedance]",
    "duration_s=0.8",
    "task.free_window_s=[0.4,0.8]",
    "optimize.method=cmaes",
    "optimize.scenarios={seeds: {start: 0, count: 1}}",
    "optimize.variables={controller.kf_q_um: {bounds: [0.01, 1.0], log: true}, sensor.noise_um: {bounds: [1.0, 10.0]}}",
    "optimize.objective=[{metric: rms_e_free_um, stat: mean}]",
    "optimize.constraints=[{metric: failed, max: 0}]",
    "optimize.generations=3",
    "optimize.population=4",
    "optimize.fresh=null",
]


def _cli(*args):
    return CliRunner().invoke(app, ["optimize", *args])


@pytest.mark.parametrize(
    "override, key, words",
    [
        ("optimize.variables={controller.kf_qq_um: [0.01, 1.0]}", "optimize.variables.controller.kf_qq_um", "unknown"),
        ("optimize.variables={sensor.noise_um: [-1.0, 10.0]}", "optimize.variables.sensor.noise_um", "not a valid"),
        ("optimize.variables={controller.q_p: [1.0e8, 1.0e9]}", "optimize.variables.controller.q_p", "structural"),
        ("optimize.variables={controller.horizon: [5, 30]}", "optimize.variables.controller.horizon", "not a float"),
        (
            "optimize.variables={controller.latency_ms: [10.0, 20.0]}",
            "optimize.variables.controller.latency_ms",
            "quantised",
        ),
        ("optimize.variables={controller.kf_q_um: [0.5, 1.0]}", "optimize.variables.controller.kf_q_um", "start"),
        ("optimize.objective=[{metric: rms_e_contactt_um}]", "optimize.objective[0].metric", "not a metric"),
        ("optimize.objective=[{metric: peak_force_contact_mN}]", "optimize.objective[0].metric", "not smooth"),
        ("optimize.constraints=[{metric: rms_e_fre_um, max: 1.0}]", "optimize.constraints[0].metric", "not a metric"),
        ("optimize.constraints=[{metric: failed, stat: max, max: 0}]", "optimize.constraints[0]", "stat: mean"),
        ("optimize.scenarios.parameters={plant.tip_mass_kg: [5.0e-4, 2.0e-3]}", "scenarios.parameters", "structural"),
        # a quantised scenario parameter is drawn on levels of whole ticks: without a step, or
        # with one that is not whole ticks, it is refused
        ("optimize.scenarios.parameters={sensor.latency_ms: [13.0, 17.0]}", "parameters.sensor.latency_ms", "step"),
        (
            "optimize.scenarios.parameters={sensor.latency_ms: {bounds: [13.0, 17.0], step: 0.5}}",
            "parameters.sensor.latency_ms",
            "whole number of 1 ms ticks",
        ),
        ("dtype=float32", "dtype", "float64"),
    ],
)
def test_bad_input_exits_2_naming_the_key(tmp_path, override, key, words):
    res = _cli(ROBUST, override, "--out", str(tmp_path / "o"))
    assert res.exit_code == 2, res.output
    assert key in res.output and words in res.output, res.output
    assert not (tmp_path / "o").exists()


def test_config_without_optimize_section_exits_2(tmp_path):
    res = _cli("configs/gradient_demo.yaml", "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "`optimize`" in res.output
    assert not (tmp_path / "o").exists()


def test_shipped_configs_check():
    for path in (ROBUST, KNOWN, "configs/calibrate_table1.yaml"):
        assert O.check(load_config(path)) == []


def test_paper_fit_profile_applies_to_the_1dof_studies():
    """configs/profiles/paper_fit.yaml is an overlay of valid keys: as KEY=VALUE overrides it
    loads with every 1-DOF study config and sets the fitted values there."""
    overlay = yaml.safe_load(open("configs/profiles/paper_fit.yaml").read())
    overrides = O.overrides_of(overlay)
    assert set(overlay) <= {"controller", "surface", "plant", "sensor"} and overrides
    for study in ("table1", "ablation", "freqdrift", "force", "realism"):
        cfg = load_config(f"configs/{study}.yaml", overrides)
        for section, values in overlay.items():
            for key, value in values.items():
                assert getattr(getattr(cfg, section), key) == pytest.approx(value), (study, section, key)


# --------------------------------------------------------------------------- statistics


def test_stat_weights_reproduce_the_statistics():
    rng = np.random.default_rng(3)
    v = rng.normal(size=11)
    assert O.stat_weights(v, "mean", None) @ v == pytest.approx(v.mean())
    assert O.stat_weights(v, "max", None) @ v == v.max()
    for q in (0.1, 0.5, 0.9, 0.95):
        assert O.stat_weights(v, "quantile", q) @ v == pytest.approx(np.quantile(v, q))
    # CVaR_0.8 of 11 values: the worst 2.2 of them, the third worst at weight 0.2
    s = np.sort(v)[::-1]
    assert O.stat_weights(v, "cvar", 0.8) @ v == pytest.approx((s[0] + s[1] + 0.2 * s[2]) / 2.2)
    for stat, lv in (("mean", None), ("max", None), ("quantile", 0.7), ("cvar", 0.9)):
        assert O.stat_weights(v, stat, lv).sum() == pytest.approx(1.0)


def test_stat_weights_are_the_subgradient():
    """A small move of the values moves each statistic by w @ dv (no order change)."""
    rng = np.random.default_rng(4)
    v, dv = rng.normal(size=9), 1e-7 * rng.normal(size=9)
    for stat, lv in (("quantile", 0.6), ("cvar", 0.7), ("max", None)):
        w = O.stat_weights(v, stat, lv)
        assert O.stat_weights(v + dv, stat, lv) @ (v + dv) - w @ v == pytest.approx(w @ dv, rel=1e-6)


def test_box_transforms_round_trip():
    cfg = load_config(ROBUST)
    box = O.Box(cfg.optimize)
    assert box.paths == ["controller.kf_q_um", "controller.kf_r_um", "controller.kf_p0_um"]
    x = np.array([0.1, 5.0, 300.0])
    np.testing.assert_allclose(box.x_of_z(box.z_of_x(x)), x, rtol=1e-12)
    np.testing.assert_allclose(box.x_of_y([0.0, 1.0, 0.0]), [0.01, 25.0, 5.0], rtol=1e-12)
    z, h = np.array([0.3, -0.7, 0.1]), 1e-6
    fd = (box.x_of_z(z + h) - box.x_of_z(z - h)) / (2 * h)
    np.testing.assert_allclose(box.dx_dz(z), fd, rtol=1e-6)


# --------------------------------------------------------------------------- resume


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    df = O.run_optimize(load_config(ROBUST, SMALL), out, quiet=True)
    return out, df


def _same(a: pd.DataFrame, b: pd.DataFrame):
    pd.testing.assert_frame_equal(a.drop(columns="wall_s"), b.drop(columns="wall_s"))


def test_outputs(straight):
    out, df = straight
    assert len(df) == 12 and list(df.iteration.unique()) == [0, 1, 2]
    for c in ("candidate", "controller.kf_q_um", "sensor.noise_um", "objective", "constraint:failed", "grad_norm"):
        assert c in df.columns
    for f in (O.ITERATIONS_FILE, O.BEST_FILE, O.RESCORE_FILE, O.FIGURE_FILE):
        assert (out / f).exists()
    overlay = yaml.safe_load((out / O.BEST_FILE).read_text())
    best = df[df.feasible].objective.min()
    cfg = load_config(ROBUST, SMALL + O.overrides_of(overlay))  # the overlay is a valid override of the config
    row = df[df.objective == best].iloc[0]
    assert cfg.controller.kf_q_um == pytest.approx(row["controller.kf_q_um"])
    rescore = pd.read_parquet(out / O.RESCORE_FILE)
    r = rescore.set_index("point").objective
    assert r["best"] == pytest.approx(best) and r["best"] <= r["start"]


def test_killed_run_resumes_to_the_same_table(straight, tmp_path, monkeypatch):
    _, df = straight
    cfg = load_config(ROBUST, SMALL)
    first = O.run_optimize(cfg, tmp_path, quiet=True, stop_after=1)
    assert list(first.iteration.unique()) == [0]
    assert not (tmp_path / O.BEST_FILE).exists()
    calls = []
    real = O._evaluate_rows
    monkeypatch.setattr(O, "_evaluate_rows", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = O.run_optimize(load_config(ROBUST, SMALL), tmp_path, quiet=True)
    assert len(calls) == 3  # generations 1 and 2, and the rescoring: generation 0 was not run again
    _same(again, df)
    _same(pd.read_parquet(tmp_path / O.ITERATIONS_FILE), df)


def test_another_config_in_the_directory_is_refused(straight):
    out, _ = straight
    res = _cli(ROBUST, *SMALL, "optimize.generations=4", "--out", str(out))
    assert res.exit_code == 2, res.output
    assert "another config" in res.output


# --------------------------------------------------------------------------- known answer

HIDDEN = {"sensor.noise_um": 7.0, "plant.k_env_ratio": 1.3}
TOL = {"sensor.noise_um": 0.05, "plant.k_env_ratio": 0.10}


def _targets() -> dict[str, float]:
    """The scenario means of the two metrics at the hidden point (the engine's own)."""
    from mcengine.config.paths import with_param
    from mcengine.config.plan import make_plan
    from mcengine.episode import EpisodeSpec
    from mcengine.rollout import run_episodes

    cfg = load_config(KNOWN, ["optimize.objective=[{metric: rms_e_free_um}]"])
    p = with_param(make_plan(cfg).params[0], HIDDEN)
    rows = run_episodes([EpisodeSpec(i, "preview_mpc", s, p, {}) for i, s in enumerate((0, 1))], "jax")
    return {m: float(np.mean([r[m] for r in rows])) for m in ("rms_e_free_um", "rms_e_contact_um")}


@pytest.mark.slow
@pytest.mark.parametrize("method", ["gradient", "cmaes"])
def test_known_answer_is_recovered(tmp_path, method):
    t = _targets()
    objective = f"optimize.objective=[{{targets: {{rms_e_free_um: {t['rms_e_free_um']!r}, "
    objective += f"rms_e_contact_um: {t['rms_e_contact_um']!r}}}}}]"
    cfg = load_config(KNOWN, [objective, f"optimize.method={method}"])
    df = O.run_optimize(cfg, tmp_path, quiet=True)
    best = df.loc[df.objective.idxmin()]
    for path, value in HIDDEN.items():
        assert abs(best[path] / value - 1) < TOL[path], (path, best[path], value)


# --------------------------------------------------------------------------- targets by controller

TABLE = [
    "controllers=[impedance, preview_mpc]",
    "optimize.variables={sensor.noise_um: {bounds: [1.0, 10.0]}, plant.k_env_ratio: {bounds: [0.5, 2.0], log: true}}",
    "optimize.scenarios={seeds: {start: 0, count: 2}}",
    "optimize.constraints=[]",
    "optimize.fresh=null",
]


def _table(targets: str) -> list[str]:
    return TABLE + [f"optimize.objective=[{{targets: {targets}}}]"]


@pytest.mark.parametrize(
    "targets, key, words",
    [
        ("{impedence: {rms_e_free_um: 5.0}}", "optimize.objective[0].targets.impedence", "not a controller"),
        ("{lab_pd: {rms_e_free_um: 5.0}}", "optimize.objective[0].targets.lab_pd", "not a controller"),
        (
            "{impedance: {rms_e_fre_um: 5.0}}",
            "optimize.objective[0].targets.impedance.rms_e_fre_um",
            "not a metric",
        ),
        ("{rms_e_free_um: 5.0}", "optimize.objective[0].targets", "by controller"),
        ("{impedance: {rms_e_free_um: 5.0}, rms_e_free_um: 3.0}", "optimize.objective[0]", "not a mix"),
        ("{impedance: {rms_e_free_um: -5.0}}", "optimize.objective[0]", "impedance.rms_e_free_um"),
        ("{impedance: {}}", "optimize.objective[0]", "targets.impedance"),
    ],
)
def test_bad_target_table_exits_2_naming_the_key(tmp_path, targets, key, words):
    res = _cli(ROBUST, *_table(targets), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2, res.output
    assert key in res.output and words in res.output, res.output
    assert not (tmp_path / "o").exists()


def test_target_table_scores_each_cell_over_its_controllers_episodes():
    cfg = load_config(ROBUST, _table("{impedance: {rms_e_free_um: 20.0}, preview_mpc: {rms_e_free_um: 8.0}}"))
    term = cfg.optimize.objective[0]
    assert term.by_controller and [c[:2] for c in term.cells] == [
        ("impedance", "rms_e_free_um"),
        ("preview_mpc", "rms_e_free_um"),
    ]
    ctrl = np.array(["impedance"] * 3 + ["preview_mpc"] * 3)
    v = np.array([18.0, 22.0, 26.0, 6.0, 7.0, 11.0])  # means 22 and 8
    ok = np.ones(6, bool)
    s = O.score(cfg.optimize, {"rms_e_free_um": v}, ok, controllers=ctrl)
    assert s.cells == {"impedance.rms_e_free_um": pytest.approx(22.0), "preview_mpc.rms_e_free_um": pytest.approx(8.0)}
    assert s.objective == pytest.approx(np.log(22 / 20) ** 2 + 0.0)
    # the gradient: d objective / d v_e = 2 log(m_c / t_c) / m_c / n_c on the episodes of controller c
    deriv = {"rms_e_free_um": np.array([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1.0]])}
    g = O.score(cfg.optimize, {"rms_e_free_um": v}, ok, deriv, controllers=ctrl).grad_x
    np.testing.assert_allclose(g, [2 * np.log(22 / 20) / 22 / 3, 0.0], atol=1e-15)
    # a failed episode counts at the worst ok value of its own controller
    s = O.score(cfg.optimize, {"rms_e_free_um": v}, np.array([1, 1, 1, 1, 1, 0], bool), controllers=ctrl)
    assert s.cells["preview_mpc.rms_e_free_um"] == pytest.approx((6 + 7 + 7) / 3)
    # the flat form of one controller: the mean over every episode
    flat = load_config(ROBUST, ["optimize.objective=[{targets: {rms_e_free_um: 10.0}}]"]).optimize
    s = O.score(flat, {"rms_e_free_um": v}, ok)
    assert s.cells == {"rms_e_free_um": pytest.approx(v.mean())}
    assert s.objective == pytest.approx(np.log(v.mean() / 10) ** 2)


# --------------------------------------------------------------------------- a smooth model of the rollout
# The rollout replaced by closed forms of each episode's point (the seed adds an offset), so the
# optimisers, the transforms, the scoring and the outputs run for real in a fraction of a second.


def _model(spec) -> dict[str, float]:
    p = spec.params
    n, k = p.sensor.noise_um, p.plant.k_env_ratio
    off = 0.01 * spec.seed
    if spec.controller == "impedance":
        return {"rms_e_free_um": 2.0 * n + off, "rms_e_contact_um": 10.0 * k + off, "mean_force_contact_mN": k}
    return {
        "rms_e_free_um": 1.0 + (n - 7.0) ** 2 + (k - 1.0) ** 2 + off,
        "rms_e_contact_um": n * k**2 + off,
        "mean_force_contact_mN": n,
    }


def _model_grad(spec, path: str) -> dict[str, float]:
    p = spec.params
    n, k = p.sensor.noise_um, p.plant.k_env_ratio
    if spec.controller == "impedance":
        if path == "sensor.noise_um":
            return {"rms_e_free_um": 2.0, "rms_e_contact_um": 0.0, "mean_force_contact_mN": 0.0}
        return {"rms_e_free_um": 0.0, "rms_e_contact_um": 10.0, "mean_force_contact_mN": 1.0}
    if path == "sensor.noise_um":
        return {"rms_e_free_um": 2.0 * (n - 7.0), "rms_e_contact_um": k**2, "mean_force_contact_mN": 1.0}
    return {"rms_e_free_um": 2.0 * (k - 1.0), "rms_e_contact_um": 2.0 * n * k, "mean_force_contact_mN": 0.0}


@pytest.fixture
def smooth_model(monkeypatch):
    from mcengine.studies import common, derivatives

    calls = {"runner": 0, "jacobian": 0}

    def runner(specs, backend, devices="all"):
        calls["runner"] += 1
        return [{"status": "ok", **_model(s)} for s in specs]

    def jacobian(specs, parameters, outputs, fd_step=1e-3):
        assert len({s.controller for s in specs}) == 1  # one compiled program per call
        calls["jacobian"] += 1
        value = np.array([[_model(s)[m] for m in outputs] for s in specs])
        der = np.array([[[_model_grad(s, x)[m] for m in outputs] for s in specs] for x in parameters])
        return derivatives.Jacobian(value, np.zeros(len(specs), int), der)

    monkeypatch.setattr(common, "default_runner", runner)
    monkeypatch.setattr(derivatives, "batch_jacobian", jacobian)
    return calls


AGREE = {"gradient": ["optimize.iterations=80", "optimize.learning_rate=0.3"], "cmaes": ["optimize.generations=40"]}


def test_gradient_and_cmaes_agree_on_a_smooth_problem(tmp_path, smooth_model):
    """Targets by controller made at (noise 7, stiffness x1.3): impedance's free RMS pins the
    noise, preview_mpc's contact RMS then the stiffness; both methods reach the point to 0.5 %
    and each other to 0.5 %, and the cells at the best point are the targets to 0.5 %."""
    hidden = {"sensor.noise_um": 7.0, "plant.k_env_ratio": 1.3}
    targets = "{impedance: {rms_e_free_um: 14.005}, preview_mpc: {rms_e_contact_um: 11.835}}"
    best = {}
    for method in ("gradient", "cmaes"):
        cfg = load_config(
            ROBUST, _table(targets) + [f"optimize.method={method}", "optimize.population=8"] + AGREE[method]
        )
        df = O.run_optimize(cfg, tmp_path / method, quiet=True)
        row = df.loc[df[df.feasible].objective.idxmin()]
        best[method] = row
        for path, value in hidden.items():
            assert abs(row[path] / value - 1) < 5e-3, (method, path, row[path])
        assert row["cell:impedance.rms_e_free_um"] == pytest.approx(14.005, rel=5e-3)
        assert row["cell:preview_mpc.rms_e_contact_um"] == pytest.approx(11.835, rel=5e-3)
        assert "cell:preview_mpc.rms_e_contact_um" in pd.read_parquet(tmp_path / method / O.RESCORE_FILE)
    for path in hidden:
        assert abs(best["gradient"][path] / best["cmaes"][path] - 1) < 5e-3, path
    assert smooth_model["jacobian"] == 2 * 80  # one call per controller and Adam step


@pytest.mark.parametrize("method", ["cmaes", "gradient"])
def test_a_binding_constraint_holds_the_optimum_on_its_boundary(tmp_path, smooth_model, method):
    """preview_mpc's free RMS is lowest at (noise 7, stiffness x1); a constraint mean force
    (= the noise, in the model) <= 6 binds: the best feasible point has noise 6 to 0.5 %,
    stiffness 1 to 0.5 %, and its reported constraint value is the limit to 0.5 %."""
    common = [
        "controllers=[preview_mpc]",
        "optimize.variables={sensor.noise_um: {bounds: [1.0, 10.0]}, plant.k_env_ratio: {bounds: [0.5, 2.0]}}",
        "optimize.scenarios={seeds: {start: 0, count: 1}}",
        "optimize.objective=[{metric: rms_e_free_um, stat: mean}]",
        "optimize.penalty=1.0e5",
        "optimize.fresh=null",
        f"optimize.method={method}",
        "optimize.population=8",
        *AGREE[method],
        "optimize.learning_rate=0.1",  # gradient: Adam's last steps (a tenth of it) within 0.5 % of the boundary
    ]
    df0 = O.run_optimize(load_config(ROBUST, common + ["optimize.constraints=[]"]), tmp_path / "free", quiet=True)
    assert df0.loc[df0.objective.idxmin(), "sensor.noise_um"] > 6.5  # the free optimum (7) violates the constraint
    bound = ["optimize.constraints=[{metric: mean_force_contact_mN, stat: mean, max: 6.0}]"]
    df = O.run_optimize(load_config(ROBUST, common + bound), tmp_path / "bound", quiet=True)
    row = df.loc[df[df.feasible].objective.idxmin()]
    name = "constraint:mean(mean_force_contact_mN)"
    assert 6.0 * (1 - 5e-3) < row["sensor.noise_um"] <= 6.0
    assert row["plant.k_env_ratio"] == pytest.approx(1.0, rel=5e-3)
    assert 6.0 * (1 - 5e-3) < row[name] <= 6.0
    rescore = pd.read_parquet(tmp_path / "bound" / O.RESCORE_FILE).set_index("point")
    assert rescore.loc["best", name] == pytest.approx(row[name])
    overlay = yaml.safe_load((tmp_path / "bound" / O.BEST_FILE).read_text())
    assert overlay["sensor"]["noise_um"] == pytest.approx(row["sensor.noise_um"])
