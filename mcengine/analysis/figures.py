"""The paper's figures as PNG (the only matplotlib import in the package).

Every figure is a pure function ``(DataFrame, path, ...) -> path``: it reads a
per-step trace table (one row per tick per controller; the schema is listed in
:data:`TRACE_COLUMNS`) or a sweep result table (one row per episode), draws with
one style (:data:`STYLE`) and one colour per public controller name
(:data:`COLORS`), and writes a 150-dpi PNG. Bad input (a missing column, an
unknown metric or axis) raises :class:`FigureInputError` naming the column and
the choices, before anything is drawn or written.

Trace figures draw one episode per controller: the smallest seed in the table.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

__all__ = [
    "COLORS",
    "STYLE",
    "TRACE_COLUMNS",
    "FigureInputError",
    "color_of",
    "unit_of",
    "label_of",
    "metric_title",
    "param_label",
    "reference_lines",
    "wants_log",
    "condition_bars",
    "sensitivity_indices",
    "traces_1dof",
    "traces_3dof",
    "traces_drift",
    "noise_envelope",
    "ablation_bars",
    "metric_plot",
    "check_metric_plot",
    "plottable_metrics",
    "case_bars",
    "TRACE_FIGURES",
    "LINESTYLES",
    "ABLATION_VARIANTS",
]

DPI = 150
SPEC_BAND_UM = 20.0  # |e| < 20 µm placement spec (paper §VIII)
SHEAR_BUDGET_MM_S = 0.80  # v_shear, the 3-DOF lateral shear budget

STYLE: dict[str, object] = {
    "font.size": 8,
    "axes.titlesize": 8,
    "axes.labelsize": 8,
    "legend.fontsize": 7,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.0,
    "legend.frameon": False,
    "savefig.dpi": DPI,
    "figure.dpi": DPI,
}
"""The one rc dict every figure is drawn under."""

# Okabe-Ito colours. Names that never share a figure may share a colour (the lab-frame
# PDs, preview_mpc and full, ...); names drawn together never do (tests/test_figures.py).
COLORS: dict[str, str] = {
    # 1-DOF, Table I
    "lab_pd": "#000000",
    "impedance": "#E69F00",
    "preview_mpc": "#0072B2",
    # 1-DOF, 2x2 ablation
    "neither": "#999999",
    "preview_only": "#56B4E9",
    "offset_free_only": "#D55E00",
    "full": "#0072B2",
    # 3-DOF, Table III / slip / noise
    "lab_pd_3axis": "#000000",
    "axial_only": "#009E73",
    "coupled_hard": "#D55E00",
    "coupled_soft": "#0072B2",
    "no_row": "#CC79A7",
    # frequency drift, Table IV
    "preview_fixed": "#009E73",
    "preview_adaptive": "#0072B2",
    "preview_ekf": "#CC79A7",
}
_SPARE = ("#009E73", "#F0E442", "#56B4E9", "#CC79A7", "#882255", "#44AA99", "#AA4499", "#117733")

# Dashed where a controller's curves can coincide with another's drawn first (hard and
# soft octagon: identical until the shear row binds), so both stay visible.
LINESTYLES: dict[str, str] = {"coupled_soft": "--"}
# Drawn wider where a controller's curve lies under later ones on some panels (axial_only's
# axial error and force are the coupled forms'), so it shows as an outline.
LINEWIDTHS: dict[str, float] = {"axial_only": 1.9}

_FOCUS = ("edot_mm_s", "shear_mm_s")  # velocity panels: the approach transient must not set the scale

# Shaded task windows (light fills) in trace figures; the others are only labelled.
_WINDOW_FILL = {"free": "#56B4E9", "contact": "#E69F00", "pre": "#56B4E9", "drift": "#E69F00"}

TRACE_COLUMNS: dict[str, tuple[str, ...]] = {
    "common": (
        "controller",
        "seed",
        "tick",
        "t_s",
        "window",
        "r_ref_um",
        "r_um",
        "e_um",
        "edot_mm_s",
        "p_um",
        "v_mm_s",
        "d_um",
        "d_hat_um",
        "u_mN",
        "force_mN",
        "status",
    ),
    "3dof": ("e_x_um", "e_y_um", "e_lat_um", "shear_mm_s", "friction_mN", "slack_mm_s", "fallback"),
    "drift": ("f_hat_hz", "f_true_hz", "sensor.rate_hz"),
}
"""The trace table's columns: common, plus the 3-DOF and drift additions."""

_UNITS = (  # name suffix -> unit, longest first
    ("_mm_s", "mm/s"),
    ("_um", "µm"),
    ("_mN", "mN"),
    ("_ms", "ms"),
    ("_us", "µs"),
    ("_hz", "Hz"),
    ("_N", "N"),
    ("_s", "s"),
    ("_ratio", "× nominal"),
    ("_rate", "fraction"),
    ("_count", "count"),
    ("detune", "fraction"),
    ("steps", "count"),
)


class FigureInputError(ValueError):
    """A figure was asked for data the table does not have (the message names it)."""


