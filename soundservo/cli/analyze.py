"""`soundservo analyze LOG...`: one row of metrics per log, their mean and spread, and figures."""

from __future__ import annotations

import sys

import click

from soundservo.errors import BadInput

__all__ = ["command"]

FORMATS = ("table", "csv", "json")


@click.command("analyze")
@click.argument("logs", metavar="LOG...", nargs=-1, required=True)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    default="table",
    show_default=True,
    help="table (rich, for people), csv (one line per log) or json (with why cells are empty).",
)
@click.option(
    "--plots",
    metavar="DIR",
    type=click.Path(file_okay=False),
    help="Write each log's figures (PNG: peaks and TDOAs, error, path, velocities) into DIR.",
)
@click.option(
    "-j",
    "--jobs",
    type=click.IntRange(min=0),
    default=1,
    show_default=True,
    help="Worker processes (0: one per core).",
)
@click.option(
    "--scheduler",
    metavar="ADDRESS",
    help="Run on a Dask cluster instead, e.g. tcp://HOST:8786 (needs soundservo[dask]).",
)
@click.option(
    "--group-by",
    "group_by",
    metavar="PARAM",
    multiple=True,
    help="Summarise per value of a run parameter, e.g. tdoa.pooling (repeatable).",
)
@click.option(
    "--outlier-us",
    type=click.FloatRange(min=0, min_open=True),
    default=62.5,
    show_default=True,
    help="A TDOA error above this is an outlier (us; 62.5 = one sample at 16 kHz).",
)
@click.option(
    "--converge-deg",
    type=click.FloatRange(min=0, min_open=True),
    default=5.0,
    show_default=True,
    help="Converged: the true bearing error stays below this (deg) ...",
)
@click.option("--hold-s", type=click.FloatRange(min=0), default=1.0, show_default=True, help="... for this long (s).")
def command(
    logs: tuple[str, ...], fmt: str, plots: str | None, jobs: int, scheduler: str | None,
    group_by: tuple[str, ...], outlier_us: float, converge_deg: float, hold_s: float,
) -> None:  # fmt: skip
    """Analyse soundservo logs: a row of metrics per LOG (a file, or a directory of *.mcap).

    Perception (windows, peaks, measured and predicted fractions), accuracy against the simulator's
    truth (best peak and tracked TDOA errors, outliers, label swaps), control (time to converge,
    steady-state error, lag behind a moving source, effort, path) and the run's parameters. A cell a
    log cannot give is empty; --format json says why. Truncated logs are analysed to where they end.

    A log that cannot be read is reported on one line and the others are still analysed; the exit
    status is then 2.

      soundservo analyze runs/ --plots plots/ --jobs 4 --group-by tdoa.pooling
    """
    # heavy imports wait until the command runs, so `soundservo --help` stays fast
    from soundservo.analysis.batch import (
        analyze_logs,
        default_jobs,
        render_csv,
        render_json,
        render_table,
        resolve_group_by,
    )
    from soundservo.analysis.metrics import Thresholds

    th = Thresholds(outlier_s=outlier_us * 1e-6, converge_deg=converge_deg, hold_s=hold_s)
    report = analyze_logs(logs, plots=plots, thresholds=th, jobs=jobs or default_jobs(), scheduler=scheduler)
    try:
        group_by = tuple(resolve_group_by(report.rows, group_by)) if report.rows else group_by
    except BadInput as err:
        raise BadInput(f"--group-by {err}") from err
    for row in report.rows:
        if row.truncated:
            click.echo(f"Warning: {row.log}: {row.problem}; analysed up to there.", err=True)
        if all(v is None for v in row.values.values()):
            click.echo(f"Warning: {row.log}: none of the topics analyze measures (/tdoa/peaks, /track, ...)", err=True)
    for o in report.errors:
        click.echo(f"Error: {o.error}", err=True)
    if plots is not None:
        n = sum(len(r.figures) for r in report.rows)
        click.echo(f"Info: {n} figure{'s' * (n != 1)} written in {plots}", err=True)
    if fmt == "csv":
        click.echo(render_csv(report), nl=False)
    elif fmt == "json":
        click.echo(render_json(report, group_by))
    elif report.rows:
        from rich.console import Console

        # the terminal's width (COLUMNS, else 80, when not a terminal): the layout follows it
        render_table(report, Console(file=sys.stdout), group_by)
    if report.errors:
        sys.exit(1 if any(not o.bad_input for o in report.errors) else 2)
