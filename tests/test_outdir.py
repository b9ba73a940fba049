"""Issue 35 §2, "nothing computed that cannot be written": one output-directory policy
(mcengine.results.outdir) and one runtime check (mcengine.studies.preflight) for every command.

Every refusal here exits 2 *before any compute*: the compute entry point of each command
is replaced by one that fails the test if called. No real rollout runs in this file.
"""

from __future__ import annotations

import math
import re
import textwrap
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

import mcengine.rollout
from mcengine.cli import app
from mcengine.config.schema import StudyConfig
from mcengine.results import outdir
from mcengine.results.store import ResultsDirError

REPO = Path(__file__).resolve().parents[1]

BOUNDARY = """\
study: bt
controllers: [preview_mpc]
boundary:
  parameter: plant.mass_ratio
  bracket: [0.3, 0.8]
  condition: status != ok
  tol: 1.0e-2
  k: 4
seeds: {start: 0, count: 1}
backend: cpu
"""

PLAIN = "study: plain\ncontrollers: [preview_mpc]\nbackend: cpu\nseeds: {start: 0, count: 2}\n"


def _cli(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def _write(tmp_path: Path, text: str, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _fake_boundary_runner(specs, backend="cpu", devices="all"):
    """status != ok below mass_ratio 0.5123."""
    rows = []
    for s in specs:
        bad = s.params.plant.mass_ratio < 0.5123
        rows.append(
            {
                "status": "qp_infeasible" if bad else "ok",
                "t_fail_s": 0.1 if bad else math.nan,
                "rms_e_contact_um": math.nan if bad else 1.0,
            }
        )
    return rows


def _never(*a, **k):
    raise AssertionError("computed although the output cannot be written")


@pytest.fixture
def file_parent(tmp_path):
    """An --out whose parent is a regular file: unwritable even for root."""
    f = tmp_path / "a_file"
    f.write_text("x")
    return f / "out"


@pytest.fixture
def fake_dataset(tmp_path):
    """A directory that looks like a sweep dataset to pyarrow (names only: nothing reads it here)."""
    d = tmp_path / "ds"
    d.mkdir()
    (d / "_manifest.json").write_text("{}")
    (d / "part-00000.parquet").write_bytes(b"PAR1")
    return d


# --------------------------------------------------------------------------- the policy (unit)


def test_layout_constants_match_the_store():
    from mcengine.results import store

    assert outdir.MANIFEST_NAME == store.MANIFEST_NAME
    assert outdir.PART_RE.pattern == store.PART_RE.pattern


def test_empty_path_refused():
    for bad in ("", "  "):
        with pytest.raises(ResultsDirError, match="empty path"):
            outdir.prepare(bad)
        with pytest.raises(ResultsDirError, match="empty path"):
            outdir.choose(bad, None, Path("results/x"))
    with pytest.raises(ResultsDirError, match="`out`"):
        outdir.choose(None, "", Path("results/x"))
    assert outdir.choose(None, None, Path("results/x")).path == Path("results/x")


def test_unwritable_parent_refused_naming_the_path(file_parent):
    with pytest.raises(ResultsDirError) as e:
        outdir.prepare(file_parent)
    assert str(file_parent) in str(e.value) and "not a directory" in str(e.value)
    with pytest.raises(ResultsDirError):
        outdir.check(file_parent.parent)  # the file itself


def test_dataset_and_its_visible_subdirectories_refused(fake_dataset):
    for bad in (fake_dataset, fake_dataset / "sub", fake_dataset / "sub" / "deeper", fake_dataset / "sub" / ".."):
        with pytest.raises(ResultsDirError, match="sweep dataset"):
            outdir.check(bad)
    for ok in (
        fake_dataset / "_sensitivity",
        fake_dataset / ".hidden" / "x",
        fake_dataset / "_a" / "b",
        fake_dataset.parent / "elsewhere",
    ):
        outdir.check(ok)
    outdir.check(fake_dataset, allow_dataset=True)  # the sweep resuming its own dataset
    with pytest.raises(ResultsDirError):
        outdir.check(fake_dataset / "nested", allow_dataset=True)  # a sweep inside another
    assert outdir.dataset_containing(fake_dataset / "sub") == fake_dataset.resolve()
    assert outdir.dataset_containing(fake_dataset / "_sensitivity") is None


def test_prepare_creates_and_probes_and_writing_cleans_up_on_failure(tmp_path):
    o = outdir.prepare(tmp_path / "a" / "b")
    assert o.path.is_dir() and list(o.path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with outdir.writing(tmp_path / "x" / "y"):
            raise RuntimeError("compute failed")
    assert not (tmp_path / "x").exists()
    with outdir.writing(tmp_path / "k") as o:
        (o.path / "f").write_text("kept")
    assert (tmp_path / "k" / "f").exists()


def test_check_writes_nothing(tmp_path):
    outdir.check(tmp_path / "new" / "deep")
    assert not (tmp_path / "new").exists()


# --------------------------------------------------------------------------- --out under a regular file


def test_run_unwritable_out_exits_2_before_compute(tmp_path, file_parent, monkeypatch):
    monkeypatch.setattr("mcengine.studies.run.run_traces", _never)
    r = _cli("run", _write(tmp_path, PLAIN), "--out", file_parent)
    assert r.exit_code == 2, r.output
    assert str(file_parent) in r.stderr


def test_boundary_unwritable_out_exits_2_before_compute(tmp_path, file_parent, monkeypatch):
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _never)
    r = _cli("boundary", _write(tmp_path, BOUNDARY), "--out", file_parent)
    assert r.exit_code == 2, r.output
    assert str(file_parent) in r.stderr


def test_gradient_unwritable_out_exits_2_before_compute(file_parent, monkeypatch):
    from mcengine.studies import gradient as G

    monkeypatch.setattr(G, "differentiate", _never)
    r = _cli("gradient", REPO / "configs/gradient_demo.yaml", "--out", file_parent)
    assert r.exit_code == 2, r.output
    assert str(file_parent) in r.stderr


def test_sensitivity_unwritable_out_or_file_exits_2_before_analysis(tmp_path, file_parent, monkeypatch):
    from mcengine.analysis import sensitivity as sens

    monkeypatch.setattr(sens, "load_design", _never)
    monkeypatch.setattr(sens, "compute_indices", _never)
    d = tmp_path / "results"
    d.mkdir()
    for out in (file_parent, file_parent.parent):  # under a file; an existing file
        r = _cli("sensitivity", d, "--out", out)
        assert r.exit_code == 2, r.output
        assert str(out) in r.stderr


def test_reproduce_unwritable_out_exits_2_before_compute(file_parent, monkeypatch):
    monkeypatch.chdir(REPO)  # reproduce reads configs/<study>.yaml
    monkeypatch.setattr("mcengine.studies.sweep.run_sweep", _never)
    r = _cli("reproduce", "--only", "table1", "--out", file_parent)
    assert r.exit_code == 2, r.output
    assert str(file_parent) in r.stderr


def test_sweep_unwritable_out_exits_2_before_compute(tmp_path, file_parent, monkeypatch):
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _never)
    r = _cli("sweep", _write(tmp_path, PLAIN), "--out", file_parent)
    assert r.exit_code == 2, r.output
    assert str(file_parent) in r.stderr


# --------------------------------------------------------------------------- --out ""


@pytest.mark.parametrize("command", ["sweep", "run", "boundary", "gradient", "sensitivity", "reproduce"])
def test_empty_out_refused(tmp_path, monkeypatch, command):
    from mcengine.analysis import sensitivity as sens
    from mcengine.studies import gradient as G

    monkeypatch.setattr(mcengine.rollout, "run_episodes", _never)
    monkeypatch.setattr("mcengine.studies.run.run_traces", _never)
    monkeypatch.setattr(G, "differentiate", _never)
    monkeypatch.setattr(sens, "load_design", _never)
    monkeypatch.setattr("mcengine.studies.sweep.run_sweep", _never)
    first = {
        "sweep": [_write(tmp_path, PLAIN)],
        "run": [_write(tmp_path, PLAIN)],
        "boundary": [_write(tmp_path, BOUNDARY, "b.yaml")],
        "gradient": [REPO / "configs/gradient_demo.yaml"],
        "sensitivity": [tmp_path],
        "reproduce": [],
    }[command]
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(REPO if command == "reproduce" else work)
    r = _cli(command, *first, "--out", "")
    assert r.exit_code == 2, r.output
    assert "empty path" in r.stderr
    assert list(work.iterdir()) == []


# --------------------------------------------------------------------------- sensitivity into a dataset


def test_sensitivity_into_the_dataset_refused(fake_dataset, monkeypatch):
    from mcengine.analysis import sensitivity as sens

    monkeypatch.setattr(sens, "load_design", _never)
    before = _tree(fake_dataset)
    for out in (fake_dataset, fake_dataset / "indices"):
        r = _cli("sensitivity", fake_dataset, "--out", out)
        assert r.exit_code == 2, r.output
        assert "sweep dataset" in r.stderr and str(fake_dataset) in r.stderr
    assert _tree(fake_dataset) == before


def test_sensitivity_default_under_underscore_passes_the_policy(fake_dataset, monkeypatch):
    from mcengine.analysis import sensitivity as sens
    from mcengine.config.schema import ConfigError

    def stop(d):
        raise ConfigError("reached the dataset")

    monkeypatch.setattr(sens, "load_design", stop)
    r = _cli("sensitivity", fake_dataset)
    assert r.exit_code == 2 and "reached the dataset" in r.stderr, r.output
    assert not (fake_dataset / "_sensitivity").exists()  # nothing created before the dataset read


# --------------------------------------------------------------------------- another config's results


def test_boundary_keeps_another_configs_results_without_force(tmp_path, monkeypatch):
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _fake_boundary_runner)
    cfg = _write(tmp_path, BOUNDARY)
    out = tmp_path / "o"
    assert _cli("boundary", cfg, "--out", out).exit_code == 0
    r = _cli("boundary", cfg, "--out", out)  # the same config: a deterministic rerun overwrites
    assert r.exit_code == 0, r.output
    first = (out / "boundary.parquet").read_bytes()
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _never)
    r = _cli("boundary", cfg, "boundary.tol=2e-2", "--out", out)
    assert r.exit_code == 2, r.output
    assert "boundary.parquet" in r.stderr and "--force" in r.stderr
    assert len(re.findall(r"\b[0-9a-f]{12}\b", r.stderr)) == 2  # both hashes' prefixes
    assert (out / "boundary.parquet").read_bytes() == first
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _fake_boundary_runner)
    r = _cli("boundary", cfg, "boundary.tol=2e-2", "--out", out, "--force")
    assert r.exit_code == 0, r.output
    assert pd.read_parquet(out / "boundary.parquet").attrs["mcengine.config"]["boundary"]["tol"] == 2e-2


