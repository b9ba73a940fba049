"""Config schema, loading, overrides and plan (SPEC §7): bad input exits 2, names the key, writes nothing."""

from __future__ import annotations

import math
import textwrap

import pydantic
import pytest
from typer.testing import CliRunner

import mcengine.rollout
from mcengine.cli import app
from mcengine.config.load import ConfigError, load_config
from mcengine.config.plan import make_plan
from mcengine.config.schema import LEAVES, StudyConfig
from mcengine.params import Params
from mcengine.results.provenance import config_hash

GOOD = """\
study: t
controllers: [lab_pd, impedance]
duration_s: 0.3
seeds: {start: 0, count: 2}
backend: cpu
"""


def _write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture
def no_compute(monkeypatch):
    def boom(specs, backend="cpu"):
        raise AssertionError("a bad config must not reach the runner")

    monkeypatch.setattr(mcengine.rollout, "run_episodes", boom)


# (id, yaml text, overrides, substrings that must appear in the message)
BAD = [
    ("unknown-top-key", GOOD + "studdy: x\n", [], ["`studdy`", "unknown key", "controllers"]),
    (
        "unknown-nested-key",
        GOOD + "sensor: {nosie_um: 5}\n",
        [],
        ["`sensor.nosie_um`", "did you mean `sensor.noise_um`", "latency_ms"],
    ),
    ("unknown-seeds-key", GOOD.replace("count: 2", "count: 2, stop: 9"), [], ["`seeds.stop`", "start, count"]),
    (
        "unknown-grid-axis",
        GOOD + "grid: {plant.mass_kg: [1.0]}\n",
        [],
        ["`grid.plant.mass_kg`", "plant.mass_ratio", "plant.tip_mass_kg"],
    ),
    (
        "grid-axis-unknown-section",
        GOOD + "grid: {sensr.noise_um: [1.0]}\n",
        [],
        ["`grid.sensr.noise_um`", "sensor.noise_um"],
    ),
    ("grid-axis-is-section", GOOD + "grid: {plant: [1]}\n", [], ["`grid.plant`", "is a section"]),
    ("wrong-type-number", GOOD + "sensor: {noise_um: abc}\n", [], ["`sensor.noise_um`", '"abc"', ">= 0"]),
    ("wrong-type-int", GOOD.replace("count: 2", "count: 2.5"), [], ["`seeds.count`", "2.5", "integer"]),
    ("wrong-type-section", GOOD + "plant: 3\n", [], ["`plant`", "mapping", "mass_ratio"]),
    ("wrong-type-controllers", GOOD.replace("[lab_pd, impedance]", "lab_pd"), [], ["`controllers`", "list"]),
    ("wrong-type-grid-axis", GOOD + "grid: {sensor.noise_um: 5}\n", [], ["`grid.sensor.noise_um`", "list"]),
    ("negative-noise", GOOD + "sensor: {noise_um: -1}\n", [], ["`sensor.noise_um`", "-1", ">= 0"]),
    ("negative-latency", GOOD + "sensor: {latency_ms: -5}\n", [], ["`sensor.latency_ms`", "-5", ">= 0"]),
    ("mass-ratio-zero", GOOD + "plant: {mass_ratio: 0}\n", [], ["`plant.mass_ratio`", "> 0"]),
    ("mass-negative", GOOD + "plant: {tip_mass_kg: -0.001}\n", [], ["`plant.tip_mass_kg`", "> 0"]),
    ("stiffness-zero", GOOD + "plant: {k_env_ratio: 0.0}\n", [], ["`plant.k_env_ratio`", "> 0"]),
    ("nan-noise", GOOD + "sensor: {noise_um: .nan}\n", [], ["`sensor.noise_um`", "finite"]),
    ("inf-duration", GOOD.replace("duration_s: 0.3", "duration_s: .inf"), [], ["`duration_s`", "finite"]),
    ("inf-not-allowed-in-controller", GOOD + "controller: {u_max_N: .inf}\n", [], ["`controller.u_max_N`", "finite"]),
    ("nan-force-cap", GOOD + "controller: {f_max_mN: .nan}\n", [], ["`controller.f_max_mN`", "given nan"]),
    ("literal-value", GOOD + "plant: {tip: sphere}\n", [], ["`plant.tip`", "capsule", "probe_box"]),
    ("bad-backend", GOOD.replace("backend: cpu", "backend: gpu"), [], ["`backend`", "'jax', 'cpu' or 'ray'"]),
    ("chunk-size-zero", GOOD + "chunk_size: 0\n", [], ["`chunk_size`", ">= 1"]),
    ("empty-grid-axis", GOOD + "grid: {sensor.noise_um: []}\n", [], ["`grid.sensor.noise_um`", "empty"]),
    ("bad-grid-value", GOOD + "grid: {sensor.noise_um: [5, -1]}\n", [], ["`grid.sensor.noise_um[1]`", "-1", ">= 0"]),
    ("first-grid-value-bad", GOOD + "grid: {sensor.noise_um: [-1]}\n", [], ["`grid.sensor.noise_um[0]`"]),
    (
        "duplicate-grid-value",
        GOOD + "grid: {sensor.noise_um: [5, 5.0]}\n",
        [],
        ["`grid.sensor.noise_um[1]`", "duplicate"],
    ),
    ("seed-count-zero", GOOD.replace("count: 2", "count: 0"), [], ["`seeds.count`", ">= 1"]),
    ("seed-count-negative", GOOD.replace("count: 2", "count: -3"), [], ["`seeds.count`", "-3"]),
    ("seed-start-negative", GOOD.replace("start: 0", "start: -1"), [], ["`seeds.start`", ">= 0"]),
    (
        "3dof-controller-on-1dof-plant",
        GOOD.replace("[lab_pd, impedance]", "[lab_pd, coupled_hard]"),
        [],
        ["`controllers[1]`", "3-DOF", "plant.dof = 1", "lab_pd"],
    ),
    (
        "1dof-controller-on-3dof-plant",
        GOOD + "plant: {dof: 3}\n",
        [],
        ["`controllers[0]`", "1-DOF controller", "plant.dof = 3"],
    ),
    (
        "unknown-controller",
        GOOD.replace("impedance]", "impedence]"),
        [],
        ["`controllers[1]`", "'impedence'", "did you mean 'impedance'", "preview_mpc"],
    ),
    (
        "duplicate-controller",
        GOOD.replace("[lab_pd, impedance]", "[lab_pd, lab_pd]"),
        [],
        ["`controllers[1]`", "twice"],
    ),
    ("empty-controllers", GOOD.replace("[lab_pd, impedance]", "[]"), [], ["`controllers`", "at least 1"]),
    ("missing-study", GOOD.replace("study: t\n", ""), [], ["`study`", "required"]),
    ("study-name-unsafe", GOOD.replace("study: t", "study: ../x"), [], ["`study`", "pattern"]),
    (
        "yaml-syntax",
        GOOD + "grid:\n  sensor.noise_um: [5, 10\n",
        [],
        ["YAML syntax error", "line 8", "flow sequence started at line 7"],
    ),
    ("yaml-duplicate-key", GOOD + "backend: jax\n", [], ["duplicate key 'backend'", "line 6", "line 5"]),
    ("yaml-not-mapping", "- a\n- b\n", [], ["top level must be a mapping"]),
    ("yaml-empty", "", [], ["empty"]),
    (
        "zip-unequal",
        GOOD + "zip: {surface.slip_x_um: [50, 100], surface.slip_y_um: [33]}\n",
        [],
        ["`zip`", "same length", "surface.slip_x_um: 2", "surface.slip_y_um: 1"],
    ),
    (
        "zip-and-grid-same-key",
        GOOD + "grid: {surface.slip_x_um: [50]}\nzip: {surface.slip_x_um: [50], surface.slip_y_um: [33]}\n",
        [],
        ["`zip.surface.slip_x_um`", "both a grid axis and a zip axis"],
    ),
    (
        "zip-bad-value",
        GOOD + "zip: {surface.slip_x_um: [50, -1], surface.slip_y_um: [33, 66]}\n",
        [],
        ["`zip.surface.slip_x_um[1]`"],
    ),
    ("override-unknown-key", GOOD, ["sensor.nosie_um=3"], ["`sensor.nosie_um`", "override 'sensor.nosie_um=3'"]),
    ("override-bad-value", GOOD, ["seeds.count=0"], ["`seeds.count`", "override 'seeds.count=0'"]),
    ("override-bad-grid", GOOD, ["grid.sensor.noise_um=[5,-2]"], ["`grid.sensor.noise_um[1]`", "override"]),
    ("override-unknown-controller", GOOD, ["controllers=[preview_mcp]"], ["`controllers[0]`", "preview_mpc"]),
    ("override-syntax", GOOD, ["seeds.count"], ["'seeds.count'", "KEY=VALUE"]),
    ("override-into-value", GOOD, ["backend.x=1"], ["`backend.x`", "`backend` is a value"]),
    ("override-yaml-syntax", GOOD, ["grid.sensor.noise_um=[5,"], ["YAML syntax error", "override"]),
    (
        "solver-not-of-backend",
        GOOD,
        ["controller.solver=osqp", "backend=jax"],
        ["`controller.solver`", "admm, unconstrained"],
    ),
    ("float32-on-cpu", GOOD + "dtype: float32\n", [], ["`dtype`", "backend=jax", "float64 only"]),
    ("float32-grid-on-cpu", GOOD + "grid: {dtype: [float64, float32]}\n", [], ["`grid.dtype`", "float64 only"]),
    ("bad-dtype", GOOD + "dtype: float16\n", [], ["`dtype`", "float64", "float32"]),
    ("latency-not-whole-ticks", GOOD + "sensor: {latency_ms: 15.5}\n", [], ["latency_ms", "whole number"]),
    (
        "devices-zero",
        GOOD.replace("backend: cpu", "backend: jax") + "devices: 0\n",
        [],
        ["`devices", "greater than or equal to 1"],
    ),
    (
        "devices-too-many",
        GOOD.replace("backend: cpu", "backend: jax") + "devices: 64\n",
        [],
        ["`devices`", "64 devices asked for"],
    ),
    (
        "devices-unknown-id",
        GOOD.replace("backend: cpu", "backend: jax"),
        ["devices=[7]"],
        ["`devices`", "[7] not among the local ones"],
    ),
    (
        "force-cap-not-positive",
        GOOD + "controller: {f_max_mN: -1.0}\n",
        [],
        ["`controller.f_max_mN`", "greater than 0"],
    ),
]


