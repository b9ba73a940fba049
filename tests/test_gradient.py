"""mcengine gradient: AD derivatives of the batched rollout against central differences.

One short differentiation (0.8 s, free window 0.4-0.8 s, 2 seeds, 3 parameters, forward
mode) is computed once per module, under ``-m slow``; the refusals run no rollout at all.

Tolerance: 2 % relative between the AD derivative and the central difference at h.
It is justified from the FD's own error, measured by comparing the steps h and 2h: a
central difference's truncation error is C h^2, so |fd(h) - fd(2h)| / 3 estimates the
error of fd(h); the test asserts that estimate is below 0.2 % of |fd| (float64
rounding, eps |m| / h ~ 1e-16 * 10 / 5e-3, is far below it), i.e. a 2 % disagreement
could not come from the FD itself.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from mcengine.cli import app
from mcengine.config.load import load_config
from mcengine.config.schema import ConfigError
from mcengine.studies import gradient as G

DEMO = "configs/gradient_demo.yaml"
SHORT = [
    "duration_s=0.8",
    "task.free_window_s=[0.4,0.8]",
    "seeds.count=2",
    "gradient.outputs=[rms_e_free_um]",
    "gradient.mode=forward",
    "gradient.parameters=[sensor.noise_um,controller.kf_q_um,plant.k_env_ratio]",
]
REL_TOL = 0.02


@pytest.fixture(scope="module")
def result():
    cfg = load_config(DEMO, SHORT)
    assert G.check(cfg) == []
    pb = G.problems(cfg)[0]
    res = G.differentiate(pb)
    return pb, res, G.gradient_table(pb, res)


# slow: the study's forward-mode and FD runs (two compiles); tests/test_derivatives.py checks the
# same derivatives (the shared diff_fns) against central differences in the default run
@pytest.mark.slow
def test_derivatives_match_central_differences(result):
    pb, res, df = result
    smooth = df[df.parameter != "plant.k_env_ratio"]
    assert len(smooth) == 2
    for _, r in smooth.iterrows():
        assert abs(r.fd) > 1e-6, r  # a real effect: not a 0 == 0 agreement
        assert r.fd_err < 0.002 * abs(r.fd), r  # the FD's own error is far below the tolerance
        assert r.rel_diff < REL_TOL, r
    # per seed too: every seed's derivative is its own seed's FD
    for j, path in enumerate(pb.parameters):
        if path == "plant.k_env_ratio":
            continue
        np.testing.assert_allclose(res["derivative"][j], res["fd"][j], rtol=REL_TOL)
    # the seed mean is the mean of the per-seed derivatives; two seeds differ
    r = smooth.iloc[0]
    assert r.derivative == pytest.approx(np.mean(r.per_seed))
    assert r.per_seed[0] != r.per_seed[1]


# slow: the study's forward-mode and FD runs (two compiles); tests/test_derivatives.py checks the
# same derivatives (the shared diff_fns) against central differences in the default run
@pytest.mark.slow
def test_contact_stiffness_cannot_move_the_free_window(result):
    """The tip is 2 mm above the tissue during the free window: the contact stiffness
    enters MJX's model leaves (its tangent is not zero) but no active constraint."""
    _, _, df = result
    r = df[df.parameter == "plant.k_env_ratio"].iloc[0]
    assert r.fd == 0.0
    assert abs(r.derivative) < 1e-12


def _cli(*args):
    return CliRunner().invoke(app, ["gradient", *args])


