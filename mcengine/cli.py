"""The ``mcengine`` command line (SPEC §7). Thin: parsing, messages, exit codes; no numerics.

Exit codes: 0 success; 2 bad usage or bad config (nothing written); 1 runtime
failure; 130 interrupted (completed chunks are kept; rerun to resume).

Start-up is kept light: this module imports typer only; JAX, MuJoCo, pandas and
matplotlib are imported inside the commands, after their arguments are checked, so
``--help``, ``--version`` and a missing file answer at once.
"""

from __future__ import annotations

import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

app = typer.Typer(
    name="mcengine",
    help="JAX-batched Monte Carlo engine for the pulsating-tissue thread-insertion benchmark.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

# The package's exceptions that mean "bad config / bad usage" (exit 2), by class name: matched
# without importing their modules (which import JAX and pandas) on every call.
_USAGE_ERRORS = ("ConfigError", "ResultsDirError")


class UsageError(Exception):
    """A bad command line (an option, a path): exit 2 with the message, nothing written."""


def _err(msg: str) -> None:
    typer.echo(f"mcengine: error: {msg}", err=True)


def _is_usage_error(e: BaseException) -> bool:
    return any(c.__name__ in _USAGE_ERRORS and c.__module__.startswith("mcengine.") for c in type(e).__mro__)


def _config_file(path: Path) -> Path:
    """Refuse a config path that is not a file before anything heavy is imported."""
    if not path.exists():
        raise UsageError(f"config file not found: {path}")
    if path.is_dir():
        raise UsageError(f"config file {path} is a directory; give a YAML file")
    return path


def _results_dir(path: Path) -> Path:
    """Refuse a results directory that does not exist before anything heavy is imported."""
    if not path.is_dir():
        raise UsageError(f"{path}: no such results directory")
    return path


def _version(value: bool) -> None:
    if value:
        from mcengine import __version__  # the package's __init__ imports nothing

        typer.echo(f"mcengine {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", "-V", help="print the version and exit", is_eager=True, callback=_version
    ),
) -> None:
    pass


def _guarded(fn: Callable[[], Any], compiles: bool = False) -> Any:
    """Run a command body, mapping exceptions to exit codes and one-paragraph messages.

    ``compiles``: the command compiles rollouts and keeps them in the persistent compilation
    cache (:mod:`mcengine.rollout.compile_cache`), turned on here, before the body imports JAX. Not
    for ``bench``, whose compile times are cold compiles."""
    if compiles:  # first: the body may import JAX (this module sets environment variables only)
        from mcengine.rollout import compile_cache

        compile_cache.enable()
    try:
        return fn()
    except UsageError as e:
        _err(str(e))
        raise typer.Exit(EXIT_USAGE) from None
    except KeyboardInterrupt:
        _err("interrupted; completed chunks are kept, rerun the same command to resume")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    except typer.Exit:
        raise
    except Exception as e:  # noqa: BLE001 - a runtime failure: say what, show where
        if _is_usage_error(e):  # ConfigError, ResultsDirError
            _err(str(e))
            raise typer.Exit(EXIT_USAGE) from None
        traceback.print_exc(file=sys.stderr)
        _err(f"{type(e).__name__}: {e}")
        raise typer.Exit(EXIT_RUNTIME) from None


def _exit_with(rc: Any) -> None:
    if isinstance(rc, int) and not isinstance(rc, bool) and rc != 0:
        raise typer.Exit(rc)


OVERRIDE_HELP = (
    "Overrides KEY=VALUE: KEY is a dotted config path, VALUE is read as YAML. "
    "E.g. seeds.count=30 backend=cpu chunk_size=64 plant.mass_ratio=1.5 "
    "controllers=[preview_mpc] 'grid.sensor.noise_um=[5,10]' "
    "(quote lists in zsh or when they contain spaces)."
)


def _profile_option():
    return typer.Option(
        None,
        "--profile",
        help="a profile file (YAML mapping of config keys, e.g. configs/profiles/paper_fit.yaml) "
        "applied before the KEY=VALUE overrides; repeatable",
        show_default=False,
    )


