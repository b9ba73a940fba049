"""The paper's numbers and the ours-vs-paper study tables of ``mcengine reproduce`` (SPEC §6).

:data:`PAPER` holds the paper's numbers by study; :func:`study_table` lays one study's
results beside them as a markdown table whose cells read ``ours (paper)``. Ours are
grouped and formatted by :mod:`mcengine.analysis.report` (the one formatter: the same
``summarize``, ``fmt_num`` and ``fmt_mean_std`` as ``mcengine report``): mean ± std over
the seeds of status-ok episodes, non-ok episodes counted in the status cell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pandas as pd

from mcengine.analysis.report import MAIN_METRICS, fmt_mean_std, fmt_num, markdown_table, summarize

__all__ = [
    "STUDIES",
    "PAPER",
    "ROBUSTNESS_CASES",
    "ORDERINGS",
    "row_labels",
    "study_table",
    "freqdrift_orderings",
    "force_orderings",
    "realism_orderings",
]

STUDIES = (
    "table1",
    "ablation",
    "robustness",
    "table3",
    "slip",
    "noise",
    "montecarlo3",
    "freqdrift",
    "freqdrift_ekf",
    "force",
    "realism",
)

# Paper numbers by study: {row label: {metric: value}}; rows are matched to ours by
# the row key function of each study below.
PAPER: dict[str, dict] = {
    "table1": {
        "lab_pd": dict(
            rms_e_free_um=286.1,
            rms_e_contact_um=275.5,
            peak_edot_free_mm_s=2.16,
            peak_edot_contact_mm_s=1.95,
            peak_force_contact_mN=3.26,
            force_ripple_contact_mN=3.26,
        ),
        "impedance": dict(
            rms_e_free_um=18.3,
            rms_e_contact_um=176.8,
            peak_edot_free_mm_s=1.06,
            peak_edot_contact_mm_s=0.29,
            peak_force_contact_mN=2.00,
            force_ripple_contact_mN=1.15,
        ),
        "preview_mpc": dict(
            rms_e_free_um=12.0,
            rms_e_contact_um=1.9,
            peak_edot_free_mm_s=0.66,
            peak_edot_contact_mm_s=0.22,
            peak_force_contact_mN=3.43,
            force_ripple_contact_mN=1.32,
        ),
    },
    "ablation": {
        "neither": dict(
            rms_e_free_um=21.1, rms_e_contact_um=147.4, peak_edot_contact_mm_s=1.71, peak_force_contact_mN=3.26
        ),
        "preview_only": dict(
            rms_e_free_um=11.4, rms_e_contact_um=88.9, peak_edot_contact_mm_s=0.08, peak_force_contact_mN=2.14
        ),
        "offset_free_only": dict(
            rms_e_free_um=21.1, rms_e_contact_um=30.3, peak_edot_contact_mm_s=1.39, peak_force_contact_mN=3.74
        ),
        "full": dict(rms_e_free_um=11.4, rms_e_contact_um=2.0, peak_edot_contact_mm_s=0.24, peak_force_contact_mN=3.48),
    },
    "robustness": {
        "nominal": dict(
            rms_e_free_um=12.0, rms_e_contact_um=1.9, peak_edot_contact_mm_s=0.22, peak_force_contact_mN=3.43
        ),
        "mass +50%": dict(
            rms_e_free_um=12.0, rms_e_contact_um=2.0, peak_edot_contact_mm_s=0.18, peak_force_contact_mN=4.84
        ),
        "mass -40%": dict(
            rms_e_free_um=12.0, rms_e_contact_um=1.8, peak_edot_contact_mm_s=0.28, peak_force_contact_mN=2.27
        ),
        "mass -50%": dict(status="qp_infeasible", t_fail_s=0.14),
        "detune +8%": dict(
            rms_e_free_um=12.6, rms_e_contact_um=11.8, peak_edot_contact_mm_s=0.43, peak_force_contact_mN=3.66
        ),
        "latency 20 ms": dict(
            rms_e_free_um=14.9, rms_e_contact_um=8.2, peak_edot_contact_mm_s=0.29, peak_force_contact_mN=3.54
        ),
        "stiffness +50%": dict(
            rms_e_free_um=12.0, rms_e_contact_um=1.9, peak_edot_contact_mm_s=0.21, peak_force_contact_mN=5.56
        ),
        "broadband+ectopic": dict(
            rms_e_free_um=36.9, rms_e_contact_um=37.4, peak_edot_contact_mm_s=7.49, peak_force_contact_mN=7.93
        ),
        "all combined": dict(
            rms_e_free_um=44.1, rms_e_contact_um=42.8, peak_edot_contact_mm_s=6.62, peak_force_contact_mN=10.45
        ),
    },
    "table3": {
        "lab_pd_3axis": dict(
            rms_lat_contact_um=134.5,
            rms_ax_contact_um=248.7,
            peak_shear_free_mm_s=1.38,
            peak_shear_contact_mm_s=1.35,
            peak_force_contact_mN=1.77,
            peak_friction_contact_mN=0.17,
        ),
        "axial_only": dict(
            rms_lat_contact_um=134.6,
            rms_ax_contact_um=2.0,
            peak_shear_free_mm_s=1.33,
            peak_shear_contact_mm_s=1.34,
            peak_force_contact_mN=1.18,
            peak_friction_contact_mN=0.13,
        ),
        "coupled_hard": dict(
            rms_lat_contact_um=2.1,
            rms_ax_contact_um=1.9,
            peak_shear_free_mm_s=0.63,
            peak_shear_contact_mm_s=0.50,
            peak_force_contact_mN=1.45,
            peak_friction_contact_mN=0.49,
        ),
        "coupled_soft": dict(
            rms_lat_contact_um=2.1,
            rms_ax_contact_um=1.9,
            peak_shear_free_mm_s=0.62,
            peak_shear_contact_mm_s=0.50,
            peak_force_contact_mN=1.43,
            peak_friction_contact_mN=0.40,
        ),
    },
    "slip": {
        f"{c} ({x:g}, {y:g})": dict(peak_shear_contact_mm_s=v)
        for c, vals in (
            ("axial_only", (0.44, 0.90, 1.34, 2.01, 2.68)),
            ("coupled_hard", (0.50, 0.50, 0.50, 0.50, 0.51)),
        )
        for (x, y), v in zip(((50, 33), (100, 67), (150, 100), (225, 150), (300, 200)), vals)
    },
    "noise": {  # mean shear, worst shear, seeds with a violation (of 10)
        f"{c} {s:g} um": dict(peak_shear_contact_mm_s=m, worst_shear_contact_mm_s=w, seeds_violating=v)
        for c, rows in (
            (
                "no_row",
                (
                    (5, 0.455, 0.492, 0),
                    (7.5, 0.681, 0.739, 0),
                    (10, 0.988, 1.175, 10),
                    (12.5, 1.308, 1.607, 10),
                    (15, 1.525, 1.969, 10),
                ),
            ),
            (
                "coupled_hard",
                (
                    (5, 0.484, 0.508, 0),
                    (7.5, 0.583, 0.597, 0),
                    (10, 12.756, 121.648, 1),
                    (12.5, 0.751, 0.843, 1),
                    (15, 0.853, 0.952, 9),
                ),
            ),
            (
                "coupled_soft",
                (
                    (5, 0.480, 0.508, 0),
                    (7.5, 0.579, 0.597, 0),
                    (10, 0.653, 0.712, 0),
                    (12.5, 0.739, 0.794, 0),
                    (15, 0.820, 0.941, 7),
                ),
            ),
        )
        for s, m, w, v in rows
    },
    "montecarlo3": {
        "coupled_hard": dict(rms_lat_contact_um=2.02, peak_shear_contact_mm_s=0.48, peak_force_contact_mN=1.50),
    },
    "freqdrift": {  # Table IV: pre RMS, drift RMS, drift peak, drift peak relative velocity
        f"{c} {rate}": dict(rms_e_pre_um=a, rms_e_drift_um=b, peak_e_drift_um=pk, peak_edot_drift_mm_s=v)
        for rate, rows in (
            (
                "25 Hz",
                (
                    ("impedance", 46.0, 69.8, 157.3, 3.44),
                    ("preview_fixed", 24.0, 70.8, 154.2, 6.53),
                    ("preview_adaptive", 37.6, 24.8, 72.2, 3.42),
                ),
            ),
            (
                "1 kHz",
                (
                    ("impedance", 23.1, 37.1, 76.0, 1.31),
                    ("preview_fixed", 11.8, 37.1, 66.5, 1.48),
                    ("preview_adaptive", 19.2, 12.7, 37.1, 1.07),
                ),
            ),
        )
        for c, a, b, pk, v in rows
    },
    # Table force: fallback as a fraction of the episode's ticks; the paper gives the soft
    # row's slack only as a range (0-9.6 um), so max_slack_f_contact_um has no paper cells.
    "force": {
        **{
            f"force_hard {f:g}": dict(rms_e_contact_um=r, peak_force_contact_mN=pk, fallback_rate=fb)
            for f, r, pk, fb in (
                (math.inf, 1.9, 3.44, 0.0),
                (3.0, 24.7, 2.55, 0.68),
                (2.5, 35.0, 2.46, 0.70),
                (2.0, 122.3, 1.77, 0.70),
                (1.5, 145.6, 1.62, 0.70),
            )
        },
        **{
            f"force_soft {f:g}": dict(rms_e_contact_um=r, peak_force_contact_mN=pk, fallback_rate=0.0)
            for f, r, pk in (
                (math.inf, 1.9, 3.35),
                (5.0, 1.9, 3.35),
                (4.5, 20.9, 4.27),
                (4.0, 51.4, 4.55),
                (3.0, 113.4, 4.60),
                (2.0, 175.7, 4.29),
                (1.5, 206.9, 4.15),
            )
        },
    },
    "realism": {
        c: dict(rms_e_contact_um=r, peak_force_contact_mN=pk, force_gap_mN=g)
        for c, r, pk, g in (
            ("baseline", 175.7, 4.29, 2.29),
            ("needle geometry", 175.7, 4.31, 2.31),
            ("phantom compliance", 175.7, 4.26, 2.26),
            ("force sensor", 330.7, 3.78, 1.78),
            ("all three", 257.3, 3.99, 1.99),
        )
    },
}
DRIFT_METRICS = ("rms_e_pre_um", "rms_e_drift_um", "peak_e_drift_um", "peak_edot_drift_mm_s")

REALISM_CASES = ("baseline", "needle geometry", "phantom compliance", "force sensor", "all three")
REALISM_F_MAX_MN = 2.0  # configs/realism.yaml: the soft row's cap (the measured-vs-cap gap's reference)

ROBUSTNESS_CASES = (
    "nominal",
    "mass +50%",
    "mass -40%",
    "mass -50%",
    "detune +8%",
    "latency 20 ms",
    "stiffness +50%",
    "broadband+ectopic",
    "all combined",
)


# Metrics of the noise table that are not means: the worst seed and the violation count.
WORST, VIOLATING = "worst_shear_contact_mm_s", "seeds_violating"


def row_labels(study: str, df: pd.DataFrame) -> pd.Series:
    """The paper's row label of every episode (the key :data:`PAPER` rows are matched by)."""
    if study == "robustness":  # the zip axis, in file order
        key = list(
            zip(
                df["plant.mass_ratio"],
                df["surface.detune"],
                df["sensor.latency_ms"],
                df["plant.k_env_ratio"],
                df["surface.broadband_um"],
            )
        )
        order = list(dict.fromkeys(key))
        if len(order) > len(ROBUSTNESS_CASES):
            raise ValueError(f"robustness: {len(order)} cases in the results, the paper lists {len(ROBUSTNESS_CASES)}")
        return pd.Series([ROBUSTNESS_CASES[order.index(k)] for k in key], index=df.index)
    if study == "slip":
        return (
            df["controller"]
            + " ("
            + df["surface.slip_x_um"].map("{:g}".format)
            + ", "
            + df["surface.slip_y_um"].map("{:g}".format)
            + ")"
        )
    if study == "noise":
        return df["controller"] + " " + df["sensor.noise_um"].map("{:g}".format) + " um"
    if study in ("freqdrift", "freqdrift_ekf"):
        rate = df["sensor.rate_hz"].map(lambda r: f"{r / 1000:g} kHz" if r >= 1000 else f"{r:g} Hz")
        return df["controller"] + " " + rate
    if study == "force":
        return df["controller"] + " " + df["controller.f_max_mN"].map("{:g}".format)
    if study == "realism":  # the zip axis, in file order
        key = list(zip(df["plant.tip"], df["plant.phantom"], df["controller.force_sensor"]))
        order = list(dict.fromkeys(key))
        if len(order) > len(REALISM_CASES):
            raise ValueError(f"realism: {len(order)} cases in the results, the paper lists {len(REALISM_CASES)}")
        return pd.Series([REALISM_CASES[order.index(k)] for k in key], index=df.index)
    return df["controller"].astype(str)


