"""`mcengine report`: grouped mean ± std per controller and grid point, n, non-ok counts."""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from mcengine.analysis.report import config_order, fmt_mean_std, informative
from mcengine.cli import app
from mcengine.config.schema import StudyConfig
from mcengine.studies.sweep import run_sweep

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
        rows.append(
            {
                "status": "qp_infeasible" if bad else "ok",
                "t_fail_s": 0.14 if bad else math.nan,
                "rms_e_free_um": math.nan if bad else base + s.point["sensor.noise_um"] + s.seed,
                "peak_force_contact_mN": math.nan if bad else 3.0 + 0.1 * s.seed,
            }
        )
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
        assert fmt_mean_std(mean, sd) in text, (ctrl, noise)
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
    want = df[df.status == "ok"].groupby(["controller", "sensor.noise_um"], sort=False)["peak_force_contact_mN"].mean()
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


def test_mean_std_format_two_significant_figures_of_the_std():
    assert fmt_mean_std(141.234, 3.4567) == "141.2 ± 3.5"
    assert fmt_mean_std(21.4712, 0.15) == "21.47 ± 0.15"
    assert fmt_mean_std(12345.6, 789.1) == "12350 ± 790"
    assert fmt_mean_std(0.5, 120.0) == "0.50 ± 120"  # the mean keeps 2 significant figures
    assert fmt_mean_std(21.4712, 0.0004) == "21.471 ± 4.0e-04"  # and at most 5
    assert fmt_mean_std(2.5e-5, 1e-6) == "2.50e-05 ± 1.0e-06"
    assert fmt_mean_std(7.5, 0.0) == "7.5 ± 0"
    assert fmt_mean_std(3.577, math.nan) == "3.577" and fmt_mean_std(math.nan, math.nan) == "n/a"


CONST_CONFIG = {
    "study": "const",
    "controllers": ["preview_mpc", "lab_pd", "impedance"],  # not alphabetical
    "grid": {"sensor.noise_um": [10, 5]},  # not sorted
    "seeds": {"start": 0, "count": 2},
    "backend": "cpu",
    "chunk_size": 5,
}


def const_runner(specs, backend):
    return [
        {
            "status": "ok",
            "t_fail_s": math.nan,
            "rms_e_free_um": 10.0 + s.seed + s.point["sensor.noise_um"],
            "peak_edot_free_mm_s": math.nan,  # never a value
            "fallback_rate": 0.0,  # the same everywhere
            "steps": 4000,
        }
        for s in specs
    ]


@pytest.fixture(scope="module")
def const_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("const") / "o"
    run_sweep(StudyConfig.model_validate(CONST_CONFIG), out, runner=const_runner, quiet=True, print_summary=False)
    return out


def test_report_drops_empty_and_constant_columns_and_names_them(const_results):
    r = CliRunner().invoke(app, ["report", str(const_results)])
    assert r.exit_code == 0, r.output
    head = next(l for l in r.stdout.splitlines() if l.strip().startswith("controller"))
    assert head.split() == ["controller", "sensor.noise_um", "n", "ok", "rms_e_free_um"]
    note = r.stdout.strip().splitlines()[-1]
    assert note.startswith("not shown (--all shows them):")
    assert "peak_edot_free_mm_s" in note and "fallback_rate = 0" in note and "steps = 4000" in note
    full = CliRunner().invoke(app, ["report", str(const_results), "--all"])
    assert full.exit_code == 0 and "not shown" not in full.stdout
    for col in ("peak_edot_free_mm_s", "fallback_rate", "steps"):
        assert col in full.stdout
    csv = CliRunner().invoke(app, ["report", str(const_results), "--format", "csv"])
    assert "steps_mean" in csv.stdout and "not shown" not in csv.stdout  # csv: every column
    chosen = CliRunner().invoke(app, ["report", str(const_results), "-m", "steps"])
    assert chosen.exit_code == 0 and "steps" in chosen.stdout and "not shown" not in chosen.stdout


