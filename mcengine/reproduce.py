"""``mcengine reproduce``: every study config -> Parquet datasets -> one markdown report
with our numbers beside the paper's (SPEC §6).

Each study is an ordinary sweep (resumable; ``results/<study>/``), so rerunning
``reproduce`` only computes what is missing. The report is written to
``<out>/REPORT.md``; cells read ``ours (paper)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

STUDIES = ("table1", "ablation", "robustness", "table3", "slip", "noise", "montecarlo3")

# Paper numbers by study: {row label: {metric: value}}; rows are matched to ours by
# the row key function of each study below.
PAPER: dict[str, dict] = {
    "table1": {
        "lab_pd": dict(rms_e_free_um=286.1, rms_e_contact_um=275.5, peak_edot_free_mm_s=2.16,
                       peak_edot_contact_mm_s=1.95, peak_force_contact_mN=3.26, force_ripple_contact_mN=3.26),
        "impedance": dict(rms_e_free_um=18.3, rms_e_contact_um=176.8, peak_edot_free_mm_s=1.06,
                          peak_edot_contact_mm_s=0.29, peak_force_contact_mN=2.00, force_ripple_contact_mN=1.15),
        "preview_mpc": dict(rms_e_free_um=12.0, rms_e_contact_um=1.9, peak_edot_free_mm_s=0.66,
                            peak_edot_contact_mm_s=0.22, peak_force_contact_mN=3.43, force_ripple_contact_mN=1.32),
    },
    "ablation": {
        "neither": dict(rms_e_free_um=21.1, rms_e_contact_um=147.4, peak_edot_contact_mm_s=1.71, peak_force_contact_mN=3.26),
        "preview_only": dict(rms_e_free_um=11.4, rms_e_contact_um=88.9, peak_edot_contact_mm_s=0.08, peak_force_contact_mN=2.14),
        "offset_free_only": dict(rms_e_free_um=21.1, rms_e_contact_um=30.3, peak_edot_contact_mm_s=1.39, peak_force_contact_mN=3.74),
        "full": dict(rms_e_free_um=11.4, rms_e_contact_um=2.0, peak_edot_contact_mm_s=0.24, peak_force_contact_mN=3.48),
    },
    "robustness": {
        "nominal": dict(rms_e_free_um=12.0, rms_e_contact_um=1.9, peak_edot_contact_mm_s=0.22, peak_force_contact_mN=3.43),
        "mass +50%": dict(rms_e_free_um=12.0, rms_e_contact_um=2.0, peak_edot_contact_mm_s=0.18, peak_force_contact_mN=4.84),
        "mass -40%": dict(rms_e_free_um=12.0, rms_e_contact_um=1.8, peak_edot_contact_mm_s=0.28, peak_force_contact_mN=2.27),
        "mass -50%": dict(status="qp_infeasible", t_fail_s=0.14),
        "detune +8%": dict(rms_e_free_um=12.6, rms_e_contact_um=11.8, peak_edot_contact_mm_s=0.43, peak_force_contact_mN=3.66),
        "latency 20 ms": dict(rms_e_free_um=14.9, rms_e_contact_um=8.2, peak_edot_contact_mm_s=0.29, peak_force_contact_mN=3.54),
        "stiffness +50%": dict(rms_e_free_um=12.0, rms_e_contact_um=1.9, peak_edot_contact_mm_s=0.21, peak_force_contact_mN=5.56),
        "broadband+ectopic": dict(rms_e_free_um=36.9, rms_e_contact_um=37.4, peak_edot_contact_mm_s=7.49, peak_force_contact_mN=7.93),
        "all combined": dict(rms_e_free_um=44.1, rms_e_contact_um=42.8, peak_edot_contact_mm_s=6.62, peak_force_contact_mN=10.45),
    },
    "table3": {
        "lab_pd_3axis": dict(rms_lat_contact_um=134.5, rms_ax_contact_um=248.7, peak_shear_free_mm_s=1.38,
                             peak_shear_contact_mm_s=1.35, peak_force_contact_mN=1.77, peak_friction_contact_mN=0.17),
        "axial_only": dict(rms_lat_contact_um=134.6, rms_ax_contact_um=2.0, peak_shear_free_mm_s=1.33,
                           peak_shear_contact_mm_s=1.34, peak_force_contact_mN=1.18, peak_friction_contact_mN=0.13),
        "coupled_hard": dict(rms_lat_contact_um=2.1, rms_ax_contact_um=1.9, peak_shear_free_mm_s=0.63,
                             peak_shear_contact_mm_s=0.50, peak_force_contact_mN=1.45, peak_friction_contact_mN=0.49),
        "coupled_soft": dict(rms_lat_contact_um=2.1, rms_ax_contact_um=1.9, peak_shear_free_mm_s=0.62,
                             peak_shear_contact_mm_s=0.50, peak_force_contact_mN=1.43, peak_friction_contact_mN=0.40),
    },
    "slip": {
        f"{c} ({x:g}, {y:g})": dict(peak_shear_contact_mm_s=v)
        for c, vals in (("axial_only", (0.44, 0.90, 1.34, 2.01, 2.68)), ("coupled_hard", (0.50, 0.50, 0.50, 0.50, 0.51)))
        for (x, y), v in zip(((50, 33), (100, 67), (150, 100), (225, 150), (300, 200)), vals)
    },
    "noise": {  # mean shear, worst shear, seeds with a violation (of 10)
        f"{c} {s:g} um": dict(peak_shear_contact_mm_s=m, worst_shear_contact_mm_s=w, seeds_violating=v)
        for c, rows in (
            ("no_row", ((5, .455, .492, 0), (7.5, .681, .739, 0), (10, .988, 1.175, 10), (12.5, 1.308, 1.607, 10), (15, 1.525, 1.969, 10))),
            ("coupled_hard", ((5, .484, .508, 0), (7.5, .583, .597, 0), (10, 12.756, 121.648, 1), (12.5, .751, .843, 1), (15, .853, .952, 9))),
            ("coupled_soft", ((5, .480, .508, 0), (7.5, .579, .597, 0), (10, .653, .712, 0), (12.5, .739, .794, 0), (15, .820, .941, 7))),
        ) for s, m, w, v in rows
    },
    "montecarlo3": {
        "coupled_hard": dict(rms_lat_contact_um=2.02, peak_shear_contact_mm_s=0.48, peak_force_contact_mN=1.50),
    },
}

ROBUSTNESS_CASES = ("nominal", "mass +50%", "mass -40%", "mass -50%", "detune +8%", "latency 20 ms",
                    "stiffness +50%", "broadband+ectopic", "all combined")


def _row_labels(study: str, df: pd.DataFrame) -> pd.Series:
    if study == "robustness":  # the zip axis, in file order
        key = list(zip(df["plant.mass_ratio"], df["surface.detune"], df["sensor.latency_ms"],
                       df["plant.k_env_ratio"], df["surface.broadband_um"]))
        order = list(dict.fromkeys(key))
        return pd.Series([ROBUSTNESS_CASES[order.index(k)] for k in key], index=df.index)
    if study == "slip":
        return df["controller"] + " (" + df["surface.slip_x_um"].map("{:g}".format) + ", " \
            + df["surface.slip_y_um"].map("{:g}".format) + ")"
    if study == "noise":
        return df["controller"] + " " + df["sensor.noise_um"].map("{:g}".format) + " um"
    return df["controller"]


def _fmt(x) -> str:
    if isinstance(x, str):
        return x
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return f"{x:.3g}" if abs(x) < 100 else f"{x:.1f}"


def study_table(study: str, df: pd.DataFrame) -> str:
    """Markdown table: one row per label, cells 'ours (paper)'; ours = mean ± std over seeds."""
    paper = PAPER.get(study, {})
    df = df.copy()
    df["label"] = _row_labels(study, df)
    if study == "noise":
        df["worst_shear_contact_mm_s"] = df["peak_shear_contact_mm_s"]
        df["seeds_violating"] = (df["shear_violation_contact_ms"] > 0).astype(float)
    metrics = list(dict.fromkeys(m for row in paper.values() for m in row if m not in ("status", "t_fail_s")))
    lines = ["| row | n | status | " + " | ".join(metrics) + " |", "|" + "---|" * (len(metrics) + 3)]
    for label, g in df.groupby("label", sort=False):
        p = paper.get(label, {})
        ok = g[g["status"] == "ok"]
        statuses = ", ".join(f"{s} {n}" for s, n in g["status"].value_counts().items())
        if "t_fail_s" in p or (g["status"] != "ok").any():
            statuses += f" at {_fmt(g['t_fail_s'].dropna().mean())} s" if g["t_fail_s"].notna().any() else ""
            if "status" in p:
                statuses += f" ({p['status']} at {p['t_fail_s']} s)"
        cells = []
        for m in metrics:
            if m == "seeds_violating":
                ours = f"{int(ok[m].sum())}/{len(g)}" if len(ok) else "n/a"
            elif m == "worst_shear_contact_mm_s":
                ours = _fmt(ok[m].max()) if len(ok) else "n/a"
            elif len(ok) > 1:
                ours = f"{_fmt(ok[m].mean())} ± {_fmt(ok[m].std())}"
            else:
                ours = _fmt(ok[m].mean()) if len(ok) else "n/a"
            ref = p.get(m)
            if ref is not None:
                ref = f"{int(ref)}/10" if m == "seeds_violating" else _fmt(ref)
            cells.append(f"{ours} ({ref})" if ref is not None else ours)
        lines.append(f"| {label} | {len(g)} | {statuses} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(results: Path, studies=STUDIES) -> str:
    parts = ["# mcengine reproduction report", "",
             "Cells: ours (paper). Ours = mean ± std over seeds of status=ok episodes. "
             "Generated by `mcengine reproduce`."]
    for study in studies:
        d = results / study
        if not d.is_dir():
            continue
        df = pd.read_parquet(d)
        backend = ", ".join(sorted(df["backend"].unique()))
        parts += ["", f"## {study} (backend {backend}, {len(df)} episodes)", "", study_table(study, df)]
    return "\n".join(parts) + "\n"


def main(only: list[str] | None = None, out_dir: Path | None = None) -> int:
    from mcengine.config.load import load_config
    from mcengine.sweep import run_sweep

    out = Path(out_dir) if out_dir else Path("results")
    studies = [s for s in STUDIES if not only or s in only]
    unknown = sorted(set(only or []) - set(STUDIES))
    if unknown:
        raise SystemExit(f"unknown studies {unknown}; choose from {', '.join(STUDIES)}")
    for study in studies:
        cfg = load_config(Path("configs") / f"{study}.yaml")
        run_sweep(cfg, out / study, quiet=False)
    text = report(out, studies)
    (out / "REPORT.md").write_text(text)
    print(text)
    print(json.dumps({"report": str(out / "REPORT.md")}))
    return 0