# Columns a study's table shows beside the paper's (ours only: the paper has no per-row value).
EXTRA_METRICS: dict[str, tuple[str, ...]] = {
    "force": ("max_slack_f_contact_um", "mean_slack_f_contact_um", "fallback_rate_contact"),
}


def table_metrics(study: str, df: pd.DataFrame) -> list[str]:
    """The study's columns: the paper's metrics, else the main metrics the results have."""
    if study == "freqdrift_ekf":  # no paper numbers; Table IV's columns
        return list(DRIFT_METRICS)
    paper = PAPER.get(study, {})
    named = list(dict.fromkeys(m for row in paper.values() for m in row if m not in ("status", "t_fail_s")))
    named += [m for m in EXTRA_METRICS.get(study, ()) if m in df.columns]
    return named or [m for m in MAIN_METRICS if m in df.columns]


def _status_cell(rec: pd.Series, statuses: Sequence[str], t_fail: float, ref: dict) -> str:
    parts = [f"{s} {int(rec[s])}" for s in statuses if rec.get(s, 0)]
    cell = ", ".join(parts)
    if t_fail == t_fail:  # not NaN: some episode failed
        cell += f" at {fmt_num(float(t_fail))} s"
    if "status" in ref:
        cell += f" ({ref['status']} at {ref['t_fail_s']} s)"
    return cell


