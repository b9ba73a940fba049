"""`mcengine report`: grouped mean ± std per controller and grid point, n, non-ok counts."""

from __future__ import annotations

import io
import math

import pandas as pd
import pytest
from typer.testing import CliRunner

from mcengine.analysis.report import _num
from mcengine.cli import app
from mcengine.config.schema import StudyConfig
from mcengine.sweep import run_sweep

CONFIG = {
    "study": "rep",
    "controllers": ["lab_pd", "preview_mpc"],
    "grid": {"sensor.noise_um": [5, 10]},
    "seeds": {"start": 0, "count": 3},
    "backend": "cpu",
    "chunk_size": 4,
}


def fake_runner(specs, backend):
    rows = []
    for s in specs:
        base = 100.0 if s.controller == "lab_pd" else 2.0
        bad = s.controller == "preview_mpc" and s.seed == 2 and s.point["sensor.noise_um"] == 10.0
        rows.append({
            "status": "qp_infeasible" if bad else "ok",
            "t_fail_s": 0.14 if bad else math.nan,
            "rms_e_free_um": math.nan if bad else base + s.point["sensor.noise_um"] + s.seed,
            "peak_force_contact_mN": math.nan if bad else 3.0 + 0.1 * s.seed,
        })
    return rows


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "o"
    df = run_sweep(StudyConfig.model_validate(CONFIG), out, runner=fake_runner, quiet=True, print_summary=False)
    return out, df


def test_table_has_controllers_means_and_counts(results):
    out, df = results
    r = CliRunner().invoke(app, ["report", str(out)])
    assert r.exit_code == 0, r.output
    text = r.stdout
    assert "lab_pd" in text and "preview_mpc" in text and "sensor.noise_um" in text
    ok = df[df.status == "ok"]
    for (ctrl, noise), grp in ok.groupby(["controller", "sensor.noise_um"]):
        mean, sd = grp.rms_e_free_um.mean(), grp.rms_e_free_um.std()
        assert f"{_num(mean)} ± {_num(sd)}" in text, (ctrl, noise)
    assert "qp_infeasible" in text  # a column counting non-ok episodes
    line = next(l for l in text.splitlines() if l.split()[:2] == ["preview_mpc", "10"])
    assert line.split()[2:5] == ["3", "2", "1"]  # n, ok, qp_infeasible
    assert "mean ± std" in text


def test_markdown_and_csv(results):
    out, df = results
    md = CliRunner().invoke(app, ["report", str(out), "--format", "markdown", "-m", "rms_e_free_um"])
    assert md.exit_code == 0
    table = [l for l in md.stdout.splitlines() if l.startswith("|")]
    assert table[0] == "| controller | sensor.noise_um | n | ok | qp_infeasible | rms_e_free_um |"
    assert len(table) == 2 + 4
    csv = CliRunner().invoke(app, ["report", str(out), "--format", "csv"])
    assert csv.exit_code == 0
    got = pd.read_csv(io.StringIO(csv.stdout))
    want = (
        df[df.status == "ok"].groupby(["controller", "sensor.noise_um"], sort=False)["peak_force_contact_mN"].mean()
    )
    for (ctrl, noise), v in want.items():
        row = got[(got.controller == ctrl) & (got["sensor.noise_um"] == noise)]
        assert row["peak_force_contact_mN_mean"].item() == pytest.approx(v)
    assert list(got.controller) == ["lab_pd", "lab_pd", "preview_mpc", "preview_mpc"]  # config order
    assert got["n"].tolist() == [3, 3, 3, 3]


def test_report_bad_usage_exits_2(results, tmp_path):
    out, _ = results
    for args, needle in (
        (["report", str(tmp_path / "missing")], "no such results directory"),
        (["report", str(tmp_path)], "no part-"),
        (["report", str(out), "--format", "xml"], "--format"),
        (["report", str(out), "-m", "rms_nope"], "rms_nope"),
    ):
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2 and needle in r.stderr and "Traceback" not in r.output, args


def test_sweep_prints_summary_on_stdout(tmp_path, capsys):
    run_sweep(StudyConfig.model_validate(CONFIG), tmp_path / "o", runner=fake_runner, quiet=True)
    text = capsys.readouterr().out
    assert "lab_pd" in text and "rms_e_free_um" in text and "qp_infeasible" in text
    assert " 106 " in text  # lab_pd at 5 µm: mean of 105, 106, 107
