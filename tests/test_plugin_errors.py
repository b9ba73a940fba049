"""A plug-in controller that cannot be used is a config error (exit 2) naming
``controllers[i]``, never a traceback: its module raises on import (any exception, a
SyntaxError included), its name has no module, or its family's ``pre``/``post`` return
the wrong structure (checked once when it is resolved, before anything is computed)."""

import sys
import textwrap
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mcengine.cli import app
from mcengine.control import registry
from mcengine.control.family import static_view
from mcengine.params import Params, PlantParams

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plugin_pd"
CONFIG = EXAMPLE / "table1_plugin.yaml"


@pytest.fixture()
def plugins(tmp_path, monkeypatch):
    """Write modules into a directory on sys.path (beside the example plug-in); the
    registry's caches and the imported modules are dropped afterwards."""
    where = tmp_path / "plugins"
    where.mkdir()
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.syspath_prepend(str(where))
    written: list[str] = []

    def write(name: str, source: str) -> str:
        (where / f"{name}.py").write_text(textwrap.dedent(source))
        written.append(name)
        return name

    def clear():
        for cache in (registry._plugin, getattr(registry, "_checked", None)):
            if cache is not None:
                cache.cache_clear()

    clear()
    yield write
    clear()
    for name in written:
        sys.modules.pop(name, None)


def _sweep(tmp_path, controllers: str):
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["sweep", str(CONFIG), f"controllers={controllers}", "--out", str(out), "--quiet"])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert "Traceback" not in res.output, res.output
    assert res.exit_code == 2, res.output
    assert not out.exists()
    return res.output


# --------------------------------------------------------------------------- import errors

IMPORT_ERRORS = {
    "runtime": ('raise RuntimeError("boom\\nsecond line of the message")\n', "RuntimeError: boom"),
    "syntax": ("def f(:\n    pass\n", "SyntaxError: "),
    "value": ("import json\njson.loads('{')\n", "JSONDecodeError: "),
    "dependency": (
        "import a_dependency_that_is_not_installed\n",
        "No module named 'a_dependency_that_is_not_installed'",
    ),
    "exit": ("import sys\nsys.exit(3)\n", "SystemExit: 3"),
    "zero_division": ("x = 1 / 0\n", "ZeroDivisionError: "),
}


@pytest.mark.parametrize("kind", sorted(IMPORT_ERRORS))
def test_plugin_module_that_raises_on_import_is_a_config_error(tmp_path, plugins, kind):
    source, expected = IMPORT_ERRORS[kind]
    mod = plugins(f"raises_{kind}", source)
    out = _sweep(tmp_path, f"[impedance,'{mod}:FAMILY']")
    assert "`controllers[1]`" in out and repr(mod) in out and expected in out, out
    assert "second line" not in out  # the exception's first line only
    assert len(out.strip().splitlines()) == 1, out


def test_plugin_module_that_raises_is_a_plugin_error_from_the_registry(plugins):
    mod = plugins("raises_key", "raise KeyError('k')\n")
    assert issubclass(registry.PluginError, registry.UnknownController)
    with pytest.raises(registry.PluginError, match=rf"importing module '{mod}' raised KeyError: 'k'"):
        registry.get(f"{mod}:FAMILY")


@pytest.mark.parametrize(
    "name, expected",
    [
        (":FAMILY", "no module"),
        ("predictive_pd:", "no attribute"),
        (" :FAMILY", "no module"),
        ("predictive_pd:FA-MILY", "not a dotted name"),
    ],
)
def test_malformed_import_path_names_the_key(tmp_path, plugins, name, expected):
    out = _sweep(tmp_path, f"['{name}']")
    assert "`controllers[0]`" in out and expected in out and "package.module:Name" in out, out