@pytest.mark.parametrize("text,overrides,expected", [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_bad_input_exits_2_names_key_writes_nothing(tmp_path, monkeypatch, no_compute, text, overrides, expected):
    cfg = _write(tmp_path, text)
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["sweep", str(cfg), *overrides, "--out", str(out)])
    assert r.exit_code == 2, r.output
    for s in expected:
        assert s in r.stderr, f"{s!r} not in message:\n{r.stderr}"
    assert "Traceback" not in r.output
    assert r.stdout == ""
    assert not out.exists()
    assert not (tmp_path / "results").exists()


def test_missing_file_exits_2(tmp_path, monkeypatch, no_compute):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["sweep", str(tmp_path / "nope.yaml")])
    assert r.exit_code == 2 and "not found" in r.stderr and "nope.yaml" in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_yaml_error_has_line_and_column(tmp_path):
    cfg = _write(tmp_path, "study: t\ncontrollers: [lab_pd\nseeds: {count: 2}\n")
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    assert "line " in str(e.value) and "column " in str(e.value) and str(cfg) in str(e.value)


def test_several_problems_reported_together(tmp_path):
    cfg = _write(tmp_path, GOOD + "sensor: {noise_um: -1, latency_ms: -2}\nplant: {mass_ratio: 0}\n")
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    msg = str(e.value)
    assert "3 problems" in msg
    for path in ("sensor.noise_um", "sensor.latency_ms", "plant.mass_ratio"):
        assert f"`{path}`" in msg