def test_gradient_keeps_another_configs_results_without_force(tmp_path, monkeypatch):
    from mcengine.studies import gradient as G

    monkeypatch.setattr(G, "differentiate", lambda pb, quiet=True: {})
    monkeypatch.setattr(
        G,
        "gradient_table",
        lambda pb, res: pd.DataFrame(
            {
                "controller": [pb.controller],
                "parameter": ["p"],
                "output": ["o"],
                "p": [1.0],
                "value": [1.0],
                "derivative": [1.0],
                "fd": [1.0],
                "fd_err": [0.0],
                "rel_diff": [0.0],
                "seed_mean": [1.0],
                "seed_std": [0.0],
            }
        ),
    )
    demo = REPO / "configs/gradient_demo.yaml"
    out = tmp_path / "o"
    assert _cli("gradient", demo, "--out", out).exit_code == 0
    assert _cli("gradient", demo, "--out", out).exit_code == 0  # same config: overwritten
    r = _cli("gradient", demo, "gradient.fd_step=2e-3", "--out", out)
    assert r.exit_code == 2, r.output
    assert "gradient.parquet" in r.stderr and "--force" in r.stderr
    r = _cli("gradient", demo, "gradient.fd_step=2e-3", "--out", out, "--force")
    assert r.exit_code == 0, r.output
    assert pd.read_parquet(out / "gradient.parquet").attrs["mcengine.config"]["gradient"]["fd_step"] == 2e-3