def study_table(study: str, df: pd.DataFrame) -> str:
    """Markdown table: one row per paper label, cells ``ours (paper)``; ours = mean ± std over
    the seeds of ok episodes (the worst seed and ``k/n`` violating seeds for the noise table)."""
    paper = PAPER.get(study, {})
    metrics = table_metrics(study, df)
    if study == "realism" and "peak_force_contact_mN" in df:  # measured-vs-cap gap, mN
        df = df.assign(force_gap_mN=df["peak_force_contact_mN"] - REALISM_F_MAX_MN)
    if df.empty:
        return markdown_table(pd.DataFrame(columns=["row", "n", "status", *metrics]))
    labelled = df.assign(label=row_labels(study, df))
    means = [m for m in metrics if m not in (WORST, VIOLATING) and m in df.columns]
    summary = summarize(labelled, ["label"], means).groupby("label", sort=False).first()
    ok = labelled[labelled["status"] == "ok"]
    by_label = labelled.groupby("label", sort=False)
    t_fail = by_label["t_fail_s"].mean()
    worst = (
        ok.groupby("label")["peak_shear_contact_mm_s"].max()
        if WORST in metrics and "peak_shear_contact_mm_s" in ok
        else pd.Series(dtype=float)
    )
    violating = (
        ok.assign(v=ok["shear_violation_contact_ms"] > 0).groupby("label")["v"].sum()
        if VIOLATING in metrics and "shear_violation_contact_ms" in ok
        else None
    )
    statuses = ["ok", *(s for s in pd.unique(labelled["status"]) if s != "ok")]
    rows = []
    for label, rec in summary.iterrows():
        ref = paper.get(label, {})
        row = {"row": label, "n": int(rec["n"]), "status": _status_cell(rec, statuses, t_fail[label], ref)}
        for m in metrics:
            if m == VIOLATING:
                ours = (
                    f"{int(violating.get(label, 0))}/{int(rec['n'])}" if violating is not None and rec["ok"] else "n/a"
                )
                want = f"{int(ref[m])}/10" if m in ref else None
            else:
                if m == WORST:
                    ours = fmt_num(float(worst.get(label, float("nan"))))
                elif m in means:
                    ours = fmt_mean_std(rec[f"{m}_mean"], rec[f"{m}_std"])
                else:
                    ours = "n/a"
                want = fmt_num(float(ref[m])) if m in ref else None
            row[m] = f"{ours} ({want})" if want is not None else ours
        rows.append(row)
    return markdown_table(pd.DataFrame(rows, columns=["row", "n", "status", *metrics]))


