"""``mcengine reproduce``: every study config -> Parquet datasets -> one markdown report
with our numbers beside the paper's (SPEC §6), and the result figures embedded under
the tables they illustrate.

Each study is an ordinary sweep (resumable; ``results/<study>/``), so rerunning
``reproduce`` only computes what is missing. The report is written to
``<out>/REPORT.md`` and its figures beside it (``<out>/*.png``); cells read
``ours (paper)``. The tables and the paper's numbers live in
:mod:`mcengine.analysis.paper`, the figures in :mod:`mcengine.analysis.figures`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import pandas as pd

from mcengine.analysis.paper import ORDERINGS, PAPER, STUDIES, study_table
from mcengine.results.store import read_results

__all__ = ["STUDIES", "PAPER", "STUDY_FIGURES", "study_table", "study_figures", "report", "main"]

Figure = tuple[str, str, Callable[[pd.DataFrame, Path], Path]]


def _noise_envelope(df: pd.DataFrame, path: Path) -> Path:
    from mcengine.analysis import figures

    return figures.noise_envelope(df, path)


def _ablation_bars(df: pd.DataFrame, path: Path) -> Path:
    from mcengine.analysis import figures

    return figures.ablation_bars(df, path, paper=PAPER["ablation"])


def _slip_shear(df: pd.DataFrame, path: Path) -> Path:
    from mcengine.analysis import figures

    return figures.metric_plot(
        df,
        "peak_shear_contact_mm_s",
        path,
        x_axis="surface.slip_x_um",
        axes=["surface.slip_x_um", "surface.slip_y_um"],
        hline=(figures.SHEAR_BUDGET_MM_S, "budget 0.80 mm/s"),
    )


def _cases(study: str, metrics: Sequence[str], hlines: Mapping[str, tuple[float, str]] | None = None):
    """A study's rows as bars beside the paper's (:func:`mcengine.analysis.figures.case_bars`)."""

    def draw(df: pd.DataFrame, path: Path) -> Path:
        from mcengine.analysis import figures
        from mcengine.analysis.paper import row_labels

        return figures.case_bars(df, row_labels(study, df), metrics, path, paper=PAPER.get(study), hlines=hlines)

    return draw


_SHEAR = {"peak_shear_contact_mm_s": (0.80, "budget 0.80 mm/s")}

STUDY_FIGURES: dict[str, list[Figure]] = {
    "table1": [
        (
            "Table I: ours (bars, min–max over seeds) and the paper's (black ticks)",
            "table1_bars.png",
            _cases("table1", ("rms_e_free_um", "rms_e_contact_um", "peak_force_contact_mN")),
        )
    ],
    "robustness": [
        (
            "Robustness cases: RMS per window and peak force; a failed case shows its status",
            "robustness_bars.png",
            _cases("robustness", ("rms_e_free_um", "rms_e_contact_um", "peak_force_contact_mN")),
        )
    ],
    "table3": [
        (
            "Table III: lateral RMS, contact shear (budget dashed) and peak force",
            "table3_bars.png",
            _cases("table3", ("rms_lat_contact_um", "peak_shear_contact_mm_s", "peak_force_contact_mN"), _SHEAR),
        )
    ],
    "montecarlo3": [
        (
            "3-DOF Monte Carlo: mean over seeds, whiskers min–max",
            "montecarlo3_bars.png",
            _cases("montecarlo3", ("rms_lat_contact_um", "peak_shear_contact_mm_s", "peak_force_contact_mN"), _SHEAR),
        )
    ],
    "freqdrift": [
        (
            "Table IV: pre-drift and drifted error, drifted relative-velocity peak",
            "freqdrift_bars.png",
            _cases("freqdrift", ("rms_e_pre_um", "rms_e_drift_um", "peak_edot_drift_mm_s")),
        )
    ],
    "freqdrift_ekf": [
        (
            "Drift with the EKF: mean over seeds, whiskers min–max",
            "freqdrift_ekf_bars.png",
            _cases("freqdrift_ekf", ("rms_e_pre_um", "rms_e_drift_um", "peak_edot_drift_mm_s")),
        )
    ],
    "force": [
        (
            "Contact-force trade-off: RMS, peak force and fallback share per form and cap",
            "force_bars.png",
            _cases("force", ("rms_e_contact_um", "peak_force_contact_mN", "fallback_rate")),
        )
    ],
    "realism": [
        (
            "Hardware-realism ablation (soft row, cap 2.0 mN dashed)",
            "realism_bars.png",
            _cases(
                "realism", ("rms_e_contact_um", "peak_force_contact_mN"), {"peak_force_contact_mN": (2.0, "cap 2.0 mN")}
            ),
        )
    ],
    "ablation": [
        (
            "2×2 ablation: RMS relative placement per window, mean and min–max over seeds, paper values as black ticks",
            "ablation_bars.png",
            _ablation_bars,
        )
    ],
    "slip": [
        (
            "Peak contact shear vs lateral slip amplitude (x; y moves with it), budget 0.80 mm/s",
            "slip_peak_shear.png",
            _slip_shear,
        )
    ],
    "noise": [
        (
            "Sensor-noise envelope: mean peak contact shear, whiskers min–max over seeds, "
            "k/n = seeds violating the 0.80 mm/s budget",
            "noise_envelope.png",
            _noise_envelope,
        )
    ],
}
"""Result figures by study: (title, file name beside REPORT.md, draw(df, path) -> path)."""


def study_figures(study: str, df: pd.DataFrame, out_dir: Path) -> tuple[list[tuple[str, Path]], list[str]]:
    """Draw the study's result figures into ``out_dir``: ([(title, path)], [notes on figures not drawn])."""
    from mcengine.analysis.figures import FigureInputError

    drawn, notes = [], []
    for title, name, draw in STUDY_FIGURES.get(study, []):
        try:
            drawn.append((title, draw(df, out_dir / name)))
        except FigureInputError as e:  # a dataset without a column a figure needs: say so, keep the tables
            notes.append(f"{name} not drawn: {e}")
    return drawn, notes