def unit_of(name: str) -> str | None:
    """The unit a column name's suffix states (``peak_shear_contact_mm_s`` -> ``mm/s``)."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return None


_SIGNALS = {  # metric signal -> words (mcengine.metrics.Signals)
    "e": "axial error",
    "edot": "relative velocity",
    "e_lat": "lateral error",
    "shear": "shear velocity",
    "force": "contact force",
    "friction": "friction force",
    "slack": "QP slack",
    "fallback": "fallback",
}
_WINDOWS = {"free": "free window", "contact": "contact window", "drift": "drift window", "all": "whole episode"}
_REDUCES = {
    "rms": "RMS {}",
    "mean": "mean {}",
    "peak_abs": "peak |{}|",
    "max": "peak {}",
    "ripple": "{} ripple (max − min)",
    "time_above_budget": "time {} above budget",
    "count": "{} steps",
    "rate": "{} share of steps",
}
_OTHER_COLUMNS = {  # result columns that are not registry metrics
    "solve_mean_us": ("mean QP solve time", "µs"),
    "solve_p95_us": ("95th-percentile QP solve time", "µs"),
    "solve_max_us": ("max QP solve time", "µs"),
    "admm_fraction": ("share of QPs solved by ADMM", "fraction"),
    "steps": ("control steps", "count"),
    "t_fail_s": ("time of failure", "s"),
}
_WORDS = {"k env": "contact stiffness", "f c": "cardiac rate", "a c": "cardiac amplitude", "f max": "force cap"}


def _registry() -> dict[str, object]:
    """The metric registry by column name (:data:`mcengine.metrics.METRICS`)."""
    from mcengine.metrics import METRICS

    return {m.name: m for m in METRICS}


def metric_title(name: str) -> str:
    """A result column in words, without its unit: ``rms_e_contact_um`` -> ``RMS axial error,
    contact window``; a column the metric registry does not hold is named from its name."""
    if name in _OTHER_COLUMNS:
        return _OTHER_COLUMNS[name][0]
    m = _registry().get(name)
    if m is None:
        return param_label(name, unit=False)
    sig = _SIGNALS.get(m.signal, m.signal)
    if m.signal == "slack" and "slack_f" in name:
        sig = "force-row QP slack"
    what = _REDUCES.get(m.reduce, m.reduce + " {}").format(sig)
    window = "pre-drift window" if "_pre_" in name else _WINDOWS.get(m.window, m.window)
    return f"{what}, {window}" if m.window != "all" else what


def param_label(name: str, unit: bool = True) -> str:
    """A config key or column in words: ``sensor.noise_um`` -> ``sensor noise (µm)``,
    ``plant.k_env_ratio`` -> ``plant contact stiffness (× nominal)``."""
    u = unit_of(name)
    base = name
    for suffix, su in _UNITS:
        if su == u and name.endswith(suffix) and suffix.startswith("_") and suffix != "_ratio":
            base = name[: -len(suffix)]
            break
    words = base.replace(".", " ").replace("_", " ")
    for raw, nice in _WORDS.items():
        words = words.replace(raw, nice)
    return f"{words} ({u})" if unit and u else words


def label_of(name: str) -> str:
    """Axis label: the column in words and its unit (``RMS axial error, contact window (µm)``),
    '(–)' when it has none."""
    if name in _OTHER_COLUMNS:
        title, unit = _OTHER_COLUMNS[name]
        return f"{title} ({unit})"
    if name in _registry():
        return f"{metric_title(name)} ({_metric_unit(name) or '–'})"
    return param_label(name, unit=False) + f" ({unit_of(name) or '–'})"


def _metric_unit(name: str) -> str | None:
    m = _registry().get(name)
    if m is not None and m.reduce == "count":
        return "count"
    if m is not None and m.reduce == "rate":
        return "fraction"
    return unit_of(name)


def reference_lines(metric: str, config: Mapping[str, object] | None = None) -> list[tuple[float, str]]:
    """(value, label) lines a metric is read against, from the study's config (the stored
    resolved config; missing keys: the defaults of :mod:`mcengine.params`): the shear
    budget ``task.shear_budget_mm_s`` on shear-velocity peaks, a finite force cap
    ``controller.f_max_mN`` on contact-force peaks."""
    m = _registry().get(metric)
    if m is None:
        return []
    cfg = config or {}

    def value(section: str, key: str) -> float:
        got = (cfg.get(section) or {}).get(key) if isinstance(cfg.get(section), Mapping) else None
        if got is None:
            from mcengine import params

            model = {"task": params.TaskParams, "controller": params.ControllerParams}[section]
            got = model.model_fields[key].default
        return float(got)

    if m.signal == "shear" and m.reduce in ("max", "peak_abs"):
        v = value("task", "shear_budget_mm_s")
        return [(v, f"shear budget {v:.2f} mm/s")]
    if m.signal == "force" and m.reduce == "max":
        v = value("controller", "f_max_mN")
        if np.isfinite(v):
            return [(v, f"force cap {v:g} mN")]
    return []


def wants_log(values: Iterable[float], log: bool | None = None) -> bool:
    """``log`` if given; else True where the positive finite values span more than two decades
    (and none is zero or negative, which a log axis cannot show)."""
    if log is not None:
        return bool(log)
    v = np.asarray(list(values), float)
    v = v[np.isfinite(v)]
    if not v.size or (v <= 0).any():
        return False
    return bool(v.max() / v.min() > 100.0)


def color_of(controller: str, others: Sequence[str] = ()) -> str:
    """The controller's colour; an unknown name gets a spare colour by its place in ``others``."""
    if controller in COLORS:
        return COLORS[controller]
    unknown = [c for c in others if c not in COLORS] or [controller]
    i = unknown.index(controller) if controller in unknown else 0
    return _SPARE[i % len(_SPARE)]


def _require(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise FigureInputError(
            f"{what}: the table has no column(s) {', '.join(missing)}; it has {', '.join(map(str, df.columns))}"
        )
    if df.empty:
        raise FigureInputError(f"{what}: the table has no rows")


def _save(fig, path: str | Path, layout: bool = True) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if layout:
        fig.tight_layout()
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _ordered(names: Iterable[str], preferred: Sequence[str]) -> list[str]:
    """``names`` (first-appearance order) with ``preferred`` ones first, in that order."""
    names = list(dict.fromkeys(names))
    return [n for n in preferred if n in names] + [n for n in names if n not in preferred]


# --------------------------------------------------------------------------- traces


def _episodes(df: pd.DataFrame, preferred: Sequence[str]) -> list[tuple[str, pd.DataFrame]]:
    """(controller, its smallest seed's rows sorted by tick), preferred controllers first."""
    out = []
    for c in _ordered(df["controller"], preferred):
        g = df[df["controller"] == c]
        g = g[g["seed"] == g["seed"].min()].sort_values("tick", kind="stable")
        out.append((c, g))
    return out


def _segments(t: np.ndarray, window: np.ndarray) -> list[tuple[str, float, float]]:
    """Contiguous runs of one window value: (window, t_start, t_end)."""
    if len(t) == 0:
        return []
    cut = np.flatnonzero(window[1:] != window[:-1]) + 1
    starts = np.r_[0, cut]
    ends = np.r_[cut, len(t)]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return [(str(window[a]), float(t[a]), float(t[b - 1]) + dt) for a, b in zip(starts, ends)]


def _shade_windows(axes, ref: pd.DataFrame, label_top: bool = True) -> None:
    """Shade the free/contact (pre/drift) windows on every axis; name each window above the top one."""
    segs = _segments(ref["t_s"].to_numpy(float), ref["window"].astype(str).to_numpy())
    for ax in axes:
        for w, a, b in segs:
            if w in _WINDOW_FILL:
                ax.axvspan(a, b, color=_WINDOW_FILL[w], alpha=0.10, lw=0, zorder=0)
            ax.axvline(a, color="0.6", lw=0.4, ls=":", zorder=0)
    if label_top:
        top = axes[0]
        tr = top.get_xaxis_transform()
        for w, a, b in segs:
            if w != "other":
                top.text((a + b) / 2, 1.02, w, transform=tr, ha="center", va="bottom", fontsize=7, color="0.3")


def _mark_failure(ax, g: pd.DataFrame, col: str, color: str, say: bool = False) -> None:
    """An 'x' at the last tick of an episode that did not end ok (``say``: and its status and time)."""
    status = g["status"].iloc[-1] if len(g) else "ok"
    if status != "ok" and len(g):
        last = g.iloc[-1]
        ax.plot(last["t_s"], last[col], "x", color=color, ms=5, mew=1.2, label=None)
        if say:
            ax.annotate(
                f"{status} at {last['t_s']:.3g} s",
                (last["t_s"], last[col]),
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=6,
                color=color,
                zorder=6,
                bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5),
            )