def _label_means(study: str, df: pd.DataFrame, metrics: Sequence[str]) -> pd.DataFrame:
    """Means of ok episodes by paper row; the rows are labelled on every episode first (a
    zip study's labels go by file order, which a case whose episodes all fail would shift)."""
    labelled = df.assign(_row=row_labels(study, df))
    ok = labelled[labelled["status"] == "ok"]
    if not len(ok):
        return pd.DataFrame(columns=list(metrics))
    return ok.groupby("_row")[list(metrics)].mean()


def _get(mean: pd.DataFrame, row: str, metric: str) -> float:
    return float(mean[metric].get(row, float("nan"))) if metric in mean else float("nan")


def freqdrift_orderings(df: pd.DataFrame) -> list[tuple[str, bool]]:
    """The orderings that carry Table IV's message, on seed means of ok episodes:
    [(statement, holds)]. A missing row makes its statements False. The pre-drift cost
    needs a 5 % margin (paper: 37.6 vs 24.0 um) so that a rounding-level difference does
    not count as a cost."""
    mean = _label_means("freqdrift", df, DRIFT_METRICS)

    def m(c, rate, metric):
        return _get(mean, f"{c} {'1 kHz' if rate == 1000 else f'{rate:g} Hz'}", metric)

    return [
        (
            "25 Hz: fixed-frequency preview's drift peak velocity exceeds feedback's",
            m("preview_fixed", 25, "peak_edot_drift_mm_s") > m("impedance", 25, "peak_edot_drift_mm_s"),
        ),
        (
            "25 Hz: adaptive cuts drift RMS to under half of fixed preview's",
            m("preview_adaptive", 25, "rms_e_drift_um") < 0.5 * m("preview_fixed", 25, "rms_e_drift_um"),
        ),
        (
            "1 kHz: adaptive cuts drift RMS to under half of fixed preview's",
            m("preview_adaptive", 1000, "rms_e_drift_um") < 0.5 * m("preview_fixed", 1000, "rms_e_drift_um"),
        ),
        (
            "25 Hz: adaptive pays a pre-drift cost (pre RMS over 5 % above fixed preview's)",
            m("preview_adaptive", 25, "rms_e_pre_um") > 1.05 * m("preview_fixed", 25, "rms_e_pre_um"),
        ),
    ]