def test_run_keeps_another_configs_traces_without_force(tmp_path, monkeypatch):
    calls = []

    def fake_traces(config, seed=None):
        calls.append(config.study)
        return [{"status": "ok", "t_fail_s": math.nan}], pd.DataFrame({"tick": [0], "seed": [0]})

    monkeypatch.setattr("mcengine.studies.run.run_traces", fake_traces)
    monkeypatch.setattr("mcengine.analysis.figures.traces_1dof", lambda table, path: Path(path))
    cfg = _write(tmp_path, PLAIN)
    out = tmp_path / "o"
    assert _cli("run", cfg, "--out", out).exit_code == 0
    assert _cli("run", cfg, "--out", out, "--seed", "1").exit_code == 0  # same config, another seed
    r = _cli("run", cfg, "seeds.count=3", "--out", out)
    assert r.exit_code == 2 and "traces.parquet" in r.stderr, r.output
    assert _cli("run", cfg, "seeds.count=3", "--out", out, "--force").exit_code == 0
    assert len(calls) == 3


# --------------------------------------------------------------------------- one runtime check


def test_boundary_bad_devices_exit_2_as_sweep(tmp_path, monkeypatch):
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _never)
    cfg = _write(tmp_path, BOUNDARY)
    out = tmp_path / "o"
    for command in ("boundary", "sweep"):
        c = cfg if command == "boundary" else _write(tmp_path, PLAIN, "p.yaml")
        r = _cli(command, c, "backend=jax", "devices=4096", "--out", out)
        assert r.exit_code == 2, (command, r.output)
        assert "`devices`" in r.stderr
    assert not out.exists()