def _focus_ylim(ax, episodes: Sequence[tuple[str, pd.DataFrame]], col: str) -> None:
    """Clip the y range to the ticks after the approach when an approach transient is more
    than twice as tall as anything later; say so on the axis."""
    full, later = [], []
    for _, g in episodes:
        v = g[col].to_numpy(float)
        full.append(v)
        later.append(v[g["window"].astype(str).to_numpy() != "approach"])
    full, later = np.concatenate(full), np.concatenate(later)
    full, later = full[np.isfinite(full)], later[np.isfinite(later)]
    if not later.size or not full.size:
        return
    lo, hi = float(later.min()), float(later.max())
    span = (hi - lo) or abs(hi) or 1.0
    if float(full.max()) - float(full.min()) > 2.0 * span:
        ax.set_ylim(lo - 0.12 * span, hi + 0.12 * span)
        ax.set_ylabel(ax.get_ylabel() + "\n(approach clipped)")


def _trace_panels(
    df: pd.DataFrame,
    panels: Sequence[tuple[str, str]],
    preferred: Sequence[str],
    path: str | Path,
    decorate=None,
    width: float = 6.4,
) -> Path:
    """Stacked panels sharing t: each (column, y label); one line per controller."""
    episodes = _episodes(df, preferred)
    names = [c for c, _ in episodes]
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            len(panels), 1, sharex=True, figsize=(width, 1.45 * len(panels) + 0.6), layout="constrained"
        )
        axes = np.atleast_1d(axes)
        for i, (ax, (col, ylabel)) in enumerate(zip(axes, panels)):
            for c, g in episodes:
                col_c = color_of(c, names)
                ax.plot(g["t_s"], g[col], color=col_c, ls=LINESTYLES.get(c, "-"), lw=LINEWIDTHS.get(c, 1.0), label=c)
                _mark_failure(ax, g, col, col_c, say=i == 0)
            ax.set_ylabel(ylabel)
        for ax, (col, _) in zip(axes, panels):
            if col in _FOCUS:
                _focus_ylim(ax, episodes, col)
        if decorate is not None:
            decorate(axes)
        _shade_windows(axes, max((g for _, g in episodes), key=len))  # the longest episode has every window
        axes[-1].set_xlabel("t (s)")
        axes[-1].set_xlim(float(df["t_s"].min()), float(df["t_s"].max()))
        handles, labels = axes[0].get_legend_handles_labels()
        keep = [(h, l) for h, l in zip(handles, labels) if l in names]
        fig.legend([h for h, _ in keep], [l for _, l in keep], loc="outside upper center", ncol=min(len(keep), 4))
        return _save(fig, path, layout=False)


def _check_trace(df: pd.DataFrame, extra: Sequence[str], what: str) -> None:
    _require(df, ("controller", "seed", "tick", "t_s", "window", "status", *extra), what)


def _symlog_if_wide(ax, values: np.ndarray, linthresh: float) -> None:
    """Symmetric-log y when the traces span more than ~20x the linear threshold (lab PD vs MPC)."""
    v = np.abs(values[np.isfinite(values)])
    if v.size and v.max() > 20 * linthresh:
        ax.set_yscale("symlog", linthresh=linthresh, linscale=1.0)
        mags = [linthresh] + [10.0**k for k in range(1, 7) if 10.0**k > 2 * linthresh and 10.0**k <= 1.5 * v.max()]
        signs = (1,) if np.nanmin(values) >= 0 else (1, -1)  # a norm: no negative ticks
        if len(signs) == 1:
            ax.set_ylim(bottom=0.0)
        ticks = [0.0] + [s * m for m in mags for s in signs]
        ax.yaxis.set_major_locator(matplotlib.ticker.FixedLocator(sorted(set(ticks))))
        ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}"))
        ax.yaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_ylabel(ax.get_ylabel().replace(")", ", symlog)"))


def traces_1dof(df: pd.DataFrame, path: str | Path) -> Path:
    """Fig. 1-DOF: e with the ±20 µm spec band, relative velocity, contact force."""
    cols = ("e_um", "edot_mm_s", "force_mN")
    _check_trace(df, cols, "traces_1dof")

    def decorate(axes):
        ax = axes[0]
        ax.axhspan(-SPEC_BAND_UM, SPEC_BAND_UM, color="#009E73", alpha=0.15, lw=0, zorder=0)
        ax.axhline(SPEC_BAND_UM, color="#009E73", lw=0.6, ls="--")
        ax.axhline(-SPEC_BAND_UM, color="#009E73", lw=0.6, ls="--")
        ax.text(
            0.005,
            SPEC_BAND_UM,
            "±20 µm spec",
            transform=ax.get_yaxis_transform(),
            ha="left",
            va="bottom",
            fontsize=6,
            color="#007755",
            zorder=5,
            bbox=dict(fc="white", ec="none", alpha=0.7, pad=0.5),
        )
        _symlog_if_wide(ax, df["e_um"].to_numpy(float), SPEC_BAND_UM)

    return _trace_panels(
        df,
        [("e_um", "e (µm)"), ("edot_mm_s", "ė (mm/s)"), ("force_mN", "contact force (mN)")],
        ("lab_pd", "impedance", "preview_mpc"),
        path,
        decorate,
    )