def test_report_rows_in_config_order(const_results):
    r = CliRunner().invoke(app, ["report", str(const_results)])
    rows = [
        l.split()[:2] for l in r.stdout.splitlines() if l.split()[:1] in (["preview_mpc"], ["lab_pd"], ["impedance"])
    ]
    assert rows == [[c, n] for c in ("preview_mpc", "lab_pd", "impedance") for n in ("10", "5")]


def test_config_order_sorts_by_the_listed_order():
    df = pd.DataFrame(
        {
            "controller": ["b", "a", "c", "b", "a", "x"],
            "g.v_um": [5.0, 10.0, 5.0, 10.0, 5.0, 5.0],
            "episode_id": range(6),
        }
    )
    cfg = {"controllers": ["c", "b", "a"], "grid": {"g.v_um": [10.0, 5.0]}}
    got = config_order(df, ["g.v_um"], cfg)
    assert list(zip(got.controller, got["g.v_um"])) == [
        ("c", 5.0),
        ("b", 10.0),
        ("b", 5.0),
        ("a", 10.0),
        ("a", 5.0),
        ("x", 5.0),  # not in the config: after the listed ones
    ]
    assert config_order(df, ["g.v_um"], None) is df


def test_informative_splits_columns():
    df = pd.DataFrame(
        {"status": ["ok", "ok", "diverged"], "a": [1.0, 2.0, 3.0], "b": [math.nan, math.nan, 1.0], "c": [4.0, 4.0, 9.0]}
    )
    kept, empty, constant = informative(df, ["a", "b", "c"])
    assert kept == ["a"] and empty == ["b"] and constant == {"c": 4.0}  # over the ok episodes only


# --------------------------------------------------------------------------- report --plot


def test_report_plot_writes_png_and_prints_path(results, tmp_path):
    out, _ = results
    r = CliRunner().invoke(app, ["report", str(out), "--plot", "rms_e_free_um"])
    assert r.exit_code == 0, r.output
    png = out.parent / f"{out.name}_rms_e_free_um_vs_sensor.noise_um.png"
    assert r.stdout.strip() == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    target = tmp_path / "f" / "force.png"
    r = CliRunner().invoke(
        app, ["report", str(out), "--plot", "peak_force_contact_mN", "--x", "sensor.noise_um", "--out", str(target)]
    )
    assert r.exit_code == 0 and r.stdout.strip() == str(target) and target.is_file()
    assert not [p for p in out.iterdir() if p.suffix == ".png"]  # nothing inside the dataset directory


ABLATION_CONFIG = {
    "study": "abl",
    "controllers": ["neither", "preview_only", "offset_free_only", "full"],
    "seeds": {"start": 0, "count": 3},
    "backend": "cpu",
}


def ablation_runner(specs, backend):
    base = {
        "neither": (21.0, 147.0),
        "preview_only": (7.0, 125.0),
        "offset_free_only": (21.0, 32.0),
        "full": (7.0, 1.1),
    }
    return [
        {
            "status": "diverged" if (s.controller == "full" and s.seed == 2) else "ok",
            "t_fail_s": math.nan,
            "rms_e_free_um": base[s.controller][0] + 0.1 * s.seed,
            "rms_e_contact_um": base[s.controller][1] * (1 + 0.01 * s.seed),
            "peak_force_contact_mN": 3.0 + 0.1 * s.seed,
            "fallback_rate": 0.0,
        }
        for s in specs
    ]


@pytest.fixture(scope="module")
def ablation_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("abl") / "abl"
    run_sweep(StudyConfig.model_validate(ABLATION_CONFIG), out, runner=ablation_runner, quiet=True, print_summary=False)
    return out


