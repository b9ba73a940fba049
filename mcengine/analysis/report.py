"""Grouped tables of a results dataset: ``mcengine report RESULTS_DIR`` and the sweep summary.

One row per controller x grid point: ``n`` episodes, how many ended ``ok`` and how
many with each other status, then for each metric the mean and the sample standard
deviation over seeds. Metric statistics are taken over the ``ok`` episodes only (a
diverged or infeasible episode is counted, not averaged); a group with no ``ok``
episode shows ``n/a``.

The default table leaves out metric columns that say nothing: those with no value in
any ``ok`` episode and those with one value everywhere; one line names them (and the
constant values), ``--all`` shows them. Rows come in the config's order: controllers
as listed, then grid points as listed (the stored config, else first appearance).

The number and ``mean ± std`` formatting here (:func:`fmt_num`, :func:`fmt_mean_std`,
:func:`markdown_table`) is the one formatter: the paper-vs-ours tables of
``mcengine reproduce`` (:mod:`mcengine.analysis.paper`) use it too. A std is shown to
2 significant figures and its mean to the same decimal place (2 to 5 significant
figures); a mean alone to 4.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mcengine.metrics import MAIN_METRICS  # the declared list (metrics.Metric.main)
from mcengine.results.store import fixed_columns, read_results

__all__ = [
    "MAIN_METRICS",
    "UnknownMetricError",
    "metric_columns",
    "informative",
    "config_order",
    "summarize",
    "fmt_num",
    "fmt_mean_std",
    "markdown_table",
    "render",
    "report_text",
]

FORMATS = ("table", "markdown", "csv")


class UnknownMetricError(ValueError):
    """``--metrics`` names a column the dataset does not have (CLI exit 2, "--metrics: ...").

    Its own type, so a ValueError from reading a corrupt part is never blamed on ``--metrics``."""


def axes_of(df: pd.DataFrame, meta: dict[str, Any] | None = None) -> list[str]:
    """Grid/zip axis columns: from the stored config, else the dotted column names."""
    cfg = (meta or {}).get("config")
    if cfg:
        return [a for a in [*cfg.get("grid", {}), *cfg.get("zip", {})] if a in df.columns]
    return [c for c in df.columns if "." in c]


def metric_columns(df: pd.DataFrame, axes: Sequence[str]) -> list[str]:
    fixed = set(fixed_columns(axes))
    return [
        c
        for c in df.columns
        if c not in fixed and pd.api.types.is_numeric_dtype(df[c]) and not pd.api.types.is_bool_dtype(df[c])
    ]


def _hashable(v: Any) -> Any:
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    return tuple(v) if isinstance(v, list) else v


def informative(df: pd.DataFrame, metrics: Sequence[str]) -> tuple[list[str], list[str], dict[str, Any]]:
    """(kept, all n/a, constant -> its value): a metric is all n/a when no ``ok`` episode has
    a value, constant when every ``ok`` episode has the same one (a status-only dataset
    keeps everything)."""
    ok = df[df["status"] == "ok"] if "status" in df.columns else df
    kept, empty, constant = [], [], {}
    for m in metrics:
        vals = ok[m].astype(float) if len(ok) else ok[m]
        if not len(ok):
            kept.append(m)
        elif vals.isna().all():
            empty.append(m)
        elif vals.notna().all() and vals.nunique() == 1:
            constant[m] = vals.iloc[0]
        else:
            kept.append(m)
    return kept, empty, constant


def config_order(df: pd.DataFrame, axes: Sequence[str], config: dict[str, Any] | None) -> pd.DataFrame:
    """``df`` stably sorted into the config's order: controllers as listed, then each grid
    (zip) axis's values as listed; names or values the config does not list keep their
    first-appearance order, after the listed ones. No config: unchanged."""
    if not config or df.empty:
        return df
    lists: dict[str, list[Any]] = {"controller": list(config.get("controllers") or [])}
    for section in ("grid", "zip"):
        for a, values in (config.get(section) or {}).items():
            if a in axes and isinstance(values, list):
                lists[a] = [_hashable(v) for v in values]
    keys = []
    for col, listed in lists.items():
        if col not in df.columns or not listed:
            continue
        rank = {v: i for i, v in enumerate(listed)}
        seen = {v: len(rank) + i for i, v in enumerate(pd.unique(df[col].map(_hashable)))}
        keys.append(df[col].map(lambda v, r=rank, s=seen: r.get(_hashable(v), s.get(_hashable(v), len(r)))))
    if not keys:
        return df
    order = pd.DataFrame({f"k{i}": k.to_numpy() for i, k in enumerate(keys)}, index=df.index)
    return df.loc[order.sort_values(list(order.columns), kind="stable").index]


def summarize(
    df: pd.DataFrame, axes: Sequence[str], metrics: Sequence[str], config: dict[str, Any] | None = None
) -> pd.DataFrame:
    """controller, axes..., n, ok, <other statuses>..., <metric>_mean, <metric>_std.

    One row per controller x grid point, in ``config``'s order when given (the stored
    config of the dataset), else in episode order."""
    keys = ["controller", *axes]
    data = df.sort_values("episode_id", kind="stable").assign(**{a: df[a].map(_hashable) for a in axes})
    data = config_order(data, axes, config)
    others = [s for s in pd.unique(data["status"]) if s != "ok"]
    records = []
    for key, grp in data.groupby(keys, sort=False, dropna=False):
        rec: dict[str, Any] = dict(zip(keys, key))
        ok = grp[grp["status"] == "ok"]
        rec["n"], rec["ok"] = len(grp), len(ok)
        for s in others:
            rec[s] = int((grp["status"] == s).sum())
        for m in metrics:
            vals = ok[m].astype(float)
            rec[f"{m}_mean"] = vals.mean() if len(vals) else math.nan
            rec[f"{m}_std"] = vals.std(ddof=1) if len(vals) > 1 else math.nan
        records.append(rec)
    return pd.DataFrame.from_records(records)


def fmt_num(x: Any) -> str:
    """A table cell: 4 significant digits, integers above 1e4, ``n/a`` for NaN/None."""
    if isinstance(x, np.floating):
        x = float(x)
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float):
        return f"{x:.0f}" if abs(x) >= 1e4 else f"{x:.4g}"
    return str(x)


def _fixed(x: float, decimals: int) -> str:
    """``x`` rounded to ``decimals`` places (negative: to tens, hundreds, ...), no exponent."""
    if decimals > 0:
        return f"{x:.{decimals}f}"
    return f"{round(x, decimals):.0f}"


def _is_missing(x: Any) -> bool:
    return x is None or (isinstance(x, (float, np.floating)) and math.isnan(x))


def fmt_mean_std(mean: Any, std: Any) -> str:
    """``mean ± std``: the std to 2 significant figures, the mean to the std's last decimal
    place (kept within 2 to 5 significant figures; values far from 1, and a std below 1e-3,
    with an exponent); just the mean (:func:`fmt_num`) where the std is undefined (fewer
    than 2 values), ``± 0`` where it is zero."""
    if _is_missing(std) or _is_missing(mean):
        return fmt_num(mean)
    mean, std = float(mean), abs(float(std))
    if not (math.isfinite(mean) and math.isfinite(std)):
        return f"{fmt_num(mean)} ± {fmt_num(std)}"
    if std == 0:
        return f"{fmt_num(mean)} ± 0"
    sd_mag = math.floor(math.log10(std))
    mag = math.floor(math.log10(abs(mean))) if mean else sd_mag
    if max(abs(mean), std) >= 1e6 or max(abs(mean), std) < 1e-3:  # far from 1: with exponents
        sig = min(max(mag - sd_mag + 2, 2), 5)
        return f"{mean:.{sig - 1}e} ± {std:.1e}"
    sd_decimals = 1 - sd_mag  # the std's 2 significant figures
    decimals = min(max(sd_decimals, 1 - mag), 4 - mag)  # the mean's 2..5
    sd_text = _fixed(std, sd_decimals) if std >= 1e-3 else f"{std:.1e}"  # no run of zeros
    return f"{_fixed(mean, decimals)} ± {sd_text}"


def _display(summary: pd.DataFrame, metrics: Sequence[str], std: bool) -> pd.DataFrame:
    cols = [c for c in summary.columns if not c.endswith(("_mean", "_std"))]
    out = summary[cols].copy()
    for c in cols:
        out[c] = out[c].map(fmt_num)
    for m in metrics:
        mean, sd = summary[f"{m}_mean"], summary[f"{m}_std"]
        out[m] = [fmt_mean_std(a, b) for a, b in zip(mean, sd)] if std else mean.map(fmt_num)
    return out


def markdown_table(df: pd.DataFrame) -> str:
    """A GitHub markdown table of a frame of display strings."""
    head = "| " + " | ".join(df.columns) + " |"
    rule = "|" + "|".join("---" for _ in df.columns) + "|"
    body = ["| " + " | ".join(str(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule, *body])


def render(summary: pd.DataFrame, metrics: Sequence[str], fmt: str = "table", std: bool = True) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    if fmt == "csv":
        return summary.to_csv(index=False)
    shown = _display(summary, metrics, std)
    return markdown_table(shown) if fmt == "markdown" else shown.to_string(index=False)


def header(df: pd.DataFrame, std: bool) -> str:
    study = ", ".join(map(str, pd.unique(df["study"])))
    backend = ", ".join(map(str, pd.unique(df["backend"])))
    stat = "mean ± std over seeds" if std else "means"
    return f"study {study}: {len(df)} episodes, backend {backend}; {stat} of status=ok episodes"


def dropped_note(empty: Sequence[str], constant: dict[str, Any]) -> str:
    """The one line naming the metric columns the default table leaves out."""
    parts = []
    if empty:
        parts.append("no value in any ok episode: " + ", ".join(empty))
    if constant:
        parts.append("the same in every ok episode: " + ", ".join(f"{m} = {fmt_num(v)}" for m, v in constant.items()))
    return f"not shown (--all shows them): {'; '.join(parts)}"


def report_text(
    results_dir: str | Path, fmt: str = "table", metrics: Sequence[str] | None = None, show_all: bool = False
) -> str:
    """The report text for a results directory (the CLI prints it).

    ``metrics`` None: every metric column, less (unless ``show_all``, or for csv) those
    with no value in any ok episode and those constant over them, named in one line."""
    df, meta = read_results(results_dir)
    axes = axes_of(df, meta)
    available = metric_columns(df, axes)
    note = ""
    if metrics:
        unknown = [m for m in metrics if m not in available]
        if unknown:
            raise UnknownMetricError(f"unknown metric(s) {', '.join(unknown)}; available: {', '.join(available)}")
        available = list(metrics)
    elif not show_all and fmt != "csv":
        kept, empty, constant = informative(df, available)
        if empty or constant:
            note = dropped_note(empty, constant) + "\n"
        available = kept
    text = render(summarize(df, axes, available, meta.get("config")), available, fmt)
    return text if fmt == "csv" else f"{header(df, std=True)}\n\n{text}\n{note}"