def traces_3dof(df: pd.DataFrame, path: str | Path) -> Path:
    """Fig. 3-DOF: lateral and axial placement, lateral shear with the 0.80 mm/s budget, contact force."""
    cols = ("e_lat_um", "e_um", "shear_mm_s", "force_mN")
    _check_trace(df, cols, "traces_3dof")
    preferred = ("lab_pd_3axis", "axial_only", "coupled_hard", "coupled_soft")

    def decorate(axes):
        _symlog_if_wide(axes[0], df["e_lat_um"].to_numpy(float), SPEC_BAND_UM)
        ax = axes[1]
        ax.axhspan(-SPEC_BAND_UM, SPEC_BAND_UM, color="#009E73", alpha=0.15, lw=0, zorder=0)
        _symlog_if_wide(ax, df["e_um"].to_numpy(float), SPEC_BAND_UM)
        ax = axes[2]
        ax.axhline(SHEAR_BUDGET_MM_S, color="#CC0000", lw=0.8, ls="--")
        ax.text(
            0.995,
            SHEAR_BUDGET_MM_S,
            "0.80 mm/s budget",
            transform=ax.get_yaxis_transform(),
            ha="right",
            va="bottom",
            fontsize=6,
            color="#CC0000",
            zorder=5,
            bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5),
        )
        if "fallback" in df.columns:  # ticks where the QP fell back to the decaying command: rings on the curve
            episodes = _episodes(df, preferred)
            names = [c for c, _ in episodes]
            counts = []
            for c, g in episodes:
                fb = g[g["fallback"].astype(bool)]
                if len(fb):
                    ax.plot(fb["t_s"], fb["shear_mm_s"], "o", ms=3, mfc="none", mew=0.6, color=color_of(c, names))
                    counts.append(f"{c} {len(fb)}")
            if counts:
                ax.text(
                    0.005,
                    0.97,
                    "○ QP fallback ticks: " + ", ".join(counts),
                    transform=ax.transAxes,
                    ha="left",
                    va="top",
                    fontsize=6,
                    color="0.25",
                    bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5),
                )

    return _trace_panels(
        df,
        [
            ("e_lat_um", "lateral ‖e_xy‖ (µm)"),
            ("e_um", "axial e (µm)"),
            ("shear_mm_s", "lateral shear (mm/s)"),
            ("force_mN", "contact force (mN)"),
        ],
        preferred,
        path,
        decorate,
    )


def traces_drift(df: pd.DataFrame, path: str | Path) -> Path:
    """Fig. drift: e and relative velocity at each sensing rate (columns), f_hat against the true rate."""
    _check_trace(df, ("e_um", "edot_mm_s", "f_hat_hz", "f_true_hz", "sensor.rate_hz"), "traces_drift")
    preferred = ("impedance", "preview_fixed", "preview_adaptive", "preview_ekf")
    rates = sorted(pd.unique(df["sensor.rate_hz"]))
    names = _ordered(df["controller"], preferred)
    rows = [("e_um", "e (µm)"), ("edot_mm_s", "ė (mm/s)"), ("f_hat_hz", "cardiac rate (Hz)")]
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            len(rows),
            len(rates),
            sharex=True,
            sharey="row",
            layout="constrained",
            figsize=(3.3 * len(rates) + 0.4, 1.45 * len(rows) + 0.6),
            squeeze=False,
        )
        for j, rate in enumerate(rates):
            sub = df[df["sensor.rate_hz"] == rate]
            episodes = _episodes(sub, preferred)
            col_axes = axes[:, j]
            for (col, ylabel), ax in zip(rows, col_axes):
                for c, g in episodes:
                    if col == "f_hat_hz" and not g[col].notna().any():
                        continue  # no frequency estimate (feedback, fixed preview)
                    ax.plot(g["t_s"], g[col], color=color_of(c, names), ls=LINESTYLES.get(c, "-"), label=c)
                    _mark_failure(ax, g, col, color_of(c, names), say=col == "e_um")
                if j == 0:
                    ax.set_ylabel(ylabel)
            ref = max((g for _, g in episodes), key=len)
            col_axes[2].plot(ref["t_s"], ref["f_true_hz"], color="0.3", ls="--", lw=0.9, label="true rate")
            _shade_windows(col_axes, ref)
            col_axes[0].set_title(f"{_rate_name(rate)} sensing", pad=12)
            col_axes[-1].set_xlabel("t (s)")
            col_axes[-1].set_xlim(float(sub["t_s"].min()), float(sub["t_s"].max()))
        seen: dict[str, object] = {}
        for ax in axes.ravel():
            for h, l in zip(*ax.get_legend_handles_labels()):
                seen.setdefault(l, h)
        order = [n for n in names if n in seen] + ["true rate"] * ("true rate" in seen)
        fig.legend([seen[n] for n in order], order, loc="outside upper center", ncol=min(len(order), 5))
        return _save(fig, path, layout=False)


def _rate_name(rate: float) -> str:
    return f"{rate / 1000:g} kHz" if rate >= 1000 else f"{rate:g} Hz"


# --------------------------------------------------------------------------- result tables


def _ok(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["status"] == "ok"] if "status" in df.columns else df