@pytest.mark.parametrize(
    "override, key, words",
    [
        ("gradient.outputs=[peak_force_contact_mN]", "gradient.outputs[0]", "not differentiable"),
        ("gradient.outputs=[fallback_rate]", "gradient.outputs[0]", "not differentiable"),
        ("gradient.outputs=[status]", "gradient.outputs[0]", "discrete"),
        ("gradient.outputs=[rms_lat_contact_um]", "gradient.outputs[0]", "not a metric of the 1-DOF"),
        ("gradient.parameters=[sensor.nois_um]", "gradient.parameters[0]", "unknown parameter"),
        ("gradient.parameters=[plant.contact]", "gradient.parameters[0]", "not a number"),
        ("gradient.parameters=[controller.horizon]", "gradient.parameters[0]", "integer key"),
        ("gradient.parameters=[sensor.latency_ms]", "gradient.parameters[0]", "quantised"),
        ("gradient.parameters=[plant.tip_mass_kg]", "gradient.parameters[0]", "structural"),
        ("gradient.parameters=[sensor.tip_noise_um]", "gradient.parameters[0]", "both sides"),
        ("gradient.fd_step=0.5", "gradient.fd_step", ""),
        ("dtype=float32", "dtype", "float64"),
    ],
)
def test_bad_input_exits_2_naming_the_key(tmp_path, override, key, words):
    res = _cli(DEMO, override, "--out", str(tmp_path / "o"))
    assert res.exit_code == 2, res.output
    assert f"`{key}`" in res.output and words in res.output
    assert not (tmp_path / "o").exists()


def test_config_without_gradient_section_exits_2(tmp_path):
    res = _cli("configs/sensitivity_demo.yaml", "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "`gradient`" in res.output


def test_step_is_relative_or_absolute_at_zero():
    assert G.step_of(5.0, 1e-3) == pytest.approx(5e-3)
    assert G.step_of(-0.1, 1e-3) == pytest.approx(1e-4)
    assert G.step_of(0.0, 1e-3) == 1e-3


def test_check_refuses_before_any_rollout(monkeypatch):
    """A bad output is refused by run_gradient before anything is prepared or run."""
    cfg = load_config(DEMO, ["gradient.outputs=[peak_edot_free_mm_s]"])
    monkeypatch.setattr(G, "differentiate", lambda *a, **k: pytest.fail("computed"))
    with pytest.raises(ConfigError):
        G.run_gradient(cfg, "/nonexistent/never", quiet=True)


# slow: the study's forward-mode and FD runs (two compiles); tests/test_derivatives.py checks the
# same derivatives (the shared diff_fns) against central differences in the default run
@pytest.mark.slow
def test_table_columns(result):
    _, _, df = result
    for c in (
        "parameter",
        "output",
        "derivative",
        "fd",
        "fd_2h",
        "fd_err",
        "rel_diff",
        "seed_mean",
        "seed_std",
        "per_seed",
    ):
        assert c in df.columns
    assert isinstance(df, pd.DataFrame) and len(df) == 3


@pytest.mark.slow  # two more compiles (reverse and forward) of a new rollout length: minutes on 2 cores
def test_reverse_mode_equals_forward_mode():
    """Reverse mode (vjp of every seed x output, contracted with the tangents) gives the
    forward-mode derivatives through the MPC's batched QP (its answer's derivative at the
    active set, mcengine.qp.implicit, which reverse mode transposes); a 0.3 s episode with
    its free window after the first constrained ticks keeps its compile short."""
    cfg_args = [
        "duration_s=0.3",
        "task.free_window_s=[0.05,0.3]",
        "seeds.count=1",
        "gradient.outputs=[rms_e_free_um]",
        "gradient.mode=reverse",
        "gradient.parameters=[sensor.noise_um,controller.kf_q_um]",
    ]
    cfg = load_config(DEMO, cfg_args)
    pb = G.problems(cfg)[0]
    rev = G.differentiate(pb)
    assert rev["mode"] == "reverse"
    fwd = G.differentiate(G.Problem(**{**pb.__dict__, "mode": "forward"}))
    np.testing.assert_allclose(rev["derivative"], fwd["derivative"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rev["derivative"], rev["fd"], rtol=REL_TOL)
    # the QP's constraints bind in this episode: the derivative differs from that of the
    # MPC without them (its closed-form gain, no QP), so it went through the active set
    unc_cfg = load_config(DEMO, [*cfg_args, "controller.solver=unconstrained", "gradient.mode=forward"])
    unc = G.differentiate(G.problems(unc_cfg)[0])
    assert not np.allclose(unc["derivative"], fwd["derivative"], rtol=1e-3)