def _embed(title: str, path: Path, report_dir: Path) -> str:
    """A markdown image whose link is relative to the report's directory (a relative ``path``
    is taken from the working directory, like every path the CLI is given)."""
    ref = Path(os.path.relpath(Path(path).resolve(), report_dir.resolve())).as_posix()
    return f"![{title}]({ref})"


def report(
    results: Path,
    studies: Sequence[str] = STUDIES,
    draw: bool = True,
    extra_figures: Mapping[str, Sequence[tuple[str, str | Path]]] | None = None,
) -> str:
    """The markdown report of the datasets under ``results/<study>/``.

    With ``draw``, each study's result figures (:data:`STUDY_FIGURES`) are written beside
    the report (``results/*.png``) and embedded under its table. ``extra_figures``
    (study -> [(title, png path)], e.g. the trace figures of ``mcengine run``) are
    embedded after them; a study with extra figures but no dataset gets a section of
    figures only. Links are relative to ``results`` (where REPORT.md goes).
    """
    results = Path(results)
    extra = {s: list(f) for s, f in (extra_figures or {}).items()}
    parts = [
        "# mcengine reproduction report",
        "",
        "Cells: ours (paper). Ours = mean ± std over seeds of status=ok episodes. Generated by `mcengine reproduce`.",
    ]
    for study in [*studies, *(s for s in extra if s not in studies)]:
        d = results / study
        figs: list[tuple[str, Path]] = []
        notes: list[str] = []
        if d.is_dir():
            df = read_results(d)[0]  # the committed parts, each checked against the manifest
            backend = ", ".join(sorted(df["backend"].unique()))
            parts += ["", f"## {study} (backend {backend}, {len(df)} episodes)", "", study_table(study, df)]
            if study in ORDERINGS:
                parts += ["", *(f"- {'holds' if ok else 'DOES NOT HOLD'}: {text}" for text, ok in ORDERINGS[study](df))]
            if draw:
                figs, notes = study_figures(study, df, results)
        elif study in extra:
            parts += ["", f"## {study}"]
        else:
            continue
        figs += [(title, Path(p)) for title, p in extra.get(study, [])]
        for title, path in figs:
            parts += ["", _embed(title, path, results)]
        parts += [f"\n_{n}_" for n in notes]
    return "\n".join(parts) + "\n"


TRACE_STUDIES = ("table1", "table3", "freqdrift")  # studies whose traces are a paper figure


def trace_figure(config, path: Path) -> Path:
    """The trace figure of a study's first grid point(s) and seed, from the same rollout as
    ``mcengine run`` (its trace table is not kept: ``mcengine run`` writes it)."""
    from mcengine.analysis import figures
    from mcengine.studies.run import run_traces

    _, table = run_traces(config)
    draw = {"freqdrift": figures.traces_drift, "table3": figures.traces_3dof}.get(config.study, figures.traces_1dof)
    return draw(table, path)


def main(
    only: list[str] | None = None,
    out_dir: Path | None = None,
    extra_figures: Mapping[str, Sequence[tuple[str, str | Path]]] | None = None,
    profiles: Sequence[str | Path] = (),
) -> int:
    from mcengine.config.load import load_config
    from mcengine.config.schema import ConfigError
    from mcengine.results import outdir
    from mcengine.rollout.compiled import release_compiled
    from mcengine.studies import preflight
    from mcengine.studies.sweep import run_sweep

    target = outdir.choose(out_dir, None, Path("results"))
    studies = [s for s in STUDIES if not only or s in only]
    unknown = sorted(set(only or []) - set(STUDIES))
    if unknown:  # before any compute: exit 2 through the CLI
        raise ConfigError(f"--only: unknown studies {', '.join(unknown)}; choose from {', '.join(STUDIES)}")
    # every study's config and runtime keys, and the output directory, before the first sweep
    configs = {study: load_config(Path("configs") / f"{study}.yaml", profiles=profiles) for study in studies}
    for cfg in configs.values():
        preflight.check_runtime(cfg)
    out = outdir.prepare(target).path
    extra = {s: list(f) for s, f in (extra_figures or {}).items()}
    for study in studies:
        cfg = configs[study]
        run_sweep(cfg, out / study, quiet=False)
        if study in TRACE_STUDIES:  # one episode per controller, as `mcengine run` draws it
            extra.setdefault(study, []).append(
                (
                    f"{study} traces (`mcengine run configs/{study}.yaml`)",
                    trace_figure(cfg, out / f"{study}_traces.png"),
                )
            )
        release_compiled()  # one process runs every study: keep its XLA mappings bounded
    text = report(out, studies, extra_figures=extra)
    (out / "REPORT.md").write_text(text)
    print(text)
    print(json.dumps({"report": str(out / "REPORT.md"), "figures": sorted(str(p) for p in out.glob("*.png"))}))
    return 0