def noise_envelope(
    df: pd.DataFrame, path: str | Path, metric: str = "peak_shear_contact_mm_s", axis: str = "sensor.noise_um"
) -> Path:
    """Mean peak contact shear vs sensor noise per controller; whiskers min–max over seeds; the
    budget line; ``k/n`` above a point where k of n seeds violated the budget
    (``shear_violation_contact_ms > 0``, as ``mcengine reproduce`` counts them)."""
    _require(df, ("controller", "status", axis, metric, "shear_violation_contact_ms"), "noise_envelope")
    names = list(dict.fromkeys(df["controller"]))
    xs = np.sort(pd.unique(df[axis]).astype(float))
    step = float(np.min(np.diff(xs))) if len(xs) > 1 else 1.0
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(5.0, 3.2))
        for i, c in enumerate(names):
            g = df[df["controller"] == c]
            ok = _ok(g)
            stats = ok.groupby(axis)[metric].agg(["mean", "min", "max"]).reindex(xs)
            viol = ok.assign(v=ok["shear_violation_contact_ms"] > 0).groupby(axis)["v"].sum().reindex(xs)
            total = g.groupby(axis).size().reindex(xs)
            dx = (i - (len(names) - 1) / 2) * 0.06 * step  # dodge so whiskers do not overlap
            x = xs + dx
            m = stats["mean"].to_numpy()
            err = np.vstack([m - stats["min"].to_numpy(), stats["max"].to_numpy() - m])
            col = color_of(c, names)
            ax.errorbar(
                x, m, yerr=err, color=col, ls=LINESTYLES.get(c, "-"), marker="o", ms=3.5, capsize=2.5, lw=1.0, label=c
            )
            for xi, hi, k, n in zip(x, stats["max"].to_numpy(), viol.to_numpy(), total.to_numpy()):
                if np.isfinite(hi) and k and k > 0:
                    ax.annotate(
                        f"{int(k)}/{int(n)}",
                        (xi, hi),
                        xytext=(0, 3),
                        textcoords="offset points",
                        ha="center",
                        va="bottom",
                        fontsize=6,
                        color=col,
                    )
        ax.axhline(SHEAR_BUDGET_MM_S, color="#CC0000", lw=0.8, ls="--", label=f"budget {SHEAR_BUDGET_MM_S:.2f} mm/s")
        ax.set_xlabel(f"sensor noise, RMS per axis ({unit_of(axis) or '–'})")
        ax.set_ylabel("peak contact shear (mm/s)")
        ax.set_xticks(xs)
        ax.set_ylim(bottom=0)
        ax.margins(y=0.12)
        ax.legend(loc="upper left", title="mean, whiskers min–max over seeds; k/n = seeds violating", title_fontsize=6)
        return _save(fig, path)


ABLATION_VARIANTS = ("neither", "preview_only", "offset_free_only", "full")


def ablation_bars(
    df: pd.DataFrame,
    path: str | Path,
    metrics: Sequence[str] = ("rms_e_free_um", "rms_e_contact_um"),
    paper: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """The 2x2 ablation as grouped bars (one group per metric, one bar per variant), log y;
    bar = mean over ok seeds, whiskers min–max; ``paper`` values, if given, as black ticks."""
    _require(df, ("controller", "status", *metrics), "ablation_bars")
    names = _ordered(df["controller"], ABLATION_VARIANTS)
    ok = _ok(df)
    width = 0.8 / max(len(names), 1)
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(5.0, 3.2))
        for i, c in enumerate(names):
            g = ok[ok["controller"] == c]
            mean = np.array([g[m].mean() for m in metrics])
            lo = np.array([g[m].min() for m in metrics])
            hi = np.array([g[m].max() for m in metrics])
            x = np.arange(len(metrics)) + (i - (len(names) - 1) / 2) * width
            col = color_of(c, names)
            ax.bar(x, mean, width * 0.9, color=col, label=f"{c} (n={len(g)})", zorder=2)
            ax.errorbar(
                x, mean, yerr=np.vstack([mean - lo, hi - mean]), fmt="none", ecolor="0.2", capsize=2, lw=0.8, zorder=3
            )
            for xi, m in zip(x, metrics):
                ref = (paper or {}).get(c, {}).get(m)
                if ref is not None:
                    ax.plot(
                        [xi - width * 0.45, xi + width * 0.45],
                        [ref, ref],
                        color="k",
                        lw=1.4,
                        zorder=4,
                        label="paper" if (i, m) == (0, metrics[0]) else None,
                    )
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(metrics)))
        ax.set_xticklabels([_metric_name(m) for m in metrics])
        ax.set_ylabel(f"RMS relative placement error ({unit_of(metrics[0]) or '–'}, log)")
        ax.grid(axis="x", visible=False)
        handles, labels = ax.get_legend_handles_labels()
        order = sorted(range(len(labels)), key=lambda i: labels[i] == "paper")  # the variants first
        handles, labels = [handles[i] for i in order], [labels[i] for i in order]
        ax.legend(
            handles,
            labels,
            loc="upper left",
            ncol=2,
            title="mean over seeds; whiskers min–max" + ("; black: paper" if paper else ""),
            title_fontsize=6,
        )
        ax.margins(y=0.25)
        return _save(fig, path)