HARD_CAPS = (3.0, 2.5, 2.0, 1.5)  # the paper's finite caps of each form (configs/force.yaml runs all)
SOFT_CAPS = (4.5, 4.0, 3.0, 2.0, 1.5)


def force_orderings(df: pd.DataFrame) -> list[tuple[str, bool]]:
    """The claims of the contact-force trade-off table, on seed means of ok episodes."""
    mean = _label_means("force", df, ("rms_e_contact_um", "peak_force_contact_mN", "fallback_rate"))

    def col(form, metric, caps):
        return [_get(mean, f"{form} {c:g}", metric) for c in caps]

    hard_rms, soft_rms = (
        col("force_hard", "rms_e_contact_um", HARD_CAPS),
        col("force_soft", "rms_e_contact_um", SOFT_CAPS),
    )
    hard_fb = col("force_hard", "fallback_rate", HARD_CAPS)
    soft_fb = col("force_soft", "fallback_rate", (math.inf, 5.0) + SOFT_CAPS)
    rising = lambda xs: all(a < b for a, b in zip(xs, xs[1:]))  # noqa: E731
    return [
        (
            "hard form: falls back on about two thirds of the ticks at every finite cap (0.6-0.75 of the episode)",
            all(0.6 <= f <= 0.75 for f in hard_fb),
        ),
        ("hard form: contact RMS grows as the cap tightens (3.0 -> 1.5 mN)", rising(hard_rms)),
        (
            "hard form: peak force falls as the cap tightens (3.0 -> 1.5 mN)",
            rising(col("force_hard", "peak_force_contact_mN", HARD_CAPS)[::-1]),
        ),
        ("soft form: never falls back", all(f == 0.0 for f in soft_fb)),
        ("soft form: contact RMS grows as the cap tightens (4.5 -> 1.5 mN)", rising(soft_rms)),
        (
            "soft form at 2.0 mN: the cap costs tracking like the hard form's (RMS within a factor 2 of "
            "force_hard 2.0; paper 175.7 vs 122.3 um)",
            0.5
            <= _get(mean, "force_soft 2", "rms_e_contact_um") / _get(mean, "force_hard 2", "rms_e_contact_um")
            <= 2.0,
        ),
        (
            "soft form: the measured peak force stays above the cap at 2.0 mN (paper 4.29 mN)",
            _get(mean, "force_soft 2", "peak_force_contact_mN") > 2.0,
        ),
    ]


