"""Recorded surface motion (``surface.kind: recorded``, issue 10 part 5).

* Bad traces (missing file, unreadable, missing column, too few samples, non-monotone
  time, NaN, time in ms, displacement in m, only one lateral column) exit 2 through
  ``mcengine sweep`` with a message naming ``surface.trace``, before any compute.
* A trace equal to the harmonic waveform sampled at 1 kHz reproduces the harmonic
  surface (cardiac + 2nd harmonic + respiration, lateral slip) at off-grid times within
  the linear-interpolation bound h^2/8 max|d''|, and exactly on the grid; periodic
  extension holds past the trace's end.
* JAX vs CPU on the shipped trace (preview MPC, a compressed 1.5 s task through
  contact): same status, Table I tolerances (2 % or 0.2 um / 0.05 mm/s / 0.05 mN). The
  full 8 s Table I on the trace (configs/table1_recorded.yaml) agreed to the printed
  digits on both backends (report of the branch).
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import mcengine.rollout
from mcengine.cli import app
from mcengine.episode import EpisodeSpec
from mcengine.params import Params, SurfaceParams
from mcengine.scenario import surface as surf

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "traces" / "synthetic_nonstationary.csv"
UM = 1e-6


def _csv(path: Path, t, z, **extra) -> Path:
    pd.DataFrame({"time_s": t, "z_um": z, **extra}).to_csv(path, index=False)
    return path


def _bad_traces(tmp: Path) -> dict[str, tuple[str, str]]:
    t = np.arange(100) * 1e-3
    z = 100 * np.sin(2 * np.pi * t)
    (tmp / "junk.parquet").write_bytes(b"not parquet")
    nan = z.copy()
    nan[5] = np.nan
    pd.DataFrame({"t": t, "z_um": z}).to_csv(tmp / "b.csv", index=False)
    t_back = t.copy()
    t_back[50] = t_back[10]
    return {
        "missing-file": (str(tmp / "nope.csv"), "no such file"),
        "unreadable": (str(tmp / "junk.parquet"), "could not be read"),
        "wrong-extension": (str(_csv(tmp / "a.txt", t, z)), ".csv or .parquet"),
        "missing-column": (str(tmp / "b.csv"), "missing column(s) time_s"),
        "one-sample": (str(_csv(tmp / "c.csv", t[:1], z[:1])), "at least 2 samples"),
        "non-monotone": (str(_csv(tmp / "d.csv", t_back, z)), "strictly increasing"),
        "nan": (str(_csv(tmp / "e.csv", t, nan)), "non-finite"),
        "time-in-ms": (str(_csv(tmp / "f.csv", t * 1e3, z)), "in ms"),
        "metres": (str(_csv(tmp / "g.csv", t, z * 1e-6)), "not m or mm"),
        "one-lateral": (str(_csv(tmp / "h.csv", t, z, x_um=z)), "x_um and y_um"),
    }


@pytest.fixture
def no_compute(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("compute ran on bad input")

    monkeypatch.setattr(mcengine.rollout, "run_episodes", boom)


@pytest.mark.parametrize(
    "case",
    [
        "missing-file",
        "unreadable",
        "wrong-extension",
        "missing-column",
        "one-sample",
        "non-monotone",
        "nan",
        "time-in-ms",
        "metres",
        "one-lateral",
        "no-trace",
        "trace-without-kind",
    ],
)
def test_bad_trace_exits_2_naming_surface_trace(tmp_path, monkeypatch, no_compute, case):
    if case == "no-trace":
        surface, why = "{kind: recorded}", "give surface.trace"
    elif case == "trace-without-kind":
        surface, why = f"{{trace: {SHIPPED}}}", "surface.kind: recorded"
    else:
        path, why = _bad_traces(tmp_path)[case]
        surface = f"{{kind: recorded, trace: '{path}'}}"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"study: t\ncontrollers: [lab_pd]\nduration_s: 0.3\nbackend: cpu\nsurface: {surface}\n")
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["sweep", str(cfg), "--out", str(out)])
    assert r.exit_code == 2, r.output
    assert "surface.trace" in r.stderr and why in r.stderr, r.stderr
    assert "Traceback" not in r.output and r.stdout == ""
    assert not out.exists()


def _harmonic_trace(tmp_path, fs=1000.0, T=20.0):
    """The default harmonic surface (1.2 Hz + 2.4 Hz + 0.25 Hz: common period 20 s) sampled at fs."""
    p = SurfaceParams()
    t = np.arange(int(round(T * fs))) / fs
    phi = 2 * np.pi * p.f_c_hz * t
    z = (
        p.a_c_um * np.sin(phi + p.phase_c)
        + p.a_2c_um * np.sin(2 * phi + p.phase_2c)
        + p.a_r_um * np.sin(2 * np.pi * p.f_r_hz * t + p.phase_r)
    )
    slip = np.sin(phi + p.slip_phase)
    return _csv(tmp_path / "harm.csv", t, z, x_um=p.slip_x_um * slip, y_um=p.slip_y_um * slip), p


def test_recorded_harmonic_reproduces_harmonic_surface(tmp_path):
    path, p = _harmonic_trace(tmp_path)
    key = jax.random.PRNGKey(0)
    with jax.enable_x64(True):
        h = surf.draw_surface(p, key, key, (3.0, 8.0))
        r = surf.draw_surface(SurfaceParams(kind="recorded", trace=str(path)), key, key, (3.0, 8.0), 1e-3)
        assert h.rec.shape == (3, 0) and r.rec.shape == (3, 20000) and float(r.rec_period) == 20.0
        ev = jax.jit(jax.vmap(lambda s, t: surf.surface(s, t, 3), in_axes=(None, 0)))
        # off-grid times, past the trace's end too (periodic extension): 0 .. 45 s
        t = jnp.asarray(np.random.default_rng(1).uniform(0.0, 45.0, 5000))
        dh, dr = np.asarray(ev(h, t)), np.asarray(ev(r, t))
        on_grid = jnp.arange(0, 45000, 7) * 1e-3
        gh, gr = np.asarray(ev(h, on_grid)), np.asarray(ev(r, on_grid))
    # |d''| <= sum A (2 pi f)^2; linear interpolation error <= h^2 / 8 * max|d''| (h = 1 ms)
    w = 2 * np.pi * p.f_c_hz
    bound_z = (
        (1e-3) ** 2 / 8 * UM * (p.a_c_um * w**2 + p.a_2c_um * (2 * w) ** 2 + p.a_r_um * (2 * np.pi * p.f_r_hz) ** 2)
    )
    bound_x = (1e-3) ** 2 / 8 * UM * p.slip_x_um * w**2
    err = np.abs(dh - dr).max(axis=0)
    assert err[0] <= bound_z * 1.01 and err[1] <= bound_x * 1.01, (err, bound_z, bound_x)
    assert err[0] > 0.05 * bound_z  # the points are off-grid: the interpolation really runs
    np.testing.assert_allclose(gr, gh, rtol=0, atol=1e-12)  # on the grid: the samples themselves


def test_shipped_trace_is_periodic_nonstationary_and_valid():
    from mcengine.scenario import recorded

    t, z, xy = recorded.load_trace(str(SHIPPED))
    assert xy is not None and xy.shape == (2, t.size)
    table, T = recorded.resampled(str(SHIPPED), 1e-3)
    assert T == pytest.approx(30.0) and table.shape == (3, 30000)
    # periodic: the wrap-around step is like any other sample-to-sample step
    steps = np.abs(np.diff(z))
    assert abs(z[0] - z[-1]) <= 1.5 * steps.max()
    # irregular beats: upward zero crossings of the cardiac band are not equally spaced
    from scipy.signal import butter, sosfiltfilt

    zc = sosfiltfilt(butter(2, [0.8, 1.8], "bandpass", fs=250.0, output="sos"), z)
    up = t[1:][(zc[:-1] < 0) & (zc[1:] >= 0)]
    rr = np.diff(up)[2:-2]
    assert 0.78 < rr.mean() < 0.88 and rr.std() / rr.mean() > 0.02, (rr.mean(), rr.std())


@pytest.fixture(scope="module")
def recorded_both():
    from mcengine.rollout.batched import run_batch
    from mcengine.rollout.cpu import run_episode

    # A compressed task (approach 0-0.3 s, free window 0.3-0.6 s, ramp 0.6-0.8 s, contact
    # 1.0-1.5 s): both metric windows in 1.5 s; the QP controller only (one compile per path).
    task = {"approach_s": (0.0, 0.3), "free_window_s": (0.3, 0.6), "ramp_s": (0.6, 0.8), "contact_window_s": (1.0, 1.5)}
    params = Params.model_validate(
        {"duration_s": 1.5, "task": task, "surface": {"kind": "recorded", "trace": str(SHIPPED)}}
    )
    ctrls = ["preview_mpc"]
    specs = [EpisodeSpec(i, c, 0, params) for i, c in enumerate(ctrls)]
    return specs, run_batch(specs), [run_episode(params, c, 0) for c in ctrls]


ABS_TOL = {"um": 0.2, "mm_s": 0.05, "mN": 0.05}


def test_recorded_jax_equals_cpu(recorded_both):
    specs, jx, cp = recorded_both
    for s, a, b in zip(specs, jx, cp):
        assert a["status"] == b["status"] == "ok", s.controller
        for m in ("rms_e_free_um", "rms_e_contact_um", "peak_edot_free_mm_s", "peak_force_contact_mN"):
            unit = "mm_s" if m.endswith("mm_s") else m.rsplit("_", 1)[1]
            assert math.isfinite(b[m]), (s.controller, m)
            assert abs(a[m] - b[m]) <= max(0.02 * abs(b[m]), ABS_TOL[unit]), (s.controller, m, a[m], b[m])