def test_report_plot_bars_for_a_study_without_grid(ablation_results, tmp_path, monkeypatch):
    import matplotlib.axes
    from PIL import Image

    drawn = []
    orig = matplotlib.axes.Axes.barh
    monkeypatch.setattr(
        matplotlib.axes.Axes, "barh", lambda self, y, w, *a, **k: drawn.append(list(w)) or orig(self, y, w, *a, **k)
    )
    ticks = []
    orig_ticks = matplotlib.axes.Axes.set_yticks
    monkeypatch.setattr(
        matplotlib.axes.Axes,
        "set_yticks",
        lambda self, t, labels=None, **k: ticks.append(list(labels or [])) or orig_ticks(self, t, labels, **k),
    )
    r = CliRunner().invoke(app, ["report", str(ablation_results), "--plot", "main"])
    assert r.exit_code == 0, r.output
    png = ablation_results.parent / "abl_main_bars.png"
    assert r.stdout.strip() == str(png)
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 300
    # the headline metrics that vary (fallback_rate is 0 everywhere): one panel each
    assert len(drawn) == 3
    assert drawn[1] == pytest.approx([147.0 * 1.01, 125.0 * 1.01, 32.0 * 1.01, 1.1 * 1.005])  # ok seeds' mean
    assert ticks[0] == ABLATION_CONFIG["controllers"]  # config order
    one = tmp_path / "one.png"
    r = CliRunner().invoke(
        app, ["report", str(ablation_results), "--plot", "rms_e_contact_um", "--log", "-o", str(one)]
    )
    assert r.exit_code == 0 and one.is_file(), r.output
    r = CliRunner().invoke(app, ["report", str(ablation_results), "--plot", "rms_e_free_um", "--x", "sensor.noise_um"])
    assert r.exit_code == 2 and "--x" in r.stderr


def test_report_plot_bars_on_a_grid_study(results, tmp_path):
    target = tmp_path / "bars.png"
    r = CliRunner().invoke(app, ["report", str(results[0]), "--plot", "rms_e_free_um", "--bars", "-o", str(target)])
    assert r.exit_code == 0 and target.is_file(), r.output
    two = tmp_path / "two.png"
    r = CliRunner().invoke(
        app, ["report", str(results[0]), "--plot", "rms_e_free_um,peak_force_contact_mN", "-o", str(two)]
    )
    assert r.exit_code == 0 and two.is_file(), r.output


def test_report_plot_bad_usage_exits_2_and_writes_nothing(results, tmp_path):
    out, _ = results
    before = sorted(out.parent.glob("*.png"))
    for args, needles in (
        (["--plot", "rms_nope"], ("--plot", "rms_nope", "rms_e_free_um", "peak_force_contact_mN")),
        (["--plot", "rms_e_free_um", "--x", "plant.mass_ratio"], ("--x", "plant.mass_ratio", "sensor.noise_um")),
        (["--plot", "sensor.noise_um"], ("--plot", "choose from")),
        (["--plot", "rms_e_free_um", "--out", str(tmp_path / "x.pdf")], ("--out", ".png")),
        (["--x", "sensor.noise_um"], ("--plot",)),
        (["--log"], ("--plot",)),
        (["--plot", ","], ("--plot",)),
        (["--plot", "rms_e_free_um", "-m", "rms_e_free_um"], ("--metrics",)),
        (["--plot", "rms_e_free_um", "--format", "csv"], ("--format",)),
    ):
        r = CliRunner().invoke(app, ["report", str(out), *args])
        assert r.exit_code == 2 and "Traceback" not in r.output, (args, r.output)
        assert all(n in r.stderr for n in needles), (args, r.stderr)
    assert not list(tmp_path.iterdir()) and sorted(out.parent.glob("*.png")) == before


# --------------------------------------------------------------------------- reproduce report