def case_bars(
    df: pd.DataFrame,
    labels: pd.Series,
    metrics: Sequence[str],
    path: str | Path,
    paper: Mapping[str, Mapping[str, float]] | None = None,
    title: str | None = None,
    hlines: Mapping[str, tuple[float, str]] | None = None,
) -> Path:
    """A study's rows side by side: one panel per metric, one horizontal bar per row label
    (``labels``, aligned with ``df``; first-appearance order) = mean over ok seeds, whiskers
    min–max, ``paper`` values as black ticks, a failed row's status written in its place; a
    panel whose values span more than 30x is drawn on a log axis. ``hlines``: metric ->
    (value, label) reference lines (a budget, a cap)."""
    _require(df, ("status", *metrics), "case_bars")
    if len(labels) != len(df):
        raise FigureInputError(f"case_bars: {len(labels)} labels for {len(df)} rows")
    labels = pd.Series(np.asarray(labels), index=df.index)
    rows = list(dict.fromkeys(labels))
    y = np.arange(len(rows))
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, len(metrics), figsize=(2.2 + 2.3 * len(metrics), 0.9 + 0.22 * len(rows)), squeeze=False, sharey=True
        )
        for ax, m in zip(axes[0], metrics):
            mean, lo, hi, notes = [], [], [], []
            for r in rows:
                g = df[labels == r]
                v = g.loc[g["status"] == "ok", m].astype(float)
                v = v[np.isfinite(v)]
                mean.append(v.mean() if len(v) else np.nan)
                lo.append(v.min() if len(v) else np.nan)
                hi.append(v.max() if len(v) else np.nan)
                bad = g["status"][g["status"] != "ok"]
                notes.append(", ".join(f"{k} {n}/{len(g)}" for k, n in bad.value_counts().items()))
            mean, lo, hi = (np.array(a, float) for a in (mean, lo, hi))
            ax.barh(
                y, np.nan_to_num(mean), 0.7, color="#0072B2", alpha=0.85, zorder=2, label="ours (mean over ok seeds)"
            )
            ax.errorbar(
                mean, y, xerr=np.vstack([mean - lo, hi - mean]), fmt="none", ecolor="0.2", capsize=2, lw=0.8, zorder=3
            )
            refs = [(paper or {}).get(r, {}).get(m) for r in rows]
            ry = [yi for yi, v in zip(y, refs) if v is not None and np.isfinite(v)]
            rv = [v for v in refs if v is not None and np.isfinite(v)]
            if rv:
                ax.plot(rv, ry, "|", color="k", ms=9, mew=1.6, zorder=4, label="paper")
            for yi, note in zip(y, notes):
                if note:
                    ax.text(
                        0.02, yi, note, transform=ax.get_yaxis_transform(), va="center", fontsize=6, color="#D55E00"
                    )
            if hlines and m in hlines:
                value, text = hlines[m]
                ax.axvline(value, color="#D55E00", ls="--", lw=0.8, label=text)
            pos = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in (lo, hi, np.array(rv, float))])
            if pos.size and pos.max() / pos.min() > 30:
                ax.set_xscale("log")
            ax.set_xlabel(f"{m} ({unit_of(m) or '–'})")
            ax.set_yticks(y, rows)
            ax.set_ylim(len(rows) - 0.5, -0.5)
            ax.grid(axis="y", visible=False)
        handles, names = [], []
        for ax in axes[0]:  # one legend above the panels, each entry once
            for h, n in zip(*ax.get_legend_handles_labels()):
                if n not in names:
                    handles.append(h)
                    names.append(n)
        axes[0, 0].legend(handles, names, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=len(names), fontsize=6)
        if title:
            fig.suptitle(title, fontsize=8)
        return _save(fig, path)


def _metric_name(metric: str) -> str:
    named = {"rms_e_free_um": "free window (hover)", "rms_e_contact_um": "contact window (hold)"}
    return named.get(metric, metric)


def _axes_guess(df: pd.DataFrame) -> list[str]:
    return [c for c in df.columns if "." in c]


def plottable_metrics(df: pd.DataFrame, axes: Sequence[str]) -> list[str]:
    """Numeric, non-bool columns that are not identity, axes or run columns."""
    skip = {"episode_id", "seed", "t_fail_s", *axes}
    return [
        c
        for c in df.columns
        if c not in skip and pd.api.types.is_numeric_dtype(df[c]) and not pd.api.types.is_bool_dtype(df[c])
    ]


def check_metric_plot(df: pd.DataFrame, metric: str, x_axis: str | None, axes: Sequence[str]) -> None:
    """Raise FigureInputError (naming --plot / --x and the choices) unless the plot can be drawn."""
    _require(df, ("controller", "status"), "metric_plot")
    choices = plottable_metrics(df, axes)
    if metric not in choices:
        raise FigureInputError(f"--plot: {metric!r} is not a metric column; choose from {', '.join(choices)}")
    if not axes:
        raise FigureInputError("--x: the results have no grid axis to plot against (the study has no grid: or zip:)")
    if x_axis is not None and x_axis not in axes:
        raise FigureInputError(f"--x: {x_axis!r} is not a grid axis; choose from {', '.join(axes)}")
    if not df.loc[df["status"] == "ok", metric].notna().any():
        raise FigureInputError(f"--plot: {metric} has no value in any status=ok episode")


def metric_plot(
    df: pd.DataFrame,
    metric: str,
    path: str | Path,
    x_axis: str | None = None,
    axes: Sequence[str] | None = None,
    hline: tuple[float, str] | None = None,
    log: bool | None = None,
    hlines: Sequence[tuple[float, str]] = (),
    controllers: Sequence[str] = (),
) -> Path:
    """``metric`` against a grid axis per controller: mean ± std over ok seeds.

    ``axes`` are the grid/zip axis columns (default: the dotted column names); ``x_axis``
    defaults to the first. Other axes that vary independently of x split a controller's
    line (one per value); zip partners of x (determined by it) do not. ``hline`` /
    ``hlines``: (value, label) of reference lines (a budget). ``log``: a log y axis (None:
    where the values span more than two decades). ``controllers``: the legend's order
    (the config's; others after, in first-appearance order).
    """
    axes = list(axes) if axes is not None else _axes_guess(df)
    check_metric_plot(df, metric, x_axis, axes)
    x_axis = x_axis or axes[0]
    split = [a for a in axes if a != x_axis and df.groupby(x_axis)[a].nunique(dropna=False).max() > 1]
    ok = _ok(df)
    xs_all = pd.unique(df[x_axis])
    numeric_x = pd.api.types.is_numeric_dtype(df[x_axis])
    order = sorted(xs_all) if numeric_x else list(xs_all)
    pos = {v: (float(v) if numeric_x else float(i)) for i, v in enumerate(order)}
    names = _ordered(df["controller"], controllers)
    lines = [*([hline] if hline is not None else []), *hlines]
    styles, markers = ("-", "--", ":", "-."), ("o", "s", "^", "D", "v", "P")
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(5.0, 3.2))
        for c in names:
            g = ok[ok["controller"] == c]
            groups = [((), g)] if not split else list(g.groupby(split, sort=True))
            for k, (key, sub) in enumerate(groups):
                st = sub.groupby(x_axis)[metric].agg(["mean", "std", "count"])
                st = st.reindex([v for v in order if v in st.index])
                x = np.array([pos[v] for v in st.index])
                label = (
                    c
                    if not split
                    else f"{c}, "
                    + ", ".join(f"{a}={v}" for a, v in zip(split, key if isinstance(key, tuple) else (key,)))
                )
                ax.errorbar(
                    x,
                    st["mean"],
                    yerr=st["std"].fillna(0.0),
                    color=color_of(c, names),
                    ls=styles[k % len(styles)] if split else LINESTYLES.get(c, "-"),
                    marker=markers[k % len(markers)],
                    ms=3.5,
                    capsize=2.5,
                    label=label,
                )
        for value, text in lines:
            ax.axhline(value, color="#CC0000", lw=0.8, ls="--", label=text)
        vals = ok[metric].astype(float)
        if wants_log([*vals, *(v for v, _ in lines)], log):
            ax.set_yscale("log")
        for v in order:  # grid values where no episode ended ok: say why nothing is drawn there
            at = df[df[x_axis] == v]
            if not (at["status"] == "ok").any():
                why = ", ".join(sorted(map(str, pd.unique(at["status"]))))
                ax.annotate(
                    f"no ok episode ({why})",
                    (pos[v], 0.5),
                    xycoords=("data", "axes fraction"),
                    ha="center",
                    va="center",
                    rotation=90,
                    fontsize=6,
                    color="0.35",
                )
        partners = [a for a in axes if a != x_axis and a not in split]
        xlabel = label_of(x_axis) + ("; with " + ", ".join(map(param_label, partners)) if partners else "")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label_of(metric) + (", log" if ax.get_yscale() == "log" else ""))
        ticks = [pos[v] for v in order]
        span = (max(ticks) - min(ticks)) or 1.0
        ax.set_xlim(min(ticks) - 0.06 * span, max(ticks) + 0.06 * span)
        if not numeric_x:
            ax.set_xticks(ticks)
            ax.set_xticklabels([str(v) for v in order])
        elif len(ticks) < 2 or np.min(np.diff(ticks)) > 0.06 * span:  # one tick per value unless they crowd
            ax.set_xticks(ticks)
            ax.set_xticklabels([f"{v:g}" for v in order])
        n_seeds = ok.groupby(["controller", *axes])[metric].count()
        seeds = (
            f"{int(n_seeds.min())}–{int(n_seeds.max())}"
            if len(n_seeds) and n_seeds.min() != n_seeds.max()
            else (f"{int(n_seeds.min())}" if len(n_seeds) else "0")
        )
        ax.set_title(f"{metric_title(metric)}: mean ± std over {seeds} ok seed(s)", loc="left")
        handles, labels = ax.get_legend_handles_labels()
        below = len(labels) > 6 or max(map(len, labels), default=0) > 40
        if below:  # long case labels: a legend under the axes, which keep their size
            fig.tight_layout()
            ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.2), ncol=1)
        else:
            ax.legend(loc="best")
        return _save(fig, path, layout=not below)