def test_run_negative_seed_exit_2(tmp_path, monkeypatch):
    monkeypatch.setattr("mcengine.studies.run.run_traces", _never)
    r = _cli("run", _write(tmp_path, PLAIN), "--seed", "-1", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "--seed" in r.stderr, r.output
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- dry run


def test_sweep_dry_run_prints_plan_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(mcengine.rollout, "run_episodes", _never)
    monkeypatch.chdir(tmp_path)
    cfg = _write(tmp_path, PLAIN + "grid: {sensor.noise_um: [5, 10, 20]}\n")
    before = _tree(tmp_path)
    r = _cli("sweep", cfg, "chunk_size=4", "--dry-run")
    assert r.exit_code == 0, r.output
    assert "episodes 6 in 2 chunks of 4" in r.stdout and "3 grid points" in r.stdout
    r = _cli("sweep", cfg, "--dry-run", "--out", tmp_path / "new" / "deep")
    assert r.exit_code == 0, r.output
    r = _cli("boundary", _write(tmp_path, BOUNDARY, "b.yaml"), "--dry-run")
    assert r.exit_code == 0 and "targets" in r.stdout, r.output
    assert _tree(tmp_path) == before | {"b.yaml"}


def test_sweep_dry_run_bad_input_exit_2(tmp_path, file_parent):
    cfg = _write(tmp_path, PLAIN)
    assert _cli("sweep", cfg, "seeds.count=0", "--dry-run").exit_code == 2
    assert _cli("sweep", cfg, "--dry-run", "--out", file_parent).exit_code == 2


def test_sweep_dry_run_reads_an_existing_dataset_without_writing(tmp_path):
    from mcengine.studies.sweep import run_sweep

    cfg = _write(tmp_path, PLAIN)
    out = tmp_path / "o"
    run_sweep(
        StudyConfig.model_validate(
            {"study": "plain", "controllers": ["preview_mpc"], "backend": "cpu", "seeds": {"start": 0, "count": 2}}
        ),
        out,
        runner=lambda specs, b: [{"status": "ok", "t_fail_s": math.nan, "m": 1.0} for _ in specs],
        quiet=True,
        print_summary=False,
    )
    stamp = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    r = _cli("sweep", cfg, "--dry-run", "--out", out)
    assert r.exit_code == 0, r.output
    r = _cli("sweep", cfg, "seeds.count=3", "--dry-run", "--out", out)  # another config: refused, as the sweep
    assert r.exit_code == 2, r.output
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()} == stamp