@app.command(epilog=OVERRIDE_HELP)
def sweep(
    config: Path = typer.Argument(
        ..., help="study config YAML, e.g. configs/table1.yaml", metavar="CONFIG", show_default=False
    ),
    overrides: list[str] | None = typer.Argument(
        None, metavar="KEY=VALUE", help="config overrides, see below", show_default=False
    ),
    profile: list[Path] | None = _profile_option(),
    out: str | None = typer.Option(
        None, "--out", "-o", help="output directory [default: out: key, else results/STUDY/]", show_default=False
    ),
    force: bool = typer.Option(
        False,
        "--force",
        help="delete results of a different config (or a partial sweep with another chunk_size) "
        "in the output directory",
    ),
    quiet: bool = typer.Option(
        False, "--quiet", "-q", help="no progress bar or notes on stderr (the summary table still goes to stdout)"
    ),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="check everything (config, plan, devices, output directory) and print the plan; compute and write nothing",
    ),
) -> None:
    """Run a Monte Carlo sweep: controllers x grid points x seeds -> a Parquet dataset.

    Everything is validated before any compute; a bad config exits 2 and writes nothing.
    The dataset (one part-NNNNN.parquet per chunk, read by pandas.read_parquet(DIR)) is
    written chunk by chunk, atomically; rerunning the same command resumes an interrupted
    sweep by skipping completed chunks. Prints grouped means per controller and grid point.

    With --dry-run: the same checks, then the plan (episodes, chunks, controllers, grid
    points, what the output directory already holds); exit 0, nothing computed or written.

    Example: mcengine sweep configs/table1.yaml backend=cpu seeds.count=3 --out results/t1
    """

    def body() -> None:
        _config_file(config)
        from mcengine.config.load import load_config
        from mcengine.config.schema import ConfigError, Issue
        from mcengine.results import outdir
        from mcengine.studies import preflight

        cfg = load_config(config, overrides or [], profile or [])
        if cfg.boundary is not None:
            raise ConfigError(
                [
                    Issue(
                        "boundary",
                        f"this is a boundary search; run it with `mcengine boundary {config}` "
                        "(or remove the `boundary:` section to sweep the grid)",
                    )
                ],
                source=str(config),
            )
        if cfg.design is not None and cfg.design.method == "dgsm":
            raise ConfigError(
                [
                    Issue(
                        "design.method",
                        f"dgsm is not run by `mcengine sweep`: run it with `mcengine sensitivity {config}`",
                    )
                ],
                source=str(config),
            )
        target = outdir.choose(out, cfg.out, Path("results") / cfg.study)
        if dry_run:
            typer.echo(preflight.sweep_dry_run(cfg, target, force=force))
            return
        from mcengine.rollout import executables

        # the devices start and the programs this command ran last time start loading now,
        # in a thread, beside what comes before its first rollout (imports, plan, set-up); on
        # the batched path only (a Ray driver does not start JAX's backend: the actors need
        # the GPUs' memory)
        command = executables.preload_command("sweep", cfg.model_dump_json()) if cfg.backend == "jax" else None
        from mcengine.studies.sweep import run_sweep

        # the output policy's read-only checks here (the store locks, creates and probes)
        preflight.check_runtime(cfg)
        outdir.check(target, allow_dataset=True)
        run_sweep(cfg, target.path, force=force, quiet=quiet)
        if command is not None:
            executables.remember_command(command.result())

    _guarded(body, compiles=not dry_run)