def realism_orderings(df: pd.DataFrame) -> list[tuple[str, bool]]:
    """The hardware-realism ablation's message: geometry and compliance change nothing;
    the force-sensor row narrows the measured-vs-cap gap at a large cost in RMS."""
    mean = _label_means("realism", df, ("rms_e_contact_um", "peak_force_contact_mN"))

    def close(case):
        return all(
            abs(_get(mean, case, m) / _get(mean, "baseline", m) - 1.0) <= 0.02
            for m in ("rms_e_contact_um", "peak_force_contact_mN")
        )

    gap = {c: _get(mean, c, "peak_force_contact_mN") - REALISM_F_MAX_MN for c in REALISM_CASES}
    return [
        (
            "needle geometry changes nothing (contact RMS and peak force within 2 % of baseline)",
            close("needle geometry"),
        ),
        ("phantom compliance changes nothing (within 2 % of baseline)", close("phantom compliance")),
        (
            "the force-sensor row narrows the measured-vs-cap gap by over 10 % (paper 22 %)",
            gap["force sensor"] < 0.9 * gap["baseline"],
        ),
        (
            "the force-sensor row costs contact RMS (over 25 % above baseline; paper 330.7 vs 175.7 um)",
            _get(mean, "force sensor", "rms_e_contact_um") > 1.25 * _get(mean, "baseline", "rms_e_contact_um"),
        ),
    ]


ORDERINGS = {"freqdrift": freqdrift_orderings, "force": force_orderings, "realism": realism_orderings}
"""Per study: the paper's qualitative claims checked on our results (``mcengine reproduce``)."""
