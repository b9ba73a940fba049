"""``--profile FILE``: a YAML mapping of config keys applied before the KEY=VALUE overrides
(configs/profiles/paper_fit.yaml and paper_fit_3dof.yaml, the calibrations' fitted points)."""

import re
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from mcengine.cli import app
from mcengine.config.load import load_config, profile_overrides
from mcengine.config.schema import ConfigError

PAPER_FIT = "configs/profiles/paper_fit.yaml"
SHIPPED = sorted(str(p) for p in Path("configs/profiles").glob("*.yaml"))


def _leaves(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_the_3dof_profile_is_shipped():
    assert "configs/profiles/paper_fit_3dof.yaml" in SHIPPED


@pytest.mark.parametrize("profile", SHIPPED)
def test_every_shipped_profile_applies_to_the_study_its_header_names(profile):
    """The header's ``mcengine sweep CONFIG --profile PROFILE`` loads, with every key of the
    profile set to the profile's value and inside its schema."""
    text = Path(profile).read_text()
    named = re.findall(rf"mcengine sweep (\S+\.yaml) --profile {re.escape(profile)}", text)
    assert named, f"{profile}: its header names no `mcengine sweep CONFIG --profile {profile}`"
    leaves = _leaves(yaml.safe_load(text))
    assert leaves, profile
    for config in named:
        cfg = load_config(config, profiles=[profile]).model_dump()
        for key, want in leaves.items():
            got = cfg
            for part in key.split("."):
                got = got[part]
            assert got == want, (config, key)


def test_the_shipped_profile_sets_its_keys_and_the_command_line_wins():
    fit = yaml.safe_load(open(PAPER_FIT))
    cfg = load_config("configs/table1.yaml", profiles=[PAPER_FIT])
    assert cfg.controller.kf_q_um == fit["controller"]["kf_q_um"]
    assert cfg.surface.phase_c == fit["surface"]["phase_c"]
    assert cfg.plant.k_env_ratio == fit["plant"]["k_env_ratio"]
    assert cfg.controller.horizon == load_config("configs/table1.yaml").controller.horizon  # the rest as it was
    cfg = load_config("configs/table1.yaml", ["controller.kf_q_um=0.2"], [PAPER_FIT])
    assert cfg.controller.kf_q_um == 0.2


def test_profiles_apply_in_order_and_keep_every_value_type(tmp_path):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("controller: {kf_q_um: 0.3}\nsensor: {noise_um: 2.0}\ntask: {contact_window_s: [2.5, 3.0]}\n")
    b.write_text("controller: {kf_q_um: 0.4}\nbackend: cpu\n")
    assert profile_overrides([a, b]) == [
        "controller.kf_q_um=0.3",
        "sensor.noise_um=2.0",
        "task.contact_window_s=[2.5, 3.0]",
        "controller.kf_q_um=0.4",
        'backend="cpu"',
    ]
    cfg = load_config("configs/table1.yaml", profiles=[a, b])
    assert (cfg.controller.kf_q_um, cfg.sensor.noise_um, cfg.backend) == (0.4, 2.0, "cpu")
    assert tuple(cfg.task.contact_window_s) == (2.5, 3.0)


@pytest.mark.parametrize(
    "text, words",
    [
        (None, "profile file not found"),
        ("[1, 2]\n", "non-empty mapping"),
        ("controller: {kf_q_um: [\n", "line"),
        ("controller: {kf_qq_um: 0.3}\n", "controller.kf_qq_um"),
    ],
)
def test_a_bad_profile_exits_2_and_writes_nothing(tmp_path, text, words):
    prof = tmp_path / "p.yaml"
    if text is not None:
        prof.write_text(text)
    with pytest.raises(ConfigError):
        load_config("configs/table1.yaml", profiles=[prof])
    res = CliRunner().invoke(
        app, ["sweep", "configs/table1.yaml", "--profile", str(prof), "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2, res.output
    assert words in res.output
    assert not (tmp_path / "o").exists()


def test_sweep_dry_run_takes_the_profile(tmp_path):
    res = CliRunner().invoke(
        app, ["sweep", "configs/table1.yaml", "--profile", PAPER_FIT, "--dry-run", "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 0, res.output
    assert not (tmp_path / "o").exists()