def test_entry_point_whose_module_raises(monkeypatch, plugins):
    mod = plugins("raises_ep", "raise ImportError('half-installed')\n")
    ep = EntryPoint(name="broken_pd", value=f"{mod}:FAMILY", group=registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(
        registry, "entry_points", lambda group=None: [ep] if group == registry.ENTRY_POINT_GROUP else []
    )
    with pytest.raises(registry.PluginError) as info:
        registry.get("broken_pd")
    msg = str(info.value)
    assert "'broken_pd'" in msg and "entry point" in msg and repr(mod) in msg and "half-installed" in msg, msg


# --------------------------------------------------------------------------- wrong shapes

HEADER = """
import jax.numpy as jnp
import predictive_pd as base
from mcengine.control.family import Aux, aux
"""

SHAPE_ERRORS = {
    # post's u: two axes on a 1-DOF plant
    "wide_u": (
        """
def post(static, cc, st, u_direct, x, usable):
    st, u, a = base.post(static, cc, st, u_direct, x, usable)
    return st, jnp.concatenate([u, u]), a
""",
        "post",
        ["post's u", "float64[2]", "expected shape [1]"],
    ),
    # pre changes the state's shape (the tick loop's carry)
    "grown_state": (
        """
def pre(static, cc, st, ob):
    st, qp, u = base.pre(static, cc, st, ob)
    return st._replace(v_filt=jnp.concatenate([st.v_filt, st.v_filt])), qp, u
""",
        "pre",
        ["pre returned state", "v_filt", "float64[2]", "expected float64[1]"],
    ),
    # pre returns a pair
    "pair": (
        """
def pre(static, cc, st, ob):
    st, qp, u = base.pre(static, cc, st, ob)
    return st, u
""",
        "pre",
        ["pre returned", "expected a triple (state, qp, u_direct)"],
    ),
    # post's aux is not an Aux
    "no_aux": (
        """
def post(static, cc, st, u_direct, x, usable):
    st, u, a = base.post(static, cc, st, u_direct, x, usable)
    return st, u, (a.slack, a.fallback)
""",
        "post",
        ["post returned aux", "expected an Aux"],
    ),
    # aux.d_hat of the wrong shape
    "bad_d_hat": (
        """
def post(static, cc, st, u_direct, x, usable):
    st, u, a = base.post(static, cc, st, u_direct, x, usable)
    return st, u, a._replace(d_hat=jnp.zeros((3,), u.dtype))
""",
        "post",
        ["post's aux.d_hat", "float64[3]", "expected shape [1]"],
    ),
    # post's u a scalar
    "scalar_u": (
        """
def post(static, cc, st, u_direct, x, usable):
    st, u, a = base.post(static, cc, st, u_direct, x, usable)
    return st, u[0], a
""",
        "post",
        ["post's u", "float64[]", "expected shape [1]"],
    ),
    # pre fails on the documented inputs
    "pre_raises": (
        """
def pre(static, cc, st, ob):
    return st, None, ob.p @ jnp.ones((4, 4))
""",
        "pre",
        ["pre raised TypeError"],
    ),
}


@pytest.mark.parametrize("kind", sorted(SHAPE_ERRORS))
def test_family_with_wrong_shapes_is_a_config_error_at_build(tmp_path, plugins, kind):
    body, fn, expected = SHAPE_ERRORS[kind]
    mod = plugins(f"shape_{kind}", HEADER + body + f"\nFAMILY = base.FAMILY._replace(name='fam_{kind}', {fn}={fn})\n")
    out = _sweep(tmp_path, f"[impedance,'{mod}:FAMILY']")
    assert "`controllers[1]`" in out and f"family 'fam_{kind}'" in out, out
    for part in expected:
        assert part in out, (part, out)


def test_family_whose_build_raises(tmp_path, plugins):
    mod = plugins(
        "build_raises",
        HEADER
        + """
def build(view, switches):
    raise ValueError("needs a calibration file\\nmore")
FAMILY = base.FAMILY._replace(name="fam_build", build=build)
""",
    )
    out = _sweep(tmp_path, f"['{mod}:FAMILY']")
    assert (
        "`controllers[0]`" in out
        and "family 'fam_build'" in out
        and "build raised ValueError: needs a calibration file" in out
    )
    assert "more" not in out


def test_family_declaring_no_dofs(tmp_path, plugins):
    mod = plugins("no_dofs", HEADER + "FAMILY = base.FAMILY._replace(name='fam_nodof', dofs=())\n")
    out = _sweep(tmp_path, f"['{mod}:FAMILY']")
    assert "`controllers[0]`" in out and "declares no dofs" in out


def test_registry_raises_plugin_error_for_wrong_shapes(plugins):
    body, fn, _ = SHAPE_ERRORS["wide_u"]
    mod = plugins("shape_reg", HEADER + body + f"\nFAMILY = base.FAMILY._replace(name='fam_reg', {fn}={fn})\n")
    with pytest.raises(registry.PluginError, match=r"family 'fam_reg': post's u is float64\[2\], expected shape \[1\]"):
        registry.get(f"{mod}:FAMILY", 1)


@pytest.mark.parametrize("name", sorted(registry.CONTROLLERS))
def test_every_builtin_family_passes_the_shape_check(name):
    """The check describes what the tick driver hands a family: the shipped families pass it."""
    import jax

    from mcengine.control.family import check_shapes

    spec = registry.CONTROLLERS[name]
    p = Params(plant=PlantParams(dof=spec.dof))
    with jax.enable_x64(True):
        static = spec.family.build(static_view(spec.family, p), spec.switches)
        check_shapes(spec.family, static, spec.family.consts(p, static, spec.switches), spec.dof)


def test_example_plugin_passes_and_is_checked_once(plugins, monkeypatch):
    import predictive_pd

    from mcengine.control.family import FamilyShapeError, check_shapes

    calls = []
    real = registry.check_shapes
    monkeypatch.setattr(registry, "check_shapes", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    for _ in range(3):
        assert registry.get("predictive_pd:FAMILY", 1).family is predictive_pd.FAMILY
    assert len(calls) == 1
    with pytest.raises(FamilyShapeError, match="post's u"):
        import jax
        import jax.numpy as jnp

        fam = predictive_pd.FAMILY._replace(post=lambda s, c, st, ud, x, us: (st, jnp.zeros(2), None))
        p = Params()
        with jax.enable_x64(True):
            static = fam.build(static_view(fam, p), {})
            check_shapes(fam, static, fam.consts(p, static, {}), 1)


def test_family_is_checked_at_every_dof_it_declares(tmp_path, plugins):
    """A family declaring dofs (1, 3) whose post drops the lateral axes fails at plant.dof = 3,
    even in a 1-DOF study (a grid over plant.dof would reach it mid-sweep)."""
    mod = plugins(
        "two_dofs",
        HEADER
        + """
def post(static, cc, st, u_direct, x, usable):
    st, u, a = base.post(static, cc, st, u_direct, x, usable)
    return st, u[:1], a._replace(d_hat=a.d_hat[:1] * jnp.ones_like(u))
FAMILY = base.FAMILY._replace(name="fam_two", dofs=(1, 3), post=post)
""",
    )
    out = _sweep(tmp_path, f"['{mod}:FAMILY']")
    assert "`controllers[0]`" in out and "family 'fam_two' at plant.dof = 3" in out, out
    assert "post's u is float64[1], expected shape [3]" in out, out
