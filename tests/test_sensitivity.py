"""``mcengine sensitivity``: design -> sweep (fake runners evaluating analytic models on the
design points) -> Parquet -> SALib indices, checked against analytic values and plain SALib."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from mcengine.analysis.sensitivity import SensitivityError, compute_indices, load_design, responses, sensitivity
from mcengine.cli import app
from mcengine.config.load import validate_config
from mcengine.studies.sweep import run_sweep

# Ishigami (a=7, b=0.1) on x_i in [-pi, pi], each mapped affinely from a real Params key
# (affine maps leave Sobol indices unchanged); surface.detune is a dummy the model ignores.
ISHIGAMI_BOUNDS = {"plant.mass_ratio": (0.5, 1.5), "plant.k_env_ratio": (0.5, 2.0), "sensor.noise_um": (1.0, 15.0)}
DUMMY = "surface.detune"
S1_TRUE = {"plant.mass_ratio": 0.3139, "plant.k_env_ratio": 0.4424, "sensor.noise_um": 0.0, DUMMY: 0.0}
ST_TRUE = {"plant.mass_ratio": 0.5576, "plant.k_env_ratio": 0.4424, "sensor.noise_um": 0.2437, DUMMY: 0.0}
S13_TRUE = 0.2437


def ishigami(point) -> float:
    x = [-math.pi + 2 * math.pi * (point[p] - lo) / (hi - lo) for p, (lo, hi) in ISHIGAMI_BOUNDS.items()]
    return math.sin(x[0]) + 7 * math.sin(x[1]) ** 2 + 0.1 * x[2] ** 4 * math.sin(x[0])


def ishigami_runner(specs, backend):
    return [
        {"status": "ok", "t_fail_s": None, "rms_e_free_um": ishigami(s.point), "rms_e_contact_um": 1.0 + 0 * s.seed}
        for s in specs
    ]


def _config(method="sobol", n=1024, second_order=False, extra=None, design_extra=None, outputs=("rms_e_free_um",)):
    params = {**{k: list(v) for k, v in ISHIGAMI_BOUNDS.items()}, DUMMY: [-0.1, 0.1]}
    raw = {
        "study": "ish",
        "controllers": ["lab_pd"],
        "backend": "cpu",
        "chunk_size": 100_000,
        "design": {
            "method": method,
            "n": n,
            "seed": 3,
            "second_order": second_order,
            "parameters": params,
            "outputs": list(outputs),
            **(design_extra or {}),
        },
        **(extra or {}),
    }
    return validate_config(raw)


@pytest.fixture(scope="module")
def ishigami_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("ish") / "res"
    run_sweep(
        _config(outputs=("rms_e_free_um", "rms_e_contact_um")),
        d,
        quiet=True,
        runner=ishigami_runner,
        print_summary=False,
    )
    ind, s2, out = sensitivity(d, bootstrap=100, seed=1, quiet=True)
    return d, ind, out


def test_ishigami_matches_analytic_within_ci_and_dummy_is_zero(ishigami_run):
    _, ind, _ = ishigami_run
    full = ind[(ind.output == "rms_e_free_um") & (ind.n_base == 1024)].set_index("parameter")
    for p in S1_TRUE:
        assert abs(full.S1[p] - S1_TRUE[p]) <= full.S1_conf[p], (p, full.S1[p], full.S1_conf[p])
        assert abs(full.ST[p] - ST_TRUE[p]) <= full.ST_conf[p], (p, full.ST[p], full.ST_conf[p])
    assert 0 < full.S1_conf["plant.mass_ratio"] < 0.1  # the CI is informative, not vacuous
    # the dummy: zero within its CI (exactly 0 here: its AB rows equal A for this model)
    assert abs(full.S1[DUMMY]) <= full.S1_conf[DUMMY] + 1e-12 and abs(full.ST[DUMMY]) <= full.ST_conf[DUMMY] + 1e-12
    assert full.ST["sensor.noise_um"] > 5 * full.ST_conf["sensor.noise_um"]  # x3 acts only through interaction
    assert set(ind.columns) >= {
        "controller",
        "output",
        "parameter",
        "n_base",
        "S1",
        "S1_conf",
        "ST",
        "ST_conf",
        "fail_rate",
    }


def test_written_indices_equal_plain_salib_on_the_parquet(ishigami_run):
    from SALib.analyze import sobol

    d, _, out = ishigami_run
    written = pd.read_parquet(out / "indices.parquet")
    df = pd.read_parquet(d)  # pandas reads the dataset; _sensitivity/ is ignored
    assert len(df) == 1024 * 6 and "S1" not in df.columns
    y = df.sort_values(["controller", "design_row"])["rms_e_free_um"].to_numpy()
    problem = {"num_vars": 4, "names": list(S1_TRUE), "bounds": [[0, 1]] * 4}
    for n_base in (256, 512, 1024):
        ref = sobol.analyze(
            problem, y[: n_base * 6], calc_second_order=False, num_resamples=100, conf_level=0.95, seed=1
        )
        got = (
            written[(written.output == "rms_e_free_um") & (written.n_base == n_base)]
            .set_index("parameter")
            .loc[list(S1_TRUE)]
        )
        for col in ("S1", "S1_conf", "ST", "ST_conf"):
            np.testing.assert_allclose(got[col].to_numpy(), ref[col], rtol=1e-12, atol=0, err_msg=f"{col} at {n_base}")
    assert sorted(written.n_base.unique()) == [256, 512, 1024]
    assert (out / "indices.png").stat().st_size > 10_000


def test_constant_output_and_no_failures_give_nan_not_noise(ishigami_run):
    _, ind, _ = ishigami_run
    for name in ("rms_e_contact_um", "failed"):
        g = ind[ind.output == name]
        assert len(g) == 4 * 3 and g[["S1", "ST"]].isna().all().all()
    assert (ind.fail_rate == 0).all()


def test_cli_prints_table_and_writes_under_out(ishigami_run, tmp_path):
    d, _, _ = ishigami_run
    r = CliRunner().invoke(
        app, ["sensitivity", str(d), "--out", str(tmp_path / "o"), "--bootstrap", "50", "--seed", "2"]
    )
    assert r.exit_code == 0, r.output
    assert "lab_pd / rms_e_free_um" in r.stdout and "plant.mass_ratio" in r.stdout and "ST@256" in r.stdout
    assert "bootstrap normal-approximation" in r.stdout and "50 resamples" in r.stdout
    assert (tmp_path / "o" / "indices.parquet").exists() and (tmp_path / "o" / "indices.png").exists()


def test_second_order_s13_matches_analytic(tmp_path):
    d = tmp_path / "res"
    run_sweep(_config(n=512, second_order=True), d, quiet=True, runner=ishigami_runner, print_summary=False)
    df, design, _ = load_design(d)
    assert set(df.design_block.unique()) == {
        "A",
        "B",
        *(f"AB_{i}" for i in range(1, 5)),
        *(f"BA_{i}" for i in range(1, 5)),
    }
    ind, s2 = compute_indices(df, design, bootstrap=100, seed=1)
    full = s2[(s2.output == "rms_e_free_um") & (s2.n_base == 512)].set_index(["parameter", "parameter_2"])
    s13 = full.loc[("plant.mass_ratio", "sensor.noise_um")]
    assert abs(s13.S2 - S13_TRUE) <= s13.S2_conf, (s13.S2, s13.S2_conf)
    s12 = full.loc[("plant.mass_ratio", "plant.k_env_ratio")]
    assert abs(s12.S2) <= s12.S2_conf
    assert len(full) == 6  # every pair once


def _linear_runner(specs, backend):
    return [
        {
            "status": "ok",
            "t_fail_s": None,
            "rms_e_free_um": 3.0 * s.point["plant.mass_ratio"] - 2.0 * s.point["sensor.noise_um"],
        }
        for s in specs
    ]


def test_morris_on_linear_model(tmp_path):
    d = tmp_path / "m"
    run_sweep(_config(method="morris", n=20), d, quiet=True, runner=_linear_runner, print_summary=False)
    ind, _, _ = sensitivity(d, bootstrap=50, quiet=True)
    full = ind[(ind.output == "rms_e_free_um") & (ind.n_base == 20)].set_index("parameter")
    # elementary effect per unit of the normalised range: slope * (hi - lo)
    np.testing.assert_allclose(full.mu_star["plant.mass_ratio"], 3.0 * 1.0, rtol=1e-9)
    np.testing.assert_allclose(full.mu_star["sensor.noise_um"], 2.0 * 14.0, rtol=1e-9)
    assert full.mu_star["plant.k_env_ratio"] == 0 and full.mu_star[DUMMY] == 0
    np.testing.assert_allclose(full.sigma.to_numpy(), 0, atol=1e-9)
    assert sorted(ind.n_base.unique()) == [5, 10, 20] and {"mu_star", "mu_star_conf", "sigma"} <= set(ind.columns)


# ---------------------------------------------------------------- failures and on_fail


def _failing_runner(specs, backend):
    """Ishigami; episodes with x1 > 2 'fail' (metric NaN, as a parked episode's would be)."""
    rows = []
    for s in specs:
        x1 = -math.pi + 2 * math.pi * (s.point["plant.mass_ratio"] - 0.5)
        bad = x1 > 2.0
        rows.append(
            {
                "status": "qp_infeasible" if bad else "ok",
                "t_fail_s": 0.1 if bad else None,
                "rms_e_free_um": math.nan if bad else ishigami(s.point),
            }
        )
    return rows


@pytest.fixture(scope="module")
def failing_dirs(tmp_path_factory):
    base = tmp_path_factory.mktemp("fail")
    out = {}
    for name, policy in (("error", "error"), ("worst", "worst"), ("number", 100.0)):
        d = base / name
        run_sweep(
            _config(n=64, design_extra={"on_fail": policy}), d, quiet=True, runner=_failing_runner, print_summary=False
        )
        out[name] = d
    return out


def test_on_fail_error_refuses_with_exit_2(failing_dirs, tmp_path):
    """A dataset the analysis cannot use as configured is the user's to fix (exit 2), not a crash."""
    r = CliRunner().invoke(app, ["sensitivity", str(failing_dirs["error"]), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2, r.output
    assert "status != ok" in r.stderr and "on_fail" in r.stderr and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["worst", "number"])
def test_on_fail_worst_and_number_fill_failed_rows(failing_dirs, name):
    df, design, _ = load_design(failing_dirs[name])
    Y, _, rates = responses(df, design, "lab_pd")
    failed = df.sort_values("design_row").status.to_numpy() != "ok"
    assert 0.05 < failed.mean() < 0.5 and rates["rms_e_free_um"] == pytest.approx(failed.mean())
    ok_max = df.loc[df.status == "ok", "rms_e_free_um"].max()
    fill = ok_max if name == "worst" else 100.0
    np.testing.assert_array_equal(Y["rms_e_free_um"].to_numpy()[failed], fill)
    np.testing.assert_array_equal(Y["failed"].to_numpy(), failed.astype(float))
    ind, _ = compute_indices(df, design, bootstrap=50)
    f = ind[(ind.output == "failed") & (ind.n_base == 64)].set_index("parameter")
    # failure depends on plant.mass_ratio only
    assert f.ST["plant.mass_ratio"] > 0.5 and abs(f.ST["sensor.noise_um"]) <= f.ST_conf["sensor.noise_um"] + 1e-12
    assert np.isfinite(ind.loc[ind.output == "rms_e_free_um", "ST"]).all()


def test_common_noise_averages_seeds_per_row(tmp_path):
    def noisy(specs, backend):
        return [{"status": "ok", "t_fail_s": None, "rms_e_free_um": ishigami(s.point) + 10.0 * s.seed} for s in specs]

    d = tmp_path / "n"
    run_sweep(_config(n=8, extra={"seeds": {"start": 0, "count": 3}}), d, quiet=True, runner=noisy, print_summary=False)
    df, design, _ = load_design(d)
    Y, X, _ = responses(df, design, "lab_pd")
    one = df[df.seed == 0].sort_values("design_row")
    np.testing.assert_allclose(Y["rms_e_free_um"].to_numpy(), one.rms_e_free_um.to_numpy() + 10.0, rtol=1e-12)
    np.testing.assert_array_equal(X[:, 0], one["plant.mass_ratio"].to_numpy())


# ---------------------------------------------------------------- bad input


def test_dataset_without_design_exits_2(tmp_path):
    cfg = validate_config(
        {"study": "g", "controllers": ["lab_pd"], "backend": "cpu", "grid": {"sensor.noise_um": [1, 5]}}
    )
    run_sweep(cfg, tmp_path / "g", quiet=True, runner=ishigami_runner_grid, print_summary=False)
    r = CliRunner().invoke(app, ["sensitivity", str(tmp_path / "g")])
    assert r.exit_code == 2 and "no design: section" in r.stderr and "Traceback" not in r.output
    assert [p.name for p in (tmp_path / "g").iterdir() if not p.name.startswith("part-")] == ["_manifest.json"]
    r = CliRunner().invoke(app, ["sensitivity", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "no such results directory" in r.stderr


def ishigami_runner_grid(specs, backend):
    return [{"status": "ok", "t_fail_s": None, "rms_e_free_um": 1.0} for _ in specs]


def test_latin_dataset_and_bad_options_exit_2(tmp_path, ishigami_run):
    d = tmp_path / "l"
    run_sweep(_config(method="latin", n=16), d, quiet=True, runner=ishigami_runner, print_summary=False)
    r = CliRunner().invoke(app, ["sensitivity", str(d)])
    assert r.exit_code == 2 and "latin design" in r.stderr
    for opt in (["--bootstrap", "1"], ["--seed", "0"]):
        r = CliRunner().invoke(app, ["sensitivity", str(ishigami_run[0]), *opt, "--out", str(tmp_path / "o")])
        assert r.exit_code == 2 and opt[0] in r.stderr and not (tmp_path / "o").exists()


def test_incomplete_dataset_is_refused(tmp_path):
    d = tmp_path / "p"
    calls = []

    def dying(specs, backend):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return ishigami_runner(specs, backend)

    cfg = _config(n=8, extra={"chunk_size": 10})
    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, d, quiet=True, runner=dying, print_summary=False)
    df, design, _ = load_design(d)
    with pytest.raises(SensitivityError, match="10 of the design's 48 rows"):
        responses(df, design, "lab_pd")


def test_per_row_noise_one_seed_per_row(tmp_path):
    def noisy(specs, backend):
        return [{"status": "ok", "t_fail_s": None, "rms_e_free_um": ishigami(s.point) + 0.01 * s.seed} for s in specs]

    d = tmp_path / "pr"
    cfg = _config(n=16, design_extra={"noise": "per_row"}, extra={"seeds": {"start": 5}})
    df = run_sweep(cfg, d, quiet=True, runner=noisy, print_summary=False)
    assert list(df.seed) == [5 + r for r in df.design_row] and len(df) == 16 * 6
    _, design, _ = load_design(d)
    Y, _, _ = responses(df, design, "lab_pd")
    np.testing.assert_allclose(
        Y["rms_e_free_um"].to_numpy(), df.sort_values("design_row").rms_e_free_um.to_numpy(), rtol=0
    )