@app.command(epilog=OVERRIDE_HELP)
def boundary(
    config: Path = typer.Argument(
        ...,
        help="config YAML with a `boundary:` section, e.g. configs/mass_boundary.yaml",
        metavar="CONFIG",
        show_default=False,
    ),
    overrides: list[str] | None = typer.Argument(
        None, metavar="KEY=VALUE", help="config overrides, as for sweep (e.g. boundary.tol=1e-3)", show_default=False
    ),
    out: str | None = typer.Option(
        None,
        "--out",
        "-o",
        help="output directory for boundary.parquet [default: out: key, else results/STUDY/]",
        show_default=False,
    ),
    quiet: bool = typer.Option(
        False, "--quiet", "-q", help="no per-round notes on stderr (the table still goes to stdout)"
    ),
    force: bool = typer.Option(
        False,
        "--force",
        help="overwrite boundary files that another config wrote in the output directory "
        "(the same config's are overwritten anyway)",
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="check everything and print the search plan; compute and write nothing"
    ),
) -> None:
    """Find where a condition flips along one parameter, per grid point, by batched k-section.

    Round 0 evaluates both bracket ends; each later round evaluates k interior points of
    every open bracket in one batched call. Writes DIR/boundary.parquet (one row per
    controller x grid point: boundary, lo, hi, found, rounds, episodes, condition) and
    DIR/boundary_episodes.parquet (every episode evaluated), atomically, at the end; no resume.
    The output directory is created and probe-written before round 0; boundary files of
    another config in it are kept (exit 2) unless --force.

    With --dry-run: the same checks (config, targets at both bracket ends, devices, the
    output directory and its files' owner), then the search plan (targets, rounds, episodes,
    compiles); exit 0, nothing computed or written.

    Example: mcengine boundary configs/mass_boundary.yaml boundary.tol=1e-3 --out results/mb
    """

    def body() -> None:
        _config_file(config)
        from mcengine.config.load import load_config
        from mcengine.config.schema import ConfigError
        from mcengine.studies import boundary as bnd

        cfg = load_config(config, overrides or [])
        try:
            if dry_run:
                typer.echo(bnd.boundary_dry_run(cfg, out, force=force))
            else:
                bnd.run_boundary(cfg, out, quiet=quiet, force=force)
        except ConfigError as e:
            raise e.with_source(e.source or str(config)) from None

    _guarded(body, compiles=not dry_run)


@app.command(epilog=OVERRIDE_HELP)
def gradient(
    config: Path = typer.Argument(
        ...,
        help="config YAML with a `gradient:` section, e.g. configs/gradient_demo.yaml",
        metavar="CONFIG",
        show_default=False,
    ),
    overrides: list[str] | None = typer.Argument(
        None,
        metavar="KEY=VALUE",
        help="config overrides, as for sweep (e.g. gradient.fd_step=1e-4)",
        show_default=False,
    ),
    out: str | None = typer.Option(
        None,
        "--out",
        "-o",
        help="output directory for gradient.parquet [default: out: key, else results/STUDY/]",
        show_default=False,
    ),
    quiet: bool = typer.Option(
        False, "--quiet", "-q", help="no timing notes on stderr (the table still goes to stdout)"
    ),
    force: bool = typer.Option(
        False, "--force", help="overwrite a gradient.parquet that another config wrote in the output directory"
    ),
) -> None:
    """d(metric)/d(parameter) at the config's point (first grid point) by automatic differentiation.

    Differentiates the smooth metrics (rms_*) through the batched rollout (the MJX plant and the
    batched QP, the QP differentiated at its answer), per seed, forward- or reverse-mode by the
    parameter count, and checks each derivative against a central finite difference of the same
    rollout (steps h and 2h). Prints the table and writes DIR/gradient.parquet. Peaks, counts,
    rates, status, integer, tick-quantised and structural parameters are refused (exit 2)
    before any compute.

    Example: mcengine gradient configs/gradient_demo.yaml --out results/gradient_demo
    """

    def body() -> None:
        _config_file(config)
        from mcengine.config.load import load_config
        from mcengine.config.schema import ConfigError

        cfg = load_config(config, overrides or [])
        from mcengine.studies import gradient as grad  # imports JAX: after the config loaded

        try:
            _exit_with(grad.main(cfg, out_dir=out, quiet=quiet, force=force))
        except ConfigError as e:
            raise e.with_source(e.source or str(config)) from None

    _guarded(body, compiles=True)