def test_inf_force_cap_is_allowed_and_defaults_apply(tmp_path):
    # (finite caps are rejected until the force-constrained controllers exist)
    cfg = _write(tmp_path, GOOD + "controller: {f_max_mN: .inf}\ngrid: {controller.f_max_mN: [.inf]}\n")
    c = load_config(cfg)
    assert c.controller.f_max_mN == math.inf
    assert c.grid["controller.f_max_mN"] == [math.inf]
    assert c.sensor == Params().sensor  # everything not given is the defaults module's
    assert c.plant.mass_ratio == Params().plant.mass_ratio


def test_grid_values_are_typed_by_their_leaf(tmp_path):
    cfg = _write(tmp_path, GOOD + "grid:\n  sensor.noise_um: [5, '7.5']\n  surface.broadband_band_hz: [[0.5, 6]]\n")
    c = load_config(cfg)
    assert c.grid["sensor.noise_um"] == [5.0, 7.5]
    assert all(isinstance(v, float) for v in c.grid["sensor.noise_um"])
    assert c.grid["surface.broadband_band_hz"] == [(0.5, 6.0)]


def test_every_spec_key_is_a_leaf():
    spec_keys = """plant.dof plant.mass_ratio plant.k_env_ratio plant.tip plant.phantom plant.friction
    surface.detune surface.slip_x_um surface.slip_y_um surface.broadband_um surface.ectopic surface.drift
    sensor.noise_um sensor.latency_ms sensor.rate_hz sensor.force_noise_mN controller.u_max_N
    controller.v_max_mm_s controller.horizon controller.f_max_mN controller.v_shear_mm_s duration_s""".split()
    assert set(spec_keys) <= set(LEAVES)