# --------------------------------------------------------------------------- verify


def test_verify_prints_summary_or_exits_2(tmp_path, monkeypatch):
    from mcengine.results import store

    monkeypatch.setattr(store, "verify_dataset", lambda d: f"{d}: 2 parts, 10 rows, all as committed", raising=False)
    r = _cli("verify", tmp_path)
    assert r.exit_code == 0 and "all as committed" in r.stdout, r.output

    def bad(d):
        raise ResultsDirError(f"{d}: part-00001.parquet is truncated")

    monkeypatch.setattr(store, "verify_dataset", bad, raising=False)
    r = _cli("verify", tmp_path)
    assert r.exit_code == 2 and "part-00001.parquet" in r.stderr, r.output


# --------------------------------------------------------------------------- MUJOCO_LOG.TXT


def test_mujoco_warning_is_a_python_warning_not_a_log_file(tmp_path, monkeypatch):
    import mujoco

    from mcengine.params import PlantParams
    from mcengine.plant.model import CPlant, MujocoWarning

    monkeypatch.chdir(tmp_path)
    plant = CPlant(PlantParams())
    plant.data.qvel[:] = float("nan")  # MuJoCo C warns (bad qvel) and resets the state
    with pytest.warns(MujocoWarning, match="QVEL"):
        mujoco.mj_step(plant.model, plant.data)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------- corrupt datasets (needs the store's read_results)


@pytest.fixture
def truncated(tmp_path):
    """A grid dataset of 2 parts whose second part is cut in half."""
    from mcengine.studies.sweep import run_sweep

    out = tmp_path / "ds"
    cfg = StudyConfig.model_validate(
        {
            "study": "tr",
            "controllers": ["preview_mpc"],
            "backend": "cpu",
            "grid": {"sensor.noise_um": [5, 10]},
            "seeds": {"start": 0, "count": 2},
            "chunk_size": 2,
        }
    )
    run_sweep(
        cfg,
        out,
        runner=lambda specs, b: [{"status": "ok", "t_fail_s": math.nan, "rms_e_free_um": 1.0} for _ in specs],
        quiet=True,
        print_summary=False,
    )
    part = out / "part-00001.parquet"
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    return out, part.name


@pytest.mark.parametrize(
    "extra", [[], ["--metrics", "rms_e_free_um"], ["--plot", "rms_e_free_um"]], ids=["table", "metrics", "plot"]
)
def test_report_on_a_truncated_part_exits_2_naming_it(truncated, extra):
    out, part = truncated
    r = _cli("report", out, *extra)
    assert r.exit_code == 2, r.output
    assert part in r.stderr and "--metrics" not in r.stderr and "Traceback" not in r.output


def test_sensitivity_on_a_truncated_part_exits_2_naming_it(truncated):
    out, part = truncated
    r = _cli("sensitivity", out)
    assert r.exit_code == 2, r.output
    assert part in r.stderr and "Traceback" not in r.output
    assert not (out / "_sensitivity").exists()