def _point_text(axes: Sequence[str], values: Sequence[object]) -> str:
    """``sensor noise 5 µm, plant mass ratio 1.5`` for one grid point."""
    parts = []
    for a, v in zip(axes, values):
        u = unit_of(a)
        text = f"{v:g}" if isinstance(v, (int, float, np.floating, np.integer)) else str(v)
        parts.append(f"{param_label(a, unit=False)} {text}" + (f" {u}" if u and u != "× nominal" else ""))
    return ", ".join(parts)


def condition_bars(
    df: pd.DataFrame,
    metrics: Sequence[str],
    path: str | Path,
    axes: Sequence[str] = (),
    controllers: Sequence[str] = (),
    log: bool | None = None,
    hlines: Mapping[str, Sequence[tuple[float, str]]] | None = None,
    title: str | None = None,
) -> Path:
    """A study without a grid (or any study, per grid point): one panel per metric, one
    horizontal bar per controller (x grid point of ``axes``, rows in the table's order,
    ``controllers`` first in their order) = mean over ok seeds, whiskers ± std, a dot per
    seed; a row's non-ok episodes are counted at its right. ``log``: log x axes (None: a
    panel whose values span more than two decades). ``hlines``: metric -> (value, label)
    reference lines (a budget)."""
    axes = list(axes)
    _require(df, ("controller", "status", *axes, *metrics), "condition_bars")
    if not metrics:
        raise FigureInputError("condition_bars: no metric to draw")
    keys = ["controller", *axes]
    data = df.assign(**{a: df[a].map(lambda v: tuple(v) if isinstance(v, list) else v) for a in axes})
    names = _ordered(data["controller"], controllers)
    groups = {k: g for k, g in data.groupby(keys, sort=False, dropna=False)}
    rows = sorted(groups, key=lambda k: names.index(k[0]))  # stable: first appearance within a controller
    labels = [k[0] if not axes else f"{k[0]}: {_point_text(axes, k[1:])}" for k in rows]
    y = np.arange(len(rows))
    ncol = 1 if len(metrics) < 3 else 2
    nrow = -(-len(metrics) // ncol)
    width = 3.4 + 0.06 * max(map(len, labels)) if ncol == 1 else 5.2 + 0.06 * max(map(len, labels))
    with plt.rc_context(STYLE):
        fig, grid = plt.subplots(
            nrow, ncol, figsize=(width, nrow * (0.75 + 0.2 * len(rows)) + 0.5), squeeze=False, sharey=True
        )
        for ax in grid.ravel()[len(metrics) :]:
            ax.set_visible(False)
        for ax, m in zip(grid.ravel(), metrics):
            mean, sd, notes, every = [], [], [], []
            for k in rows:
                g = groups[k]
                v = g.loc[g["status"] == "ok", m].astype(float)
                v = v[np.isfinite(v)]
                mean.append(v.mean() if len(v) else np.nan)
                sd.append(v.std(ddof=1) if len(v) > 1 else 0.0)
                every.append(v.to_numpy())
                bad = g["status"][g["status"] != "ok"]
                notes.append(", ".join(f"{s} {n}/{len(g)}" for s, n in bad.value_counts().items()))
            mean, sd = np.array(mean, float), np.array(sd, float)
            lines = list((hlines or {}).get(m, ()))
            use_log = wants_log([*np.concatenate(every or [np.array([])]), *(v for v, _ in lines)], log)
            colors = [color_of(k[0], names) for k in rows]
            ax.barh(y, np.nan_to_num(mean), 0.7, color=colors, alpha=0.85, zorder=2)
            lo = np.maximum(mean - sd, mean * 1e-3) if use_log else mean - sd  # a log axis stops at 0
            ax.errorbar(
                mean, y, xerr=np.vstack([mean - lo, sd]), fmt="none", ecolor="0.15", capsize=2, lw=0.8, zorder=3
            )
            for yi, v in zip(y, every):
                if len(v):
                    jitter = np.linspace(-0.18, 0.18, len(v)) if len(v) > 1 else np.zeros(1)
                    ax.plot(v, yi + jitter, ".", color="0.1", ms=2.5, alpha=0.7, zorder=4)
            for yi, note, mu in zip(y, notes, mean):
                if note or not np.isfinite(mu):
                    ax.text(
                        0.98,
                        yi,
                        note or "no ok episode",
                        transform=ax.get_yaxis_transform(),
                        ha="right",
                        va="center",
                        fontsize=6,
                        color="#D55E00",
                        zorder=5,
                    )
            for value, text in lines:
                ax.axvline(value, color="#CC0000", ls="--", lw=0.8, label=text, zorder=4)
            if lines:
                ax.legend(loc="lower right", fontsize=6)
            if use_log:
                ax.set_xscale("log")
            ax.set_xlabel(label_of(m) + (", log" if use_log else ""))
            ax.set_yticks(y, labels)
            ax.set_ylim(len(rows) - 0.5, -0.5)
            ax.grid(axis="y", visible=False)
        n_ok = [int((groups[k]["status"] == "ok").sum()) for k in rows]
        seeds = f"{min(n_ok)}" if min(n_ok) == max(n_ok) else f"{min(n_ok)}–{max(n_ok)}"
        head = f"{title}: " if title else ""
        fig.suptitle(f"{head}bar = mean over {seeds} ok seed(s), whiskers ± std, dots = seeds", fontsize=8)
        return _save(fig, path)


def sensitivity_indices(
    ind: pd.DataFrame,
    path: str | Path,
    method: str,
    parameters: Sequence[str],
    n: int | None = None,
    bootstrap: int | None = None,
    conf_level: float = 0.95,
    failed: str = "failed",
) -> Path:
    """``indices.png`` of ``mcengine sensitivity``: one panel per (controller, output), stacked
    in one column (readable at column width), one horizontal bar per parameter (in words) at
    the full base size with its bootstrap CI whisker. Sobol: S1 and ST on one shared [0, 1]
    axis; Morris: μ* on each output's own scale. A constant ``failed`` indicator (nothing or
    everything failed) gets no panel; the title says so."""
    _require(ind, ("controller", "output", "parameter", "n_base"), "sensitivity_indices")
    full = ind[ind["n_base"] == ind["n_base"].max()]
    series = [("S1", "S1 (first order)"), ("ST", "ST (total)")] if method == "sobol" else [("mu_star", "μ*")]
    _require(full, [c for col, _ in series for c in (col, f"{col}_conf")], "sensitivity_indices")
    cols = [col for col, _ in series]
    outputs = list(dict.fromkeys(full["output"]))
    no_failures = failed in outputs and full.loc[full["output"] == failed, cols].isna().all().all()
    if no_failures and len(outputs) > 1:
        outputs.remove(failed)
    controllers = list(dict.fromkeys(full["controller"]))
    panels = [(c, o) for c in controllers for o in outputs]
    params = list(parameters)
    names = [param_label(p) for p in params]
    y = np.arange(len(params))
    height = 0.8 / len(series)
    palette = ("#0072B2", "#E69F00")
    sobol = method == "sobol"
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            len(panels),
            1,
            figsize=(3.6 + 0.05 * max(map(len, names), default=0), len(panels) * (0.55 + 0.2 * len(params)) + 0.6),
            squeeze=False,
            sharex=sobol,
        )
        for ax, (controller, output) in zip(axes[:, 0], panels):
            g = full[(full["output"] == output) & (full["controller"] == controller)].set_index("parameter")
            g = g.reindex(params)
            rate = float(g["fail_rate"].dropna().iloc[0]) if "fail_rate" in g and g["fail_rate"].notna().any() else 0.0
            what = (
                "failure indicator" if output == failed else f"{metric_title(output)} ({_metric_unit(output) or '–'})"
            )
            prefix = f"{controller}: " if len(controllers) > 1 else ""
            ax.set_title(prefix + what + (f"; {rate:.0%} failed" if rate > 0 else ""), loc="left")
            ax.set_yticks(y, names)
            ax.set_ylim(len(params) - 0.5, -0.5)
            ax.grid(axis="y", visible=False)
            if g[cols].isna().all().all():
                ax.text(
                    0.5,
                    0.5,
                    "constant response: indices undefined",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    color="0.3",
                )
                continue
            for k, (col, label) in enumerate(series):
                ax.barh(
                    y - 0.4 + height * (k + 0.5),
                    g[col].to_numpy(float),
                    height * 0.95,
                    xerr=g[f"{col}_conf"].to_numpy(float),
                    capsize=1.5,
                    color=palette[k],
                    label=label,
                    error_kw={"elinewidth": 0.7},
                    zorder=2,
                )
            ax.axvline(0, color="0.3", lw=0.6)
            if not sobol:
                ax.set_xlim(left=0)
                unit = "failure probability" if output == failed else (_metric_unit(output) or "output units")
                ax.set_xlabel(f"μ* ({unit} per parameter range)")
        if sobol:
            axes[0, 0].set_xlim(0.0, 1.0)
            axes[-1, 0].set_xlabel("Sobol index (fraction of output variance)")
            for ax in axes[:-1, 0]:
                ax.tick_params(labelbottom=False)
        handles, labels = axes[0, 0].get_legend_handles_labels()
        if len(series) > 1 and handles:
            axes[0, 0].legend(handles, labels, loc="lower right", fontsize=6, frameon=True, framealpha=0.85)
        bits = [f"{method} indices" + (f", n = {n}" if n is not None else "")]
        ci = f"whiskers: {int(conf_level * 100)} % bootstrap CI"
        bits.append(ci + (f" ({bootstrap} resamples)" if bootstrap else ""))
        if no_failures:
            bits.append("no episode failed")
        fig.suptitle("; ".join(bits), fontsize=7)
        return _save(fig, path)


TRACE_FIGURES = {"table1": traces_1dof, "table3": traces_3dof, "freqdrift": traces_drift}
"""The trace figure of a study's ``mcengine run`` traces (study -> figure function)."""