def test_override_equal_to_file_value_gives_same_config_and_hash(tmp_path):
    base = GOOD + "plant: {mass_ratio: 1.5}\ngrid: {sensor.noise_um: [5.0, 10.0]}\n"
    a = load_config(_write(tmp_path, base, "a.yaml"))
    b = load_config(
        _write(tmp_path, base, "b.yaml"),
        [
            "seeds.count=2",
            "backend=cpu",
            "plant.mass_ratio=1.5",
            "grid.sensor.noise_um=[5,10]",
            "controllers=[lab_pd, impedance]",
            "duration_s=0.3",
        ],
    )
    assert a == b and config_hash(a) == config_hash(b)
    # 1 and 1.0 are the same value once validated
    c = load_config(_write(tmp_path, base.replace("1.5", "1.0"), "c.yaml"))
    d = load_config(_write(tmp_path, base, "d.yaml"), ["plant.mass_ratio=1"])
    assert config_hash(c) == config_hash(d)
    # execution keys do not change the hash; result-changing keys do
    assert config_hash(load_config(_write(tmp_path, base, "e.yaml"), ["chunk_size=7", "out=elsewhere"])) == config_hash(
        a
    )
    for ov in ("backend=jax", "seeds.start=1", "sensor.noise_um=6", "study=u"):
        assert config_hash(load_config(_write(tmp_path, base, "f.yaml"), [ov])) != config_hash(a), ov
    # grid order fixes episode order, so it is part of the identity
    g1 = load_config(_write(tmp_path, GOOD + "grid: {sensor.noise_um: [5], plant.mass_ratio: [1, 2]}\n", "g1.yaml"))
    g2 = load_config(_write(tmp_path, GOOD + "grid: {plant.mass_ratio: [1, 2], sensor.noise_um: [5]}\n", "g2.yaml"))
    assert config_hash(g1) != config_hash(g2)


def test_override_adds_grid_and_zip_axes(tmp_path):
    c = load_config(
        _write(tmp_path, GOOD),
        [
            "grid.sensor.noise_um=[5,10]",
            "zip.surface.slip_x_um=[50,100]",
            "zip.surface.slip_y_um=[33,66]",
            "chunk_size=3",
        ],
    )
    assert c.grid == {"sensor.noise_um": [5.0, 10.0]}
    assert c.zip == {"surface.slip_x_um": [50.0, 100.0], "surface.slip_y_um": [33.0, 66.0]}
    assert c.axes == ("sensor.noise_um", "surface.slip_x_um", "surface.slip_y_um")
    assert c.chunk_size == 3


