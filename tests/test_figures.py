"""The paper's figures (mcengine.analysis.figures) on synthetic trace and result tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from mcengine.analysis import figures
from mcengine.analysis.figures import COLORS, FigureInputError

TS = 0.002  # coarse ticks keep the synthetic tables small


def _windows_insertion(t):
    return np.select([t < 1.0, t < 2.0, t < 2.5], ["approach", "free", "ramp"], "contact")


def _windows_drift(t):
    return np.select([t < 1.0, t < 2.0, t < 5.5], ["other", "pre", "other"], "drift")


def synthetic_traces(
    controllers, dof=1, duration_s=4.0, seeds=(0,), drift=False, rate_hz=1000.0, fail=None
) -> pd.DataFrame:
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
            f_true = (
                np.where(t < 2.0, 1.2, np.minimum(1.6, 1.2 + 0.4 * (t - 2.0) / 3.0)) if drift else np.full_like(t, 1.2)
            )
            phase = 2 * np.pi * np.cumsum(f_true) * TS
            d = 150.0 * np.sin(phase)
            r_ref = np.where(t < 2.0, 500.0, np.maximum(-300.0, 500.0 - 1600.0 * (t - 2.0)))
            e = amp * np.sin(phase + 0.3 * k) + rng.normal(0.0, 1.0, t.size)
            r = r_ref - e
            edot = np.gradient(e, t) * 1e-3
            force = np.where(r < 0, 16.0 * -r * 1e-3, 0.0)
            row = {
                "controller": c,
                "seed": seed,
                "tick": np.arange(t.size),
                "t_s": t,
                "window": _windows_drift(t) if drift else _windows_insertion(t),
                "r_ref_um": r_ref,
                "r_um": r,
                "e_um": e,
                "edot_mm_s": edot,
                "p_um": d + r,
                "v_mm_s": np.gradient(d + r, t) * 1e-3,
                "d_um": d,
                "d_hat_um": np.nan if k == 0 else d + 1.0,
                "u_mN": 10.0 * np.sin(phase),
                "force_mN": force,
                "status": "ok",
            }
            if dof == 3:
                e_x, e_y = 0.7 * amp * np.cos(phase), 0.5 * amp * np.sin(phase)
                row.update(
                    e_x_um=e_x,
                    e_y_um=e_y,
                    e_lat_um=np.hypot(e_x, e_y),
                    shear_mm_s=np.abs(np.gradient(np.hypot(e_x, e_y), t)) * 1e-3 + 0.1,
                    friction_mN=0.3 * force,
                    slack_mm_s=0.0,
                    fallback=False,
                )
            if drift:
                row.update(
                    {
                        "f_hat_hz": np.nan if k == 0 else f_true + 0.05 * np.exp(-t) * k,
                        "f_true_hz": f_true,
                        "sensor.rate_hz": rate_hz,
                    }
                )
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
    three.loc[(three.controller == "coupled_hard") & three.t_s.between(3.0, 3.1), "fallback"] = True
    drift = pd.concat(
        [
            synthetic_traces(["impedance", "preview_fixed", "preview_adaptive"], drift=True, rate_hz=r, duration_s=6.0)
            for r in (25.0, 1000.0)
        ],
        ignore_index=True,
    )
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
    groups = (
        ("lab_pd", "impedance", "preview_mpc"),
        figures.ABLATION_VARIANTS,
        ("lab_pd_3axis", "axial_only", "coupled_hard", "coupled_soft"),
        ("no_row", "coupled_hard", "coupled_soft"),
        ("impedance", "preview_fixed", "preview_adaptive", "preview_ekf"),
    )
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
    with pytest.raises(FigureInputError, match="no rows"):
        figures.traces_1dof(synthetic_traces(["lab_pd"]).iloc[:0], tmp_path / "e.png")
    with pytest.raises(FigureInputError, match="no rows"):
        figures.noise_envelope(results_table("noise").iloc[:0], tmp_path / "e.png")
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
    assert figures.label_of("fallback_rate") == "fallback share of steps (fraction)"
    assert figures.label_of("weird") == "weird (–)"


def test_readable_labels_from_the_metric_registry():
    from mcengine.metrics import METRICS

    assert figures.label_of("rms_e_contact_um") == "RMS axial error, contact window (µm)"
    assert figures.label_of("peak_shear_contact_mm_s") == "peak shear velocity, contact window (mm/s)"
    assert figures.label_of("peak_edot_free_mm_s") == "peak |relative velocity|, free window (mm/s)"
    assert figures.label_of("rms_e_pre_um") == "RMS axial error, pre-drift window (µm)"
    assert figures.label_of("fallback_contact_count") == "fallback steps, contact window (count)"
    assert figures.label_of("solve_mean_us") == "mean QP solve time (µs)"
    assert figures.label_of("sensor.noise_um") == "sensor noise (µm)"
    assert figures.param_label("plant.mass_ratio") == "plant mass ratio (× nominal)"
    assert figures.param_label("sensor.latency_ms") == "sensor latency (ms)"
    for m in METRICS:  # every metric has words, not its raw name, and a unit
        label = figures.label_of(m.name)
        assert m.name not in label and "_" not in label and not label.endswith("(–)"), label


def test_reference_lines_and_log_choice():
    assert figures.reference_lines("peak_shear_contact_mm_s", {"task": {"shear_budget_mm_s": 0.6}}) == [
        (0.6, "shear budget 0.60 mm/s")
    ]
    assert figures.reference_lines("peak_shear_contact_mm_s") == [(0.8, "shear budget 0.80 mm/s")]  # the default
    assert figures.reference_lines("peak_force_contact_mN", {"controller": {"f_max_mN": 4.0}}) == [
        (4.0, "force cap 4 mN")
    ]
    assert figures.reference_lines("peak_force_contact_mN", {"controller": {"f_max_mN": float("inf")}}) == []
    assert figures.reference_lines("rms_e_free_um") == []
    assert figures.wants_log([1.0, 150.0]) and not figures.wants_log([1.0, 50.0])
    assert not figures.wants_log([0.0, 150.0])  # a zero cannot go on a log axis
    assert figures.wants_log([1.0, 2.0], log=True) and not figures.wants_log([1.0, 1e4], log=False)


def results_table(kind: str) -> pd.DataFrame:
    """A sweep result table (one row per episode) shaped like the noise / ablation / slip studies."""
    rows = []
    if kind == "noise":
        for c, slope in (("no_row", 0.11), ("coupled_hard", 0.02), ("coupled_soft", 0.018)):
            for noise in (5.0, 7.5, 10.0, 12.5, 15.0):
                for seed in range(10):
                    shear = 0.25 + slope * noise + 0.01 * (seed - 4.5)
                    rows.append(
                        dict(
                            controller=c,
                            seed=seed,
                            **{"sensor.noise_um": noise},
                            status="ok",
                            peak_shear_contact_mm_s=shear,
                            shear_violation_contact_ms=5.0 if shear > 0.8 else 0.0,
                        )
                    )
    elif kind == "ablation":
        for c, free, contact in (
            ("neither", 21.0, 147.0),
            ("preview_only", 7.0, 125.0),
            ("offset_free_only", 21.0, 32.0),
            ("full", 7.0, 1.0),
        ):
            for seed in range(30):
                rows.append(
                    dict(
                        controller=c,
                        seed=seed,
                        status="ok",
                        rms_e_free_um=free + 0.01 * seed,
                        rms_e_contact_um=contact * (1 + 0.002 * seed),
                    )
                )
    elif kind == "slip":
        for c in ("axial_only", "coupled_hard"):
            for x, y in zip((50.0, 100.0, 150.0), (33.0, 67.0, 100.0)):
                for seed in range(2):
                    rows.append(
                        dict(
                            controller=c,
                            seed=seed,
                            **{"surface.slip_x_um": x, "surface.slip_y_um": y},
                            status="ok",
                            peak_shear_contact_mm_s=(x / 110 if c == "axial_only" else 0.26) + 0.01 * seed,
                            rms_lat_contact_um=1.0,
                        )
                    )
    df = pd.DataFrame(rows)
    df.insert(0, "episode_id", range(len(df)))
    return df


def test_noise_envelope_annotates_violating_seeds(tmp_path, monkeypatch):
    import matplotlib.axes

    notes = []
    orig = matplotlib.axes.Axes.annotate
    monkeypatch.setattr(
        matplotlib.axes.Axes, "annotate", lambda self, text, *a, **k: notes.append(text) or orig(self, text, *a, **k)
    )
    df = results_table("noise")
    failed = (df.controller == "no_row") & (df["sensor.noise_um"] == 15.0) & (df.seed == 3)
    df.loc[failed, ["status", "peak_shear_contact_mm_s"]] = ["qp_infeasible", np.nan]
    _png(figures.noise_envelope(df, tmp_path / "noise.png"))
    # no_row at x µm: 0.25 + 0.11 x + 0.01 (seed - 4.5) > 0.8 on seeds 5..9 at 5 µm, every seed above;
    # the failed seed is counted in n but not as a violation; the coupled rows never violate
    assert sorted(notes) == sorted(["5/10", "10/10", "10/10", "10/10", "9/10"])


def test_noise_envelope_needs_violation_column(tmp_path):
    with pytest.raises(FigureInputError, match="shear_violation_contact_ms"):
        figures.noise_envelope(results_table("noise").drop(columns="shear_violation_contact_ms"), tmp_path / "n.png")
    assert not (tmp_path / "n.png").exists()


def test_ablation_bars_and_metric_plot(tmp_path):
    _png(
        figures.ablation_bars(
            results_table("ablation"), tmp_path / "abl.png", paper={"full": {"rms_e_contact_um": 2.0}}
        )
    )
    df = results_table("slip")
    out = figures.metric_plot(
        df,
        "peak_shear_contact_mm_s",
        tmp_path / "slip.png",
        axes=["surface.slip_x_um", "surface.slip_y_um"],
        hline=(0.8, "budget"),
    )
    _png(out)


def test_metric_plot_bad_metric_or_axis_lists_choices(tmp_path):
    df = results_table("slip")
    axes = ["surface.slip_x_um", "surface.slip_y_um"]
    with pytest.raises(FigureInputError, match=r"--plot: 'nope'.*peak_shear_contact_mm_s"):
        figures.metric_plot(df, "nope", tmp_path / "a.png", axes=axes)
    with pytest.raises(FigureInputError, match=r"--x: 'seed'.*surface.slip_x_um, surface.slip_y_um"):
        figures.metric_plot(df, "peak_shear_contact_mm_s", tmp_path / "a.png", x_axis="seed", axes=axes)
    with pytest.raises(FigureInputError, match="no grid axis"):
        figures.metric_plot(results_table("ablation"), "rms_e_free_um", tmp_path / "a.png", axes=[])
    with pytest.raises(FigureInputError, match="--plot: 'surface.slip_x_um'"):  # an axis is not a metric
        figures.metric_plot(df, "surface.slip_x_um", tmp_path / "a.png", axes=axes)
    allbad = df.assign(status="diverged")
    with pytest.raises(FigureInputError, match="no value in any status=ok"):
        figures.metric_plot(allbad, "peak_shear_contact_mm_s", tmp_path / "a.png", axes=axes)
    assert not list(tmp_path.iterdir())


def test_metric_plot_splits_lines_by_independent_axes(tmp_path, monkeypatch):
    seen = _line_colors(monkeypatch)
    rows = [
        dict(
            episode_id=i,
            controller=c,
            seed=0,
            status="ok",
            **{"sensor.noise_um": n, "plant.mass_ratio": m},
            rms_e_free_um=n * m,
        )
        for i, (c, n, m) in enumerate(
            (c, n, m) for c in ("lab_pd", "preview_mpc") for n in (5.0, 10.0) for m in (1.0, 1.5)
        )
    ]
    figures.metric_plot(
        pd.DataFrame(rows), "rms_e_free_um", tmp_path / "m.png", axes=["sensor.noise_um", "plant.mass_ratio"]
    )
    labels = [l for l, _ in seen]
    assert labels == [
        "lab_pd, plant.mass_ratio=1.0",
        "lab_pd, plant.mass_ratio=1.5",
        "preview_mpc, plant.mass_ratio=1.0",
        "preview_mpc, plant.mass_ratio=1.5",
    ]


def test_focus_ylim_clips_only_a_tall_approach_transient():
    import matplotlib.pyplot as plt

    t = np.arange(0.0, 3.0, TS)
    g = pd.DataFrame({"t_s": t, "window": _windows_insertion(t), "shear_mm_s": np.where(t < 0.05, 7.0, 0.5)})
    fig, ax = plt.subplots()
    ax.plot(t, g.shear_mm_s)
    figures._focus_ylim(ax, [("a", g)], "shear_mm_s")
    assert ax.get_ylim()[1] < 1.0 and "approach clipped" in ax.get_ylabel()
    fig2, ax2 = plt.subplots()
    g2 = g.assign(shear_mm_s=np.where(t < 0.05, 0.7, 0.5 + 0.1 * np.sin(2 * np.pi * t)))  # transient within 2x
    ax2.plot(t, g2.shear_mm_s)
    before = ax2.get_ylim()
    figures._focus_ylim(ax2, [("a", g2)], "shear_mm_s")
    assert ax2.get_ylim() == before and "clipped" not in ax2.get_ylabel()
    plt.close(fig), plt.close(fig2)


def test_case_bars_every_study_with_a_figure_draws_from_its_rows(tmp_path, monkeypatch):
    """Each registered study figure draws from a results-shaped table (the paper's own
    numbers as 'ours'), marks a failed row with its status, and a missing metric names it."""
    import math
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_force import _paper_frames

    from mcengine.studies.reproduce import STUDY_FIGURES

    force, realism = _paper_frames()
    realism.loc[1, "status"] = "diverged"
    calls = []
    real = figures.case_bars
    monkeypatch.setattr(
        figures, "case_bars", lambda df, labels, *a, **k: calls.append(list(labels)) or real(df, labels, *a, **k)
    )
    for study, df in (("force", force), ("realism", realism)):
        ((_, name, draw),) = STUDY_FIGURES[study]
        out = draw(df, tmp_path / name)
        assert Image.open(out).size[0] > 600
    assert calls[1][1] == "needle geometry"
    with pytest.raises(FigureInputError, match="rms_e_free_um"):
        figures.case_bars(
            force.drop(columns=["status"]).assign(status="ok"),
            force["controller"],
            ["rms_e_free_um"],
            tmp_path / "x.png",
        )
    assert not (tmp_path / "x.png").exists() and math.isfinite(force["rms_e_contact_um"].sum())


def test_metric_plot_draws_reference_lines_and_log_axis(tmp_path, monkeypatch):
    import matplotlib.axes

    scales, lines = [], []
    orig_scale, orig_line = matplotlib.axes.Axes.set_yscale, matplotlib.axes.Axes.axhline
    monkeypatch.setattr(
        matplotlib.axes.Axes, "set_yscale", lambda self, v, **k: scales.append(v) or orig_scale(self, v, **k)
    )
    monkeypatch.setattr(
        matplotlib.axes.Axes,
        "axhline",
        lambda self, y=0, *a, **k: lines.append((y, k.get("label"))) or orig_line(self, y, *a, **k),
    )
    df = results_table("noise")
    budget = figures.reference_lines("peak_shear_contact_mm_s", {"task": {"shear_budget_mm_s": 0.8}})
    _png(
        figures.metric_plot(df, "peak_shear_contact_mm_s", tmp_path / "n.png", axes=["sensor.noise_um"], hlines=budget)
    )
    assert (0.8, "shear budget 0.80 mm/s") in lines and "log" not in scales
    spread = df.assign(peak_shear_contact_mm_s=df.peak_shear_contact_mm_s * 10.0**df.seed)
    figures.metric_plot(spread, "peak_shear_contact_mm_s", tmp_path / "l.png", axes=["sensor.noise_um"])
    assert "log" in scales  # values over more than two decades: log by itself


def test_condition_bars_grid_free_and_per_grid_point(tmp_path, monkeypatch):
    import matplotlib.axes

    ticks = []
    orig = matplotlib.axes.Axes.set_yticks
    monkeypatch.setattr(
        matplotlib.axes.Axes,
        "set_yticks",
        lambda self, t, labels=None, **k: ticks.append(list(labels or [])) or orig(self, t, labels, **k),
    )
    abl = results_table("ablation")
    order = ["full", "neither", "preview_only", "offset_free_only"]
    w, h = _png(
        figures.condition_bars(abl, ["rms_e_free_um", "rms_e_contact_um"], tmp_path / "a.png", controllers=order)
    )
    assert ticks[0] == order
    noise = results_table("noise")
    noise.loc[noise.index[:3], "status"] = "diverged"
    _png(
        figures.condition_bars(
            noise,
            ["peak_shear_contact_mm_s"],
            tmp_path / "n.png",
            axes=["sensor.noise_um"],
            hlines={"peak_shear_contact_mm_s": [(0.8, "budget")]},
        )
    )
    assert ticks[-1][:2] == ["no_row: sensor noise 5 µm", "no_row: sensor noise 7.5 µm"]
    with pytest.raises(FigureInputError, match="rms_nope"):
        figures.condition_bars(abl, ["rms_nope"], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def _indices(method):
    params = ["plant.mass_ratio", "plant.k_env_ratio", "sensor.latency_ms", "surface.detune"]
    rows = []
    for out in ("rms_e_free_um", "rms_e_contact_um", "peak_force_contact_mN", "failed"):
        for nb in (16, 32):
            for i, p in enumerate(params):
                v = np.nan if out == "failed" else (0.1, 0.3, 0.5, 0.05)[i]
                if method == "sobol":
                    rows.append(dict(S1=v, S1_conf=0.05, ST=v + 0.1, ST_conf=0.05))
                else:
                    rows.append(dict(mu_star=30 * v, mu_star_conf=1.0, sigma=2.0))
                rows[-1].update(controller="preview_mpc", output=out, parameter=p, n_base=nb, fail_rate=0.0)
    return pd.DataFrame(rows), params


def test_sensitivity_indices_stacked_panels_readable_names(tmp_path, monkeypatch):
    import matplotlib.axes

    ticks, xlims = [], []
    orig = matplotlib.axes.Axes.set_yticks
    monkeypatch.setattr(
        matplotlib.axes.Axes,
        "set_yticks",
        lambda self, t, labels=None, **k: ticks.append(list(labels or [])) or orig(self, t, labels, **k),
    )
    orig_x = matplotlib.axes.Axes.set_xlim
    monkeypatch.setattr(
        matplotlib.axes.Axes, "set_xlim", lambda self, *a, **k: xlims.append(a) or orig_x(self, *a, **k)
    )
    ind, params = _indices("sobol")
    w, h = _png(figures.sensitivity_indices(ind, tmp_path / "indices.png", "sobol", params, n=32, bootstrap=50))
    assert w < 1.5 * h  # one column of panels, not a 6:1 strip
    assert len(ticks) == 3  # the constant failure indicator has no panel
    assert ticks[0] == [
        "plant mass ratio (× nominal)",
        "plant contact stiffness ratio (× nominal)",
        "sensor latency (ms)",
        "surface detune (fraction)",
    ]
    assert (0.0, 1.0) in xlims  # one shared [0, 1] axis
    ind, params = _indices("morris")
    _png(figures.sensitivity_indices(ind, tmp_path / "morris.png", "morris", params, n=32))