@app.command(epilog=OVERRIDE_HELP)
def optimize(
    config: Path = typer.Argument(
        ...,
        help="config YAML with an `optimize:` section, e.g. configs/optimize_robust.yaml",
        metavar="CONFIG",
        show_default=False,
    ),
    overrides: list[str] | None = typer.Argument(
        None,
        metavar="KEY=VALUE",
        help="config overrides, as for sweep (e.g. optimize.iterations=5)",
        show_default=False,
    ),
    profile: list[Path] | None = _profile_option(),
    out: str | None = typer.Option(
        None,
        "--out",
        "-o",
        help="output directory [default: out: key, else results/STUDY/]",
        show_default=False,
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress notes on stderr (the summary still prints)"),
    force: bool = typer.Option(
        False, "--force", help="overwrite an optimisation that another config wrote in the output directory"
    ),
) -> None:
    """Robust tuning / calibration: minimise a statistic over a fixed batch of scenario episodes.

    Searches optimize.variables (gradient: Adam on forward-mode derivatives through the batched
    rollout; cmaes: CMA-ES, each generation one batched rollout) for the lowest objective
    (mean, quantile, CVaR or max of metrics, or a loss against target values) under the
    constraints (quadratic penalty; the best point is the best feasible one). Writes
    iterations.parquet, best.yaml (an overlay of the best point), convergence.png and
    rescore.parquet (start vs best, in-sample and fresh scenarios). Resumable: rerun the same
    command after an interruption. Bad input exits 2 before any compute.

    Example: mcengine optimize configs/optimize_robust.yaml --out results/optimize_robust
    """

    def body() -> None:
        _config_file(config)
        from mcengine.config.load import load_config
        from mcengine.config.schema import ConfigError

        cfg = load_config(config, overrides or [], profile or [])
        from mcengine.studies import optimize as opt  # imports JAX: after the config loaded

        try:
            _exit_with(opt.main(cfg, out_dir=out, quiet=quiet, force=force))
        except ConfigError as e:
            raise e.with_source(e.source or str(config)) from None

    _guarded(body, compiles=True)


@app.command()
def report(
    results_dir: Path = typer.Argument(
        ..., help="a sweep's output directory", metavar="RESULTS_DIR", show_default=False
    ),
    fmt: str = typer.Option("table", "--format", "-f", help="table | markdown | csv"),
    metrics: str | None = typer.Option(
        None,
        "--metrics",
        "-m",
        help="comma-separated metric columns [default: every one with a value that varies]",
        show_default=False,
    ),
    show_all: bool = typer.Option(
        False, "--all", "-a", help="also the metric columns with no value, or the same value, in every ok episode"
    ),
    plot: str | None = typer.Option(
        None,
        "--plot",
        "-p",
        help="draw a PNG instead: METRIC (or METRIC,METRIC,... or main: the headline metrics). "
        "One metric of a grid study: against a grid axis per controller; otherwise bars per "
        "controller (x grid point), one panel per metric",
        metavar="METRIC",
        show_default=False,
    ),
    bars: bool = typer.Option(
        False, "--bars", help="with --plot: bars per controller x grid point even for one metric of a grid study"
    ),
    log: bool | None = typer.Option(
        None,
        "--log/--linear",
        help="with --plot: log / linear value axes [default: log where the values span more than two decades]",
        show_default=False,
    ),
    x_axis: str | None = typer.Option(
        None, "--x", help="with --plot: the grid axis [default: the first]", metavar="AXIS", show_default=False
    ),
    png: str | None = typer.Option(
        None,
        "--out",
        "-o",
        help="with --plot: the PNG path [default: RESULTS_DIR_METRIC_vs_AXIS.png or RESULTS_DIR_METRIC_bars.png "
        "beside RESULTS_DIR]",
        show_default=False,
    ),
) -> None:
    """Mean ± std over seeds per controller and grid point, with n and non-ok status counts.

    Rows in the config's order (controllers, then grid points, as listed). Columns with no
    value, or one value, in every ok episode are left out and named below the table (--all
    shows them; csv always has every column). A std has 2 significant figures, its mean the
    same decimal place.

    With --plot METRIC: a PNG (its path is printed): for one metric of a grid study, METRIC
    against a grid axis (--x, default the first) per controller, mean ± std over the seeds of
    ok episodes; for a study without a grid (e.g. configs/ablation.yaml), several metrics,
    `main` or --bars, one panel per metric with a bar per controller (x grid point): mean,
    ± std whiskers and a dot per seed. Shear peaks get the study's shear budget line.

    Example: mcengine report results/ablation --plot main
    """

    def body() -> None:
        if plot is None and (x_axis is not None or png is not None or bars or log is not None):
            raise UsageError("--x, --out, --bars and --log/--linear go with --plot METRIC")
        if plot is not None and (metrics is not None or fmt != "table" or show_all):
            raise UsageError("--plot draws its own metrics: drop --metrics/--format/--all")
        if plot is None and fmt not in ("table", "markdown", "csv"):
            raise UsageError(f"--format must be one of table, markdown, csv, given {fmt!r}")
        if png is not None and not png.strip():
            raise UsageError("--out: give a .png path (an empty one was given)")
        if png is not None and Path(png).suffix.lower() != ".png":
            raise UsageError(f"--out: {png} is not a .png path")
        _results_dir(results_dir)
        if plot is not None:
            wanted = [m.strip() for m in plot.split(",") if m.strip()]
            if not wanted:
                raise UsageError("--plot: give a metric column, several separated by commas, or main")
            typer.echo(_plot(results_dir, wanted, x_axis, Path(png) if png else None, bars=bars, log=log))
            return
        from mcengine.analysis.report import UnknownMetricError, report_text

        chosen = [m.strip() for m in metrics.split(",") if m.strip()] if metrics else None
        try:
            text = report_text(results_dir, fmt, chosen, show_all=show_all)
        except UnknownMetricError as e:  # only the metric check: a corrupt part is the store's error
            raise UsageError(f"--metrics: {e}") from None
        typer.echo(text, nl=not text.endswith("\n"))

    _guarded(body)


def _plot(
    results_dir: Path, wanted: list[str], x_axis: str | None, png: Path | None, bars: bool, log: bool | None
) -> Path:
    """``report --plot``: validate the metrics and axis against the dataset, then draw."""
    from mcengine.analysis import figures
    from mcengine.analysis.report import MAIN_METRICS, axes_of, config_order, informative
    from mcengine.results.store import read_results

    df, meta = read_results(results_dir)
    config = meta.get("config") or {}
    axes = axes_of(df, meta)
    choices = figures.plottable_metrics(df, axes)
    if wanted == ["main"]:
        present = [m for m in MAIN_METRICS if m in choices]
        metrics, _, _ = informative(df, present)
        if not metrics:
            raise UsageError(
                f"--plot main: no headline metric varies in this dataset; choose from {', '.join(choices)}"
            )
    else:
        unknown = [m for m in wanted if m not in choices]
        if unknown:
            raise UsageError(
                f"--plot: {', '.join(map(repr, unknown))} not a metric column; choose from {', '.join(choices)}"
            )
        metrics = list(dict.fromkeys(wanted))
    if config.get("design"):
        axes = []  # a design's rows are samples, not conditions: per controller
    use_bars = bars or not axes or len(metrics) > 1 or wanted == ["main"]
    if use_bars and x_axis is not None:
        raise UsageError("--x goes with a line plot of one metric of a grid study (drop --bars, or plot one metric)")
    df = config_order(df.sort_values("episode_id", kind="stable"), axes, config)
    controllers = list(config.get("controllers") or [])
    name = "main" if wanted == ["main"] else "_".join(metrics) if len(metrics) <= 2 else f"{len(metrics)}_metrics"
    try:
        if use_bars:
            for m in metrics:
                if not df.loc[df["status"] == "ok", m].notna().any():
                    raise figures.FigureInputError(f"--plot: {m} has no value in any status=ok episode")
            png = png or _default_png(results_dir, f"{name}_bars")
            _check_png(png)
            lines = {m: figures.reference_lines(m, config) for m in metrics}
            study = str(config.get("study") or results_dir.resolve().name)
            return figures.condition_bars(
                df, metrics, png, axes=axes, controllers=controllers, log=log, hlines=lines, title=study
            )
        (metric,) = metrics
        figures.check_metric_plot(df, metric, x_axis, axes)
        x = x_axis or axes[0]
        png = png or _default_png(results_dir, f"{metric}_vs_{x}")
        _check_png(png)
        return figures.metric_plot(
            df, metric, png, x, axes, log=log, hlines=figures.reference_lines(metric, config), controllers=controllers
        )
    except figures.FigureInputError as e:
        raise UsageError(str(e)) from None


def _default_png(results_dir: Path, stem: str) -> Path:
    rd = results_dir.resolve()  # "." has no name
    return rd.parent / f"{rd.name}_{stem}.png"


def _check_png(png: Path) -> None:
    """Before drawing: the PNG must not land where a dataset's reader would pick it up (a
    visible file inside a sweep dataset), and its directory must be creatable."""
    from mcengine.results import outdir
    from mcengine.results.store import ResultsDirError

    if png.is_dir():
        raise ResultsDirError(f"--out {png} is a directory; give a .png file path")
    ds = outdir.dataset_containing(png, include_self=False)
    if ds is not None:
        raise ResultsDirError(
            f"--out {png} is inside the sweep dataset {ds}; a file there would be read with it "
            "by pandas.read_parquet: put the PNG elsewhere (or name it starting with _)"
        )
    if not png.parent.is_dir():  # drawn into a new directory: it must be creatable
        outdir.check(png.parent)


@app.command(epilog=OVERRIDE_HELP)
def sensitivity(
    target: Path = typer.Argument(
        ...,
        help="output directory of a sobol/morris design sweep, or a config YAML whose design is dgsm",
        metavar="RESULTS_DIR|CONFIG",
        show_default=False,
    ),
    overrides: list[str] | None = typer.Argument(
        None, metavar="KEY=VALUE", help="config overrides (CONFIG only), as for sweep", show_default=False
    ),
    out: str | None = typer.Option(
        None,
        "--out",
        "-o",
        help="RESULTS_DIR: where indices.parquet and indices.png go [default: RESULTS_DIR/_sensitivity/], "
        "not the dataset or a visible directory inside it; CONFIG: the results directory "
        "[default: out: key, else results/STUDY/], indices in DIR/_sensitivity/",
        show_default=False,
    ),
    bootstrap: int = typer.Option(
        100, "--bootstrap", help="bootstrap resamples of the confidence half-widths (SALib's num_resamples)"
    ),
    seed: int = typer.Option(1, "--seed", help="seed of the bootstrap resampling (>= 1)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="CONFIG: no timing notes on stderr"),
    force: bool = typer.Option(
        False, "--force", help="CONFIG: overwrite dgsm results that another config wrote in the output directory"
    ),
) -> None:
    """Sobol (S1, ST, S2) or Morris (mu*, sigma) indices of a design sweep, with CIs and N/4, N/2, N
    convergence; or, given a CONFIG with design method dgsm, derivative-based measures (nu, the bound on ST).

    RESULTS_DIR: prints the table, writes indices.parquet (one row per controller, output,
    parameter, n_base) and a bar chart indices.png. A dataset without a design exits 2.
    CONFIG (design: {method: dgsm}): differentiates every point x seed in one batch (forward-mode
    autodiff through the batched rollout), prints nu and the bound per parameter, writes
    DIR/dgsm.parquet and DIR/_sensitivity/indices.parquet.

    Example: mcengine sensitivity configs/dgsm_demo.yaml
    """

    def body() -> None:
        if target.is_file():
            _config_file(target)
            from mcengine.config.load import load_config
            from mcengine.config.schema import ConfigError

            cfg = load_config(target, overrides or [])
            from mcengine.studies import dgsm  # imports JAX: after the config loaded

            if seed < 1:
                raise UsageError(f"--seed: given {seed}; must be >= 1")
            try:
                _exit_with(dgsm.main(cfg, out_dir=out, quiet=quiet, force=force, bootstrap=bootstrap, seed=seed))
            except ConfigError as e:
                raise e.with_source(e.source or str(target)) from None
            except dgsm.DGSMError as e:  # failed episodes under on_fail: error: a runtime result
                _err(str(e))
                raise typer.Exit(EXIT_RUNTIME) from None
            return
        if overrides:
            raise UsageError(f"KEY=VALUE overrides go with a CONFIG; {target} is a results directory")
        _results_dir(target)
        from mcengine.analysis import sensitivity as sens

        try:
            _exit_with(sens.main(target, out_dir=out, bootstrap=bootstrap, seed=seed))
        except sens.SensitivityError as e:  # unfinished dataset, NaN outputs, on_fail: error: the user's to fix
            _err(str(e))
            raise typer.Exit(EXIT_USAGE) from None

    _guarded(body, compiles=target.is_file())


@app.command()
def run(
    config: Path = typer.Argument(..., help="study config YAML", metavar="CONFIG", show_default=False),
    overrides: list[str] | None = typer.Argument(
        None, metavar="KEY=VALUE", help="config overrides, as for sweep", show_default=False
    ),
    profile: list[Path] | None = _profile_option(),
    out: str | None = typer.Option(
        None, "--out", "-o", help="output directory [default: results/STUDY_run/]", show_default=False
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="episode seed [default: the config's first seed]", show_default=False
    ),
    force: bool = typer.Option(
        False, "--force", help="overwrite a traces.parquet that another config wrote in the output directory"
    ),
) -> None:
    """One episode per controller (first grid point, first seed) with per-step traces and figures.

    Writes DIR/traces.parquet (one row per tick per controller) and DIR/traces.png, and
    prints each controller's metrics and the paths.
    """

    def body() -> None:
        _config_file(config)
        from mcengine.config.load import load_config
        from mcengine.studies.run import main as run_main

        cfg = load_config(config, overrides or [], profile or [])
        _exit_with(run_main(config=cfg, out_dir=out, seed=seed, force=force))

    _guarded(body, compiles=True)


@app.command()
def reproduce(
    only: str | None = typer.Option(None, "--only", help="comma-separated studies [default: all]", show_default=False),
    out: str | None = typer.Option(
        None, "--out", "-o", help="output directory [default: results/]", show_default=False
    ),
    profile: list[Path] | None = _profile_option(),
) -> None:
    """Every study -> tables, figures and a markdown report with our numbers beside the paper's.

    With --profile, every study's config takes the profile's keys (a grid or zip row that
    sets the same key sets it absolutely, not relative to the profile)."""

    def body() -> None:
        from mcengine.studies.reproduce import main as reproduce_main

        studies = [s.strip() for s in only.split(",") if s.strip()] if only else None
        _exit_with(reproduce_main(only=studies, out_dir=out, profiles=profile or []))

    _guarded(body, compiles=True)


@app.command()
def verify(
    results_dir: Path = typer.Argument(
        ..., help="a sweep's output directory", metavar="RESULTS_DIR", show_default=False
    ),
) -> None:
    """Check a sweep dataset on demand: every committed part against the manifest.

    Prints a one-paragraph summary and exits 0 if the dataset is whole; exits 2 listing
    the problems (a part missing, truncated, duplicated or edited; no manifest) otherwise.
    """

    def body() -> None:
        _results_dir(results_dir)
        from mcengine.results.store import verify_dataset

        typer.echo(verify_dataset(results_dir))

    _guarded(body)


@app.command()
def certificate(
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
) -> None:
    """The two-vertex LMI robustness certificate (K_N, common P, spectral radii, ...)."""

    def body() -> None:
        from mcengine.analysis.certificate import main as run_certificate

        _exit_with(run_certificate(json=as_json))

    _guarded(body)


@app.command()
def bench(
    sizes: str | None = typer.Option(
        None, "--sizes", help="comma-separated batch sizes, e.g. 120,480", show_default=False
    ),
    cpu_episodes: int | None = typer.Option(
        None, "--cpu-episodes", help="episodes timed on the CPU reference path", show_default=False
    ),
    duration_s: float | None = typer.Option(None, "--duration-s", help="episode length, s", show_default=False),
    admm_iters: int | None = typer.Option(
        None, "--admm-iters", help="ADMM iterations of the JAX QP", show_default=False
    ),
    json_out: str | None = typer.Option(None, "--json-out", help="where to write the JSON result", show_default=False),
    workload: str | None = typer.Option(
        None,
        "--workload",
        help="ablation (1-DOF, default), noise (3-DOF), lab_pd / lab_pd3 (1-DOF / 3-DOF, no QP), "
        "timing (time per QP: OSQP, batched ADMM), sobol (a design's preparation and run cost vs a grid) or "
        "optimize (one optimisation step: gradient vs rollout, a CMA-ES generation, reverse-mode memory); "
        "comma-separated (e.g. ablation,lab_pd): several runs compared in one process",
        show_default=False,
    ),
    reps: int | None = typer.Option(
        None, "--reps", help="timing: OSQP repetitions of the recorded QP sequence", show_default=False
    ),
    dtype: str | None = typer.Option(
        None, "--dtype", help="float64 (default) or float32, the JAX path's arithmetic", show_default=False
    ),
    shortcut: bool = typer.Option(
        True, "--shortcut/--no-shortcut", help="the exact unconstrained QP shortcut (controller.qp_shortcut)"
    ),
    active_rounds: str | None = typer.Option(
        None,
        "--active-rounds",
        help="guesses of the exact active-set tier before ADMM (controller.qp_active_set_rounds; 0 = off); "
        "comma-separated: several runs compared",
        show_default=False,
    ),
    solver: str | None = typer.Option(
        None,
        "--solver",
        help="the JAX path's QP solver: admm (default) or unconstrained (the MPC's closed form, "
        "no constraints: what the MPC costs without a QP); comma-separated: several runs compared",
        show_default=False,
    ),
    admm_buffer: str | None = typer.Option(
        None,
        "--admm-buffer",
        help="the compacted QP buffer's share of each batch (controller.admm_buffer, default 0.25; "
        "1 = one full pass); comma-separated: several runs compared",
        show_default=False,
    ),
    prep_rows: int | None = typer.Option(
        None,
        "--prep-rows",
        help="sobol: rows of the design whose preparation is timed (default 100000; 0 skips)",
        show_default=False,
    ),
) -> None:
    """Episodes/s and control-steps/s, JAX-batched vs the CPU reference, on this machine."""
    given = {
        "sizes": sizes,
        "cpu_episodes": cpu_episodes,
        "duration_s": duration_s,
        "admm_iters": admm_iters,
        "json_out": json_out,
        "workload": workload,
        "dtype": dtype,
        "shortcut": None if shortcut else False,
        "reps": reps,
        "prep_rows": prep_rows,
        "active_rounds": active_rounds,
        "solver": solver,
        "admm_buffer": admm_buffer,
    }
    kwargs = {k: v for k, v in given.items() if v is not None}  # the rest: mcengine.bench.main's defaults

    def body() -> None:
        from mcengine.bench.throughput import main as run_bench

        _exit_with(run_bench(**kwargs))

    _guarded(body)


def main() -> None:
    """Console-script entry point (``[project.scripts] mcengine = "mcengine.cli:main"``): the
    command, then :func:`leave` with its exit code. (In-process callers run ``app``.)"""
    try:
        app(prog_name="mcengine")
    except SystemExit as e:
        leave(e.code)
    leave(0)


def leave(code: Any) -> None:
    """End the process with a ``SystemExit``'s ``code`` without the interpreter's teardown.

    A command has closed and renamed into place everything it writes before it returns.
    What a normal exit does after that is Python's module teardown and the destructors of
    JAX's runtime (its compiled programs, the device's client): 0.7-1.4 s after a sweep on
    the 2-core CPU, about 1 s on one H100. So the exit handlers (``atexit``) run, the
    standard streams are flushed, and the process ends at once (``os._exit``); threads
    still running (compiles no command waits for) end with it.
    """
    import atexit
    import os

    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # SystemExit("message"): printed, status 1, as Python does
        print(code, file=sys.stderr)
        status = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing left to flush
            pass
    os._exit(status)


if __name__ == "__main__":
    main()