def test_plan_order_and_resolution(tmp_path):
    c = load_config(
        _write(
            tmp_path,
            GOOD + "sensor: {latency_ms: 20}\n"
            "grid: {sensor.noise_um: [5, 10], plant.mass_ratio: [1, 1.5]}\n"
            "zip: {surface.slip_x_um: [50, 100], surface.slip_y_um: [33, 66]}\n",
        )
    )
    plan = make_plan(c)
    assert plan.n_episodes == 2 * (2 * 2 * 2) * 2
    assert [e.episode_id for e in plan.episodes] == list(range(plan.n_episodes))
    first, second = plan.episodes[0], plan.episodes[1]
    assert (first.controller, first.seed, second.seed) == ("lab_pd", 0, 1)  # seeds innermost
    assert dict(first.point) == {
        "sensor.noise_um": 5.0,
        "plant.mass_ratio": 1.0,
        "surface.slip_x_um": 50.0,
        "surface.slip_y_um": 33.0,
    }
    assert dict(plan.episodes[2].point)["surface.slip_x_um"] == 100.0  # zip is the innermost axis, x and y together
    assert dict(plan.episodes[2].point)["surface.slip_y_um"] == 66.0
    assert dict(plan.episodes[4].point)["plant.mass_ratio"] == 1.5
    assert dict(plan.episodes[8].point)["sensor.noise_um"] == 10.0  # first axis slowest
    assert plan.episodes[16].controller == "impedance"
    # defaults <- file sections <- grid point, all validated Params
    e = plan.episodes[13]
    assert isinstance(e.params, Params)
    assert e.params.sensor.latency_ms == 20.0 and e.params.duration_s == 0.3
    assert e.params.sensor.noise_um == e.point["sensor.noise_um"]
    assert e.params.plant.mass_ratio == e.point["plant.mass_ratio"]
    assert e.params.surface.slip_y_um == e.point["surface.slip_y_um"]
    assert e.params.plant.tissue_mass_kg == Params().plant.tissue_mass_kg
    # paired: every controller x point sees the same seeds
    assert {(x.seed) for x in plan.episodes if x.controller == "impedance"} == {0, 1}


def test_plan_is_deterministic_and_chunking_only_slices(tmp_path):
    cfg = _write(tmp_path, GOOD + "grid: {sensor.noise_um: [5, 10, 15]}\n")
    a, b = make_plan(load_config(cfg)), make_plan(load_config(cfg, ["chunk_size=4"]))
    assert a.episodes == b.episodes
    assert b.n_chunks == 3 and [len(s) for _, s in b.chunks()] == [4, 4, 4]
    flat = [e for _, specs in b.chunks() for e in specs]
    assert tuple(flat) == a.episodes
    one = a.rechunk(1)
    assert [s[0] for _, s in one.chunks()] == list(a.episodes)


def test_schema_is_usable_without_yaml():
    c = StudyConfig.model_validate({"study": "x", "controllers": ["preview_mpc"]})
    assert (c.backend, c.chunk_size, c.seeds.start, c.seeds.count, c.out) == ("jax", "auto", 0, 1, None)
    with pytest.raises(ConfigError):
        StudyConfig.model_validate({"study": "x", "controllers": ["coupled_soft"]})
    with pytest.raises(pydantic.ValidationError):
        c.chunk_size = 3  # frozen


@pytest.mark.parametrize("name", ["robustness", "table3", "slip", "noise", "montecarlo3"])
def test_other_shipped_configs_validate(name):
    from pathlib import Path

    c = load_config(Path(__file__).resolve().parents[1] / "configs" / f"{name}.yaml")
    n = {"robustness": 9, "table3": 4, "slip": 10, "noise": 150, "montecarlo3": 30}[name]
    assert c.study == name and make_plan(c).n_episodes == n


@pytest.mark.parametrize("name", ["table1", "ablation"])
def test_shipped_configs_validate(name):
    from pathlib import Path

    c = load_config(Path(__file__).resolve().parents[1] / "configs" / f"{name}.yaml")
    assert c.study == name and c.backend == "jax"
    if name == "table1":
        assert c.controllers == ["lab_pd", "impedance", "preview_mpc"] and c.seeds.count == 1
    else:
        assert c.controllers == ["neither", "preview_only", "offset_free_only", "full"]
        assert list(c.seeds.values) == list(range(30))
        assert make_plan(c).n_episodes == 120