def _study_runner(specs, backend):
    """Fake episode rows for the noise, slip and ablation studies (metric shapes like the real ones)."""
    rows = []
    for s in specs:
        noise = s.point.get("sensor.noise_um", 5.0)
        slip = s.point.get("surface.slip_x_um", 150.0)
        if s.controller == "no_row":
            shear = 0.11 * noise + 0.01 * s.seed
        elif s.controller == "axial_only":
            shear = slip / 110.0
        else:
            shear = 0.25 + 0.01 * noise + 0.01 * s.seed
        bad = s.controller == "coupled_hard" and noise == 10.0 and s.seed == 1
        rows.append(
            {
                "status": "qp_infeasible" if bad else "ok",
                "t_fail_s": 0.5 if bad else math.nan,
                "peak_shear_contact_mm_s": math.nan if bad else shear,
                "shear_violation_contact_ms": math.nan if bad else (3.0 if shear > 0.8 else 0.0),
                "rms_lat_contact_um": 1.5,
                "rms_e_free_um": 21.0 - 14.0 * ("preview" in s.controller or s.controller == "full") + 0.1 * s.seed,
                "rms_e_contact_um": {"neither": 146.0, "preview_only": 125.0, "offset_free_only": 32.0}.get(
                    s.controller, 1.0
                ),
                "peak_edot_contact_mm_s": 0.1,
                "peak_force_contact_mN": 3.6,
            }
        )
    return rows


STUDY_CONFIGS = {
    "noise": {
        "study": "noise",
        "plant": {"dof": 3},
        "controllers": ["no_row", "coupled_hard", "coupled_soft"],
        "grid": {"sensor.noise_um": [5.0, 10.0]},
        "seeds": {"start": 0, "count": 3},
    },
    "slip": {
        "study": "slip",
        "plant": {"dof": 3},
        "controllers": ["axial_only", "coupled_hard"],
        "zip": {"surface.slip_x_um": [50.0, 150.0], "surface.slip_y_um": [33.0, 100.0]},
        "seeds": {"start": 0, "count": 1},
    },
    "ablation": {
        "study": "ablation",
        "controllers": ["neither", "preview_only", "offset_free_only", "full"],
        "seeds": {"start": 0, "count": 3},
    },
}


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    for name, cfg in STUDY_CONFIGS.items():
        run_sweep(
            StudyConfig.model_validate({**cfg, "backend": "cpu"}),
            root / name,
            runner=_study_runner,
            quiet=True,
            print_summary=False,
        )
    return root


def _section(text: str, study: str) -> str:
    start = text.index(f"## {study} ")
    nxt = text.find("\n## ", start + 1)
    return text[start : nxt if nxt >= 0 else len(text)]


def test_reproduce_report_embeds_figures_under_their_tables(studies, tmp_path):
    from mcengine.studies import reproduce

    trace = tmp_path / "traces_1dof.png"  # a figure made elsewhere (mcengine run), outside the results
    trace.write_bytes(b"\x89PNG\r\n\x1a\n")
    text = reproduce.report(
        studies,
        ("ablation", "slip", "noise", "table1"),
        extra_figures={"noise": [("extra noise fig", studies / "x.png")], "table1": [("1-DOF traces", trace)]},
    )
    for study, png in (
        ("noise", "noise_envelope.png"),
        ("ablation", "ablation_bars.png"),
        ("slip", "slip_peak_shear.png"),
    ):
        sec = _section(text, study)
        table_end = sec.rindex("|")
        assert sec.index(f"]({png})") > table_end, study  # embedded below its table, path relative to REPORT.md
        assert (studies / png).read_bytes()[:4] == b"\x89PNG", png
    assert "![extra noise fig](x.png)" in _section(text, "noise")
    # a study with extra figures but no dataset gets a figures-only section
    assert "## table1\n" in text and f"![1-DOF traces]({os.path.relpath(trace, studies)})" in text
    assert not list((studies / "noise").glob("*.png"))  # figures beside REPORT.md, not in the datasets


