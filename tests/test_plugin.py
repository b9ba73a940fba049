"""A user's controller family from its own module runs through `mcengine sweep` on both
backends, with the harness's seeds and metrics (examples/plugin_pd)."""

from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from mcengine.cli import app
from mcengine.control import registry

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plugin_pd"
PLUGIN = "predictive_pd:FAMILY"


@pytest.fixture()
def on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))


def _sweep(tmp_path, backend, *extra):
    out = tmp_path / backend
    res = CliRunner().invoke(
        app,
        [
            "sweep",
            str(EXAMPLE / "table1_plugin.yaml"),
            f"backend={backend}",
            "duration_s=2.2",
            "task.contact_window_s=[2.0,2.2]",
            f"controllers=[impedance,'{PLUGIN}']",
            *extra,
            "--out",
            str(out),
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    return pd.read_parquet(out).set_index("controller")


def test_plugin_runs_on_both_backends_and_they_agree(tmp_path, on_path):
    cpu, jax_ = _sweep(tmp_path, "cpu"), _sweep(tmp_path, "jax")
    for df in (cpu, jax_):
        assert set(df.index) == {"impedance", PLUGIN} and (df["status"] == "ok").all()
    for m in ("rms_e_free_um", "rms_e_contact_um", "peak_force_contact_mN"):
        a, b = jax_.loc[PLUGIN, m], cpu.loc[PLUGIN, m]
        assert abs(a - b) <= max(0.02 * abs(b), 0.2 if m.endswith("um") else 0.05), (m, a, b)
    # Extrapolating the delayed reading over the latency beats plain delayed feedback in free space.
    assert jax_.loc[PLUGIN, "rms_e_free_um"] < jax_.loc["impedance", "rms_e_free_um"]


def test_unknown_plugin_is_a_config_error(tmp_path, on_path):
    res = CliRunner().invoke(
        app,
        [
            "sweep",
            str(EXAMPLE / "table1_plugin.yaml"),
            "controllers=['predictive_pd:NOPE']",
            "--out",
            str(tmp_path / "x"),
        ],
    )
    assert res.exit_code == 2
    assert "controllers[0]" in res.output and "NOPE" in res.output
    assert not (tmp_path / "x").exists()


def test_registry_resolves_import_paths(on_path):
    spec = registry.get(PLUGIN)
    assert spec.name == PLUGIN and spec.dof == 1 and spec.family.name == "predictive_pd"
    with pytest.raises(registry.UnknownController, match="not an mcengine Family"):
        registry.get("predictive_pd:math")


def test_registry_resolves_entry_points(monkeypatch, on_path):
    """A controller installed by a package under the ``mcengine.controllers`` entry point
    group is found by its entry-point name (the group is faked: no package is installed)."""
    from importlib.metadata import EntryPoint

    ep = EntryPoint(name="my_pd", value=PLUGIN, group=registry.ENTRY_POINT_GROUP)
    seen = []

    def fake(group=None):
        seen.append(group)
        return [ep] if group == registry.ENTRY_POINT_GROUP else []

    monkeypatch.setattr(registry, "entry_points", fake)
    registry._plugin.cache_clear()
    try:
        spec = registry.get("my_pd")
        assert spec.name == "my_pd" and spec.family.name == "predictive_pd" and spec.dof == 1
        assert seen == [registry.ENTRY_POINT_GROUP]
        with pytest.raises(registry.UnknownController, match="entry point in mcengine.controllers"):
            registry.get("not_installed")
    finally:
        registry._plugin.cache_clear()
