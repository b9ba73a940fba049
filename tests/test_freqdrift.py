"""Cardiac-rate drift (Table IV): the frequency-adaptive families on both paths, their
estimators, and the study's report rows.

Equivalence tolerance as Table I (tests/test_equivalence.py): 2 % or 0.2 um / 0.05 mm/s,
same status. The episodes are shortened: drift ramp 1.2 -> 1.6 Hz over [1, 2.5] s,
pre window [1, 1.5) s, drifted window [2.5, 3) s, 3 s long.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from mcengine.analysis import paper
from mcengine.control import exosystem as exo
from mcengine.control import registry
from mcengine.control.families import preview_adaptive as pa
from mcengine.control.families import preview_ekf as pe
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.rollout.batched import run_batch
from mcengine.rollout.cpu import run_episode

SHORT = {
    "duration_s": 3.0,
    "surface": {"drift": True, "drift_window_s": (1.0, 2.5)},
    "task": {"hover_only": True, "free_window_s": (1.0, 1.5), "drift_window_s": (2.5, 3.0)},
}
METRICS = ["rms_e_pre_um", "rms_e_drift_um", "peak_e_drift_um", "peak_edot_drift_mm_s"]
ABS_TOL = {"um": 0.2, "mm_s": 0.05}
CASES = [(c, r) for r in (25, 1000) for c in ("preview_adaptive", "preview_ekf")]


def _close(metric, a, b):
    unit = "mm_s" if metric.endswith("mm_s") else "um"
    return abs(a - b) <= max(0.02 * abs(b), ABS_TOL[unit])


def _params(rate):
    return Params.model_validate({**SHORT, "sensor": {"rate_hz": rate}})


@pytest.fixture(scope="module")
def both_paths():
    specs = [EpisodeSpec(i, c, 0, _params(r)) for i, (c, r) in enumerate(CASES)]
    jx = run_batch(specs, record=True)
    cp = [run_episode(s.params, s.controller, 0, record=True) for s in specs]
    return specs, jx, cp


def test_adaptive_families_jax_equal_cpu(both_paths):
    specs, jx, cp = both_paths
    for s, a, b in zip(specs, jx, cp):
        assert a["status"] == b["status"] == "ok", s.controller
        for m in METRICS:
            assert _close(m, a[m], b[m]), (s.controller, s.params.sensor.rate_hz, m, a[m], b[m])
        fa, fb = np.asarray(a["trace"]["f_hat"]), np.asarray(b["trace"]["f_hat"])
        np.testing.assert_allclose(fa, fb, rtol=0, atol=1e-3)  # Hz


def test_rate_estimates_follow_the_ramp(both_paths):
    """Both estimators start at the assumed 1.2 Hz and rise with the ramp; the EKF follows
    it more closely than the zero-crossing tracker (one update per beat, gain 0.5). Both
    lag this shortened ramp (1.2 -> 1.6 Hz over 1.5 s, twice the study's slope): at 3 s,
    25 Hz sensing, the EKF read 1.43 Hz and the tracker 1.29 Hz."""
    specs, _, cp = both_paths
    last = {
        (s.controller, s.params.sensor.rate_hz): float(np.asarray(b["trace"]["f_hat"])[-1]) for s, b in zip(specs, cp)
    }
    for _s, b in zip(specs, cp):
        assert float(np.asarray(b["trace"]["f_hat"])[0]) == pytest.approx(1.2)
    assert all(1.22 < f < 1.65 for f in last.values()), last
    for rate in (25.0, 1000.0):
        assert last[("preview_ekf", rate)] > last[("preview_adaptive", rate)], last


def test_fixed_preview_has_no_rate_estimate_and_is_preview_mpc():
    assert registry.get("preview_fixed").family is registry.get("preview_mpc").family
    assert registry.get("preview_fixed").switches == registry.get("preview_mpc").switches


def test_exo_at_equals_the_assumed_rate_constants():
    """Rebuilt at the assumed rate, the per-tick constants equal preview_mpc's."""
    p = Params()
    spec = registry.get("preview_adaptive")
    from mcengine.rollout import tick

    S = tick.make_structure(p, spec)
    cc = spec.family.consts(p, S.static, spec.switches)
    e = pa.exo_at(cc.base.exo, cc.f_c0, cc.f_r, cc.Ts, cc.times)
    for a, b in ((e.phi, cc.base.exo.phi), (e.rows_p, cc.base.exo.rows_p), (e.rows_v, cc.base.exo.rows_v)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-14)


def test_zero_crossing_tracker_on_a_clean_sine():
    """Fed a 1.5 Hz sine (plus a 0.25 Hz line, as respiration) at 25 Hz, the tracker
    settles on 1.5 Hz; the band-pass alone rejects a constant offset."""
    fs, f = 25.0, 1.5
    b, a = pa.bandpass(1.2, fs)
    cc = pa.Consts(None, None, 1e-3, jnp.asarray(1.2), jnp.asarray(0.25), jnp.asarray(b), jnp.asarray(a))
    tr = pa.Tracker(
        jnp.zeros((2, 2)),
        jnp.asarray(0.0),
        jnp.asarray(0.0),
        jnp.asarray(False),
        jnp.asarray(jnp.nan),
        jnp.asarray(1.2),
    )
    step = jax.jit(lambda tr, y, t: pa.track(cc, tr, y, t, True))
    for k in range(int(12 * fs)):
        t = k / fs
        y = 1e-3 + 200e-6 * math.sin(2 * math.pi * f * t) + 300e-6 * math.sin(2 * math.pi * 0.25 * t)
        tr = step(tr, y, t)
    assert float(tr.f_hat) == pytest.approx(f, abs=0.02)


def test_ekf_jacobian_is_the_transition_and_its_rate_derivative():
    """d(Phi(w_c) w)/dw = Phi; d/dw_c rotates the cardiac blocks by t and 2t."""
    x = jnp.asarray(np.r_[np.random.default_rng(0).normal(size=7) * 1e-4, 2 * math.pi * 1.3])
    Ts, f_r = 1e-3, 0.25
    F = jax.jacfwd(pe._f)(x, Ts, f_r)
    om = exo.omegas_from(1.3, f_r)
    np.testing.assert_allclose(np.asarray(F[:7, :7]), np.asarray(exo.transition(om, Ts)), atol=1e-14)
    h = 1e-6
    num = (pe._f(x.at[7].add(h), Ts, f_r) - pe._f(x.at[7].add(-h), Ts, f_r)) / (2 * h)
    np.testing.assert_allclose(np.asarray(F[:, 7]), np.asarray(num), rtol=1e-6, atol=1e-16)
    assert float(F[7, 7]) == 1.0 and np.all(np.asarray(F[7, :7]) == 0)


def _paper_frame():
    rows = []
    for label, vals in paper.PAPER["freqdrift"].items():
        c, rate, unit = label.split()
        rows.append(
            {
                "controller": c,
                "sensor.rate_hz": float(rate) * (1000 if unit == "kHz" else 1),
                "status": "ok",
                "t_fail_s": float("nan"),
                "episode_id": len(rows),
                **vals,
            }
        )
    return pd.DataFrame(rows)


def test_report_rows_and_orderings_on_the_paper_numbers():
    df = _paper_frame()
    labels = paper.row_labels("freqdrift", df)
    assert list(labels) == list(paper.PAPER["freqdrift"])
    table = paper.study_table("freqdrift", df)
    assert "69.8 (69.8)" in table and "preview_adaptive 1 kHz" in table
    checks = paper.freqdrift_orderings(df)
    assert len(checks) == 4 and all(ok for _, ok in checks), checks
    # Swap fixed and feedback velocities at 25 Hz: the first ordering must fail.
    bad = df.copy()
    i_fb = bad.index[(bad["controller"] == "impedance") & (bad["sensor.rate_hz"] == 25)][0]
    i_fx = bad.index[(bad["controller"] == "preview_fixed") & (bad["sensor.rate_hz"] == 25)][0]
    bad.loc[[i_fb, i_fx], "peak_edot_drift_mm_s"] = bad.loc[[i_fx, i_fb], "peak_edot_drift_mm_s"].to_numpy()
    assert not paper.freqdrift_orderings(bad)[0][1]