def test_reproduce_noise_table_cells(studies):
    from mcengine.studies import reproduce

    text = reproduce.report(studies, ("noise",), draw=False)
    assert "![" not in text
    lines = {l.split(" | ")[0].lstrip("| "): l for l in text.splitlines() if l.startswith("| ")}
    # no_row at 10 µm: shears 1.1, 1.11, 1.12 -> mean ± std, worst, 3/3 violating; paper (0.988), (1.175), 10/10
    row = lines["no_row 10 um"].split(" | ")
    assert row[1:3] == ["3", "ok 3"]
    assert row[3] == f"{fmt_mean_std(1.11, 0.01)} (0.988)" == "1.110 ± 0.010 (0.988)"
    assert row[4] == "1.12 (1.175)" and row[5].rstrip(" |") == "3/3 (10/10)"
    bad = lines["coupled_hard 10 um"].split(" | ")
    assert bad[2] == "ok 2, qp_infeasible 1 at 0.5 s" and bad[5].rstrip(" |") == "0/3 (1/10)"
    assert lines["no_row 5 um"].split(" | ")[5].rstrip(" |") == "0/3 (0/10)"  # 0.55..0.57 < 0.8


def test_study_table_shares_the_report_formatter(studies):
    from mcengine.analysis.paper import study_table
    from mcengine.results.store import read_results

    df, _ = read_results(studies / "ablation")
    table = study_table("ablation", df)
    full = df[df.controller == "full"].rms_e_free_um
    assert f"| full | 3 | ok 3 | {fmt_mean_std(full.mean(), full.std())} (11.4) |" in table
    assert table.splitlines()[0] == (
        "| row | n | status | rms_e_free_um | rms_e_contact_um | peak_edot_contact_mm_s | peak_force_contact_mN |"
    )
    # a study the paper has no numbers for: the main metrics present, no paper cells
    other = study_table("mystudy", df)
    assert (
        other.splitlines()[0].startswith("| row | n | status | rms_e_free_um | rms_e_contact_um |") and "(" not in other
    )


def test_reproduce_unknown_study_exits_2(tmp_path):
    r = CliRunner().invoke(app, ["reproduce", "--only", "table1,tabel3", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "tabel3" in r.stderr and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()


def test_reproduce_report_notes_a_figure_it_cannot_draw(studies, tmp_path, monkeypatch):
    from mcengine.results.store import read_results
    from mcengine.studies import reproduce

    df, meta = read_results(studies / "noise")
    (tmp_path / "noise").mkdir()
    # a dataset that lacks a column the figure needs (reproduce reads it through read_results)
    monkeypatch.setattr(reproduce, "read_results", lambda d: (df.drop(columns="shear_violation_contact_ms"), meta))
    text = reproduce.report(tmp_path, ("noise",))
    assert (
        "_noise_envelope.png not drawn: noise_envelope: the table has no column(s) shear_violation_contact_ms" in text
    )
    assert "![" not in text and not list(tmp_path.glob("*.png"))
    assert "| no_row 10 um | 3 | ok 3 |" in text and "n/a (10/10)" in text  # the table still comes


def test_reproduce_main_writes_report_and_figures(studies, tmp_path, monkeypatch, capsys):
    import json
    import shutil

    from mcengine.studies import reproduce

    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # main reads configs/<study>.yaml
    out = tmp_path / "results"
    shutil.copytree(studies / "noise", out / "noise")
    swept = []
    monkeypatch.setattr("mcengine.studies.sweep.run_sweep", lambda cfg, d, **k: swept.append((cfg.study, d)))
    assert reproduce.main(only=["noise"], out_dir=out) == 0
    assert swept == [("noise", out / "noise")]
    report_md = (out / "REPORT.md").read_text()
    assert "## noise " in report_md and "![Sensor-noise envelope" in report_md and "(noise_envelope.png)" in report_md
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last == {"report": str(out / "REPORT.md"), "figures": [str(out / "noise_envelope.png")]}
