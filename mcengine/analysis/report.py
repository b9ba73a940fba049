"""Grouped tables of a results dataset: ``mcengine report RESULTS_DIR`` and the sweep summary.

One row per controller x grid point: ``n`` episodes, how many ended ``ok`` and how
many with each other status, then for each metric the mean and the sample standard
deviation over seeds. Metric statistics are taken over the ``ok`` episodes only (a
diverged or infeasible episode is counted, not averaged); a group with no ``ok``
episode shows ``n/a``.

The number and ``mean ± std`` formatting here (:func:`fmt_num`, :func:`fmt_mean_std`,
:func:`markdown_table`) is the one formatter: the paper-vs-ours tables of
``mcengine reproduce`` (:mod:`mcengine.analysis.paper`) use it too.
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


def summarize(df: pd.DataFrame, axes: Sequence[str], metrics: Sequence[str]) -> pd.DataFrame:
    """controller, axes..., n, ok, <other statuses>..., <metric>_mean, <metric>_std."""
    keys = ["controller", *axes]
    data = df.sort_values("episode_id", kind="stable").assign(**{a: df[a].map(_hashable) for a in axes})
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


def fmt_mean_std(mean: Any, std: Any) -> str:
    """``mean ± std``, or just the mean where the std is undefined (fewer than 2 values)."""
    if std is None or (isinstance(std, (float, np.floating)) and math.isnan(std)):
        return fmt_num(mean)
    return f"{fmt_num(mean)} ± {fmt_num(std)}"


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


def report_text(results_dir: str | Path, fmt: str = "table", metrics: Sequence[str] | None = None) -> str:
    """The report text for a results directory (the CLI prints it)."""
    df, meta = read_results(results_dir)
    axes = axes_of(df, meta)
    available = metric_columns(df, axes)
    if metrics:
        unknown = [m for m in metrics if m not in available]
        if unknown:
            raise UnknownMetricError(f"unknown metric(s) {', '.join(unknown)}; available: {', '.join(available)}")
        available = list(metrics)
    text = render(summarize(df, axes, available), available, fmt)
    return text if fmt == "csv" else f"{header(df, std=True)}\n\n{text}\n"