def test_delegating_commands(tmp_path, monkeypatch):
    import sys
    import types

    runner = CliRunner()
    calls = {}
    fake = types.ModuleType("fake")
    fake.main = lambda *a, **k: calls.setdefault(len(calls), (a, k)) and 0
    for mod in (
        "mcengine.bench.throughput",
        "mcengine.analysis.certificate",
        "mcengine.studies.reproduce",
        "mcengine.studies.run",
    ):
        monkeypatch.setitem(sys.modules, mod, fake)
    assert runner.invoke(app, ["certificate", "--json"]).exit_code == 0
    assert runner.invoke(app, ["bench", "--cpu-episodes", "3", "--sizes", "8,16"]).exit_code == 0
    assert runner.invoke(app, ["reproduce", "--only", "table1,ablation"]).exit_code == 0
    cfg = _write(tmp_path, GOOD)
    assert runner.invoke(app, ["run", str(cfg), "seeds.count=1"]).exit_code == 0
    assert calls[0] == ((), {"json": True})
    assert calls[1] == ((), {"cpu_episodes": 3, "sizes": "8,16"})
    assert calls[2] == ((), {"only": ["table1", "ablation"], "out_dir": None, "profiles": []})
    (args, kwargs) = calls[3]
    assert isinstance(kwargs["config"], StudyConfig) and kwargs["config"].seeds.count == 1
    # `run` validates its config like `sweep` does
    bad = runner.invoke(app, ["run", str(cfg), "seeds.count=0"])
    assert bad.exit_code == 2 and "`seeds.count`" in bad.stderr and len(calls) == 4


# Task profile ordering (a zero-length or reversed blend divides by zero: NaN reference).
BAD_TASK = [
    ("task-ramp-zero-length", GOOD, ["task.ramp_s=[2,2]"], ["`task.ramp_s`", "[2, 2]", "increasing"]),
    ("task-ramp-reversed", GOOD + "task: {ramp_s: [2.5, 2.0]}\n", [], ["`task.ramp_s`", "increasing"]),
    ("task-approach-negative", GOOD, ["task.approach_s=[-0.5,1]"], ["`task.approach_s`", "non-negative"]),
    ("task-approach-zero-length", GOOD + "task: {approach_s: [0, 0]}\n", [], ["`task.approach_s`", "increasing"]),
    (
        "task-ramp-before-approach-ends",
        GOOD + "task: {ramp_s: [0.5, 1.5]}\n",
        [],
        ["`task.ramp_s`", "no earlier than the approach ends", "task.approach_s ends at 1 s"],
    ),
    (
        "task-approach-past-default-ramp",
        GOOD,
        ["task.approach_s=[0,3]"],
        ["`task.ramp_s`", "task.approach_s ends at 3 s"],
    ),
    ("task-free-window-reversed", GOOD + "task: {free_window_s: [2, 1]}\n", [], ["`task.free_window_s`"]),
    ("task-contact-window-empty", GOOD, ["task.contact_window_s=[3,3]"], ["`task.contact_window_s`"]),
    ("task-grid-ramp", GOOD + "grid: {task.ramp_s: [[2, 2.5], [2, 2]]}\n", [], ["`grid.task.ramp_s[1]`", "increasing"]),
]


@pytest.mark.parametrize("text,overrides,expected", [c[1:] for c in BAD_TASK], ids=[c[0] for c in BAD_TASK])
def test_bad_task_profile_exits_2_names_key(tmp_path, monkeypatch, no_compute, text, overrides, expected):
    test_bad_input_exits_2_names_key_writes_nothing(tmp_path, monkeypatch, no_compute, text, overrides, expected)


def test_task_profile_boundaries_are_valid_and_finite():
    """Touching blends (approach ends where the ramp starts) are allowed and give a
    finite reference; the defaults validate."""
    import numpy as np

    from mcengine.params import TaskParams
    from mcengine.scenario.task import make_task, reference

    p = TaskParams(approach_s=(0.0, 1.0), ramp_s=(1.0, 1.5), free_window_s=(0.5, 1.0))
    r, rd = reference(make_task(p), np.linspace(0.0, 3.0, 301))
    assert np.all(np.isfinite(np.asarray(r))) and np.all(np.isfinite(np.asarray(rd)))
    assert TaskParams().ramp_s == (2.0, 2.5)
