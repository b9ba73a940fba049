"""The public API of ``mcengine``: lazy names that are their modules' objects, and imports
that stay light (no JAX for ``import mcengine``, ``mcengine --help`` or validating a config
of built-in controllers)."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import mcengine

ROOT = Path(__file__).resolve().parents[1]

API = {
    "Family": "mcengine.control.family",
    "Obs": "mcengine.control.family",
    "QPSpec": "mcengine.control.family",
    "Metric": "mcengine.metrics",
    "load_config": "mcengine.config.load",
    "run_sweep": "mcengine.studies.sweep",
    "read_results": "mcengine.results.store",
}


@pytest.mark.parametrize("name", sorted(API))
def test_each_public_name_is_the_object_of_its_module(name):
    assert getattr(mcengine, name) is getattr(importlib.import_module(API[name]), name)


def test_all_and_dir_list_the_api_and_version():
    assert set(mcengine.__all__) == {*API, "__version__"}
    assert set(mcengine.__all__) <= set(dir(mcengine))
    assert isinstance(mcengine.__version__, str) and mcengine.__version__
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mcengine.nope  # noqa: B018


def _modules_after(code: str) -> dict:
    """sys.modules facts after running ``code`` in a fresh interpreter."""
    probe = (
        "import json, sys\n"
        + code
        + "\nprint(json.dumps({'jax': 'jax' in sys.modules, 'families': sorted(m for m in sys.modules "
        "if m.startswith('mcengine.control.families'))}))"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_mcengine_imports_no_jax():
    assert _modules_after("import mcengine")["jax"] is False


def test_cli_help_imports_no_jax():
    """``python -m mcengine.cli --help``, as run: the modules it imported (``-X importtime``
    lists each; the process ends in cli.leave, so nothing can be asked of it afterwards)."""
    out = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "mcengine.cli", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0 and "Usage" in out.stdout, out.stderr
    imported = {line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert {"typer", "mcengine"} <= imported  # the listing is there
    assert "jax" not in imported


def test_validating_a_config_of_builtin_controllers_imports_no_jax():
    got = _modules_after(
        "from mcengine.config.load import load_config\n"
        "from mcengine.config.plan import make_plan\n"
        "make_plan(load_config('configs/ablation.yaml'))"
    )
    assert got == {"jax": False, "families": []}


def test_builtin_table_names_each_family_by_its_module():
    """The registry knows the public names as data; the spec built from a row is the
    family of the module the row names."""
    from mcengine.control import registry

    assert list(registry.CONTROLLERS) == list(registry.BUILTINS)
    for name, row in registry.BUILTINS.items():
        spec = registry.CONTROLLERS[name]
        assert spec is registry.get(name) and spec.dof == row.dof
        assert spec.family.name == row.family and dict(spec.switches) == dict(row.switches)
