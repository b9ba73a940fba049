"""The paper's figures (mcengine.analysis.figures) on synthetic trace and result tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from typer.testing import CliRunner

from mcengine.analysis import figures
from mcengine.analysis.figures import COLORS, FigureInputError

TS = 0.002  # coarse ticks keep the synthetic tables small


def _windows_insertion(t):
    return np.select([t < 1.0, t < 2.0, t < 2.5], ["approach", "free", "ramp"], "contact")


def _windows_drift(t):
    return np.select([t < 1.0, t < 2.0, t < 5.5], ["other", "pre", "other"], "drift")


def synthetic_traces(controllers, dof=1, duration_s=4.0, seeds=(0,), drift=False, rate_hz=1000.0,
                     fail=None) -> pd.DataFrame:
    """A trace table with the recorder's schema: one row per tick per controller and seed.

    Controller k tracks with an error amplitude 300/(k+1)^2 µm around a pulsating surface;
    ``fail`` names a controller whose episode stops half way as ``qp_infeasible``.
    """
    frames = []
    t = np.arange(0.0, duration_s, TS)
    for k, c in enumerate(controllers):
        for seed in seeds:
            rng = np.random.default_rng(1000 * k + seed)
            amp = 300.0 / (k + 1) ** 2
            f_true = np.where(t < 2.0, 1.2, np.minimum(1.6, 1.2 + 0.4 * (t - 2.0) / 3.0)) if drift else np.full_like(t, 1.2)
            phase = 2 * np.pi * np.cumsum(f_true) * TS
            d = 150.0 * np.sin(phase)
            r_ref = np.where(t < 2.0, 500.0, np.maximum(-300.0, 500.0 - 1600.0 * (t - 2.0)))
            e = amp * np.sin(phase + 0.3 * k) + rng.normal(0.0, 1.0, t.size)
            r = r_ref - e
            edot = np.gradient(e, t) * 1e-3
            force = np.where(r < 0, 16.0 * -r * 1e-3, 0.0)
            row = {
                "controller": c, "seed": seed, "tick": np.arange(t.size), "t_s": t,
                "window": _windows_drift(t) if drift else _windows_insertion(t),
                "r_ref_um": r_ref, "r_um": r, "e_um": e, "edot_mm_s": edot, "p_um": d + r,
                "v_mm_s": np.gradient(d + r, t) * 1e-3, "d_um": d, "d_hat_um": np.nan if k == 0 else d + 1.0,
                "u_mN": 10.0 * np.sin(phase), "force_mN": force, "status": "ok",
            }
            if dof == 3:
                e_x, e_y = 0.7 * amp * np.cos(phase), 0.5 * amp * np.sin(phase)
                row.update(e_x_um=e_x, e_y_um=e_y, e_lat_um=np.hypot(e_x, e_y),
                           shear_mm_s=np.abs(np.gradient(np.hypot(e_x, e_y), t)) * 1e-3 + 0.1,
                           friction_mN=0.3 * force, slack_mm_s=0.0, fallback=False)
            if drift:
                row.update({"f_hat_hz": np.nan if k == 0 else f_true + 0.05 * np.exp(-t) * k,
                            "f_true_hz": f_true, "sensor.rate_hz": rate_hz})
            df = pd.DataFrame(row)
            if c == fail:
                df = df.iloc[: len(df) // 2].assign(status="qp_infeasible")
            frames.append(df)
    return pd.concat(frames, ignore_index=True)


def _png(path):
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert w > 300 and h > 200
        arr = np.asarray(im.convert("L"))
    assert arr.std() > 5  # not a blank canvas
    return w, h


def _line_colors(monkeypatch):
    """Record (label, colour) of every labelled line drawn through Axes.plot/errorbar/bar."""
    import matplotlib.axes

    seen: list[tuple[str, str]] = []
    for name in ("plot", "errorbar", "bar"):
        orig = getattr(matplotlib.axes.Axes, name)

        def wrapped(self, *a, _orig=orig, **kw):
            if kw.get("label") and "color" in kw:
                seen.append((kw["label"], kw["color"]))
            return _orig(self, *a, **kw)

        monkeypatch.setattr(matplotlib.axes.Axes, name, wrapped)
    return seen


def test_trace_figures_write_pngs_with_public_colours(tmp_path, monkeypatch):
    seen = _line_colors(monkeypatch)
    one = synthetic_traces(["lab_pd", "impedance", "preview_mpc"], seeds=(0, 1), fail="impedance")
    three = synthetic_traces(["lab_pd_3axis", "axial_only", "coupled_hard", "coupled_soft"], dof=3)
    drift = pd.concat([synthetic_traces(["impedance", "preview_fixed", "preview_adaptive"], drift=True, rate_hz=r,
                                        duration_s=6.0) for r in (25.0, 1000.0)], ignore_index=True)
    for fn, df in ((figures.traces_1dof, one), (figures.traces_3dof, three), (figures.traces_drift, drift)):
        out = fn(df, tmp_path / f"{fn.__name__}.png")
        assert out == tmp_path / f"{fn.__name__}.png"
        _png(out)
    drawn = {label: col for label, col in seen}
    for c in ("lab_pd", "impedance", "preview_mpc", "lab_pd_3axis", "coupled_soft", "preview_adaptive"):
        assert drawn[c] == COLORS[c], c
    # every labelled line of one controller has the same colour, across all figures
    assert all(COLORS.get(label, col) == col for label, col in seen)


def test_public_colours_distinct_within_each_figure():
    groups = (("lab_pd", "impedance", "preview_mpc"), figures.ABLATION_VARIANTS,
              ("lab_pd_3axis", "axial_only", "coupled_hard", "coupled_soft"), ("no_row", "coupled_hard", "coupled_soft"),
              ("impedance", "preview_fixed", "preview_adaptive", "preview_ekf"))
    for g in groups:
        assert len({COLORS[c] for c in g}) == len(g), g
    assert figures.color_of("my_ctrl", ["lab_pd", "my_ctrl"]) not in {COLORS["lab_pd"]}


def test_trace_figure_missing_column_names_it(tmp_path):
    df = synthetic_traces(["lab_pd"]).drop(columns=["force_mN"])
    with pytest.raises(FigureInputError, match="force_mN"):
        figures.traces_1dof(df, tmp_path / "x.png")
    with pytest.raises(FigureInputError, match="shear_mm_s"):
        figures.traces_3dof(synthetic_traces(["axial_only"]), tmp_path / "y.png")
    with pytest.raises(FigureInputError, match="f_hat_hz"):
        figures.traces_drift(synthetic_traces(["impedance"]), tmp_path / "z.png")
    assert not list(tmp_path.iterdir())


def test_segments_cover_windows_in_order():
    t = np.arange(0.0, 4.0, TS)
    segs = figures._segments(t, _windows_insertion(t))
    assert [s[0] for s in segs] == ["approach", "free", "ramp", "contact"]
    assert segs[1][1] == pytest.approx(1.0) and segs[1][2] == pytest.approx(2.0)
    assert segs[-1][2] == pytest.approx(4.0)


def test_units_from_names():
    assert figures.unit_of("peak_shear_contact_mm_s") == "mm/s"
    assert figures.unit_of("sensor.noise_um") == "µm"
    assert figures.unit_of("peak_force_contact_mN") == "mN"
    assert figures.unit_of("shear_violation_contact_ms") == "ms"
    assert figures.unit_of("plant.mass_ratio") == "× nominal"
    assert figures.label_of("fallback_rate") == "fallback_rate (fraction)"
    assert figures.label_of("weird") == "weird (–)"
