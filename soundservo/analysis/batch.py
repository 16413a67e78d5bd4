"""Many logs at once: an executor (in-process, a process pool, or a Dask cluster) and the report.

`map_logs(fn, items, jobs=, scheduler=, progress=)` runs `fn` on every item and returns one `Outcome`
per item in input order, whatever the order of completion; an item whose `fn` raises is reported in
its outcome and the others still run. The same function runs the analysis (`analyze_logs`) and the
simulator's seed sweeps. Backends:

- jobs = 1, no scheduler: in this process, one item after another (no start-up cost);
- jobs > 1: a process pool (forkserver: safe beside the progress bar's thread, cheap per worker);
- scheduler = 'tcp://HOST:8786': the workers of a Dask cluster, through dask.distributed's
  concurrent.futures interface (`Client.get_executor`). dask is imported only then; it is the
  optional extra `soundservo[dask]`, and the workers need soundservo installed too. `fn` and the
  items must be picklable (module-level functions, `functools.partial`).

A rich progress bar (items done of total) shows on standard error when it is a terminal.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import io
import json
import math
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Generic, TypeVar

from soundservo.analysis.metrics import METRICS, Thresholds, compute_metrics, load_log
from soundservo.errors import BadInput, SoundservoError

__all__ = [
    "TABLE_COLUMNS",
    "AnalysisReport",
    "LogRow",
    "MetricSummary",
    "Outcome",
    "aggregate",
    "analyze_log",
    "analyze_logs",
    "default_jobs",
    "expand_inputs",
    "figure_stems",
    "map_logs",
    "render_csv",
    "render_json",
    "render_table",
]

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class Outcome(Generic[R]):
    """The result of one item: `value`, or `error` (one line) and whether it was bad input."""

    item: Any
    value: R | None = None
    error: str | None = None
    bad_input: bool = False

    @property
    def ok(self) -> bool:
        return self.error is None


def _call(fn: Callable[[Any], R], item: Any) -> Outcome[R]:
    """Run one item where the work runs (a worker), so that its errors travel back as text."""
    try:
        return Outcome(item, fn(item))
    except SoundservoError as err:
        return Outcome(item, error=str(err), bad_input=isinstance(err, BadInput))
    except Exception as err:  # a bug on one log must not lose the other thousand
        return Outcome(item, error=f"{item}: internal error: {type(err).__name__}: {err}")


@contextmanager
def _executor(jobs: int, scheduler: str | None, timeout: float) -> Iterator[cf.Executor]:
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError as err:
            raise BadInput("a Dask scheduler needs dask.distributed: pip install 'soundservo[dask]'") from err
        try:
            client = Client(scheduler, timeout=f"{timeout}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as err:
            raise BadInput(f"{scheduler}: cannot reach the Dask scheduler ({err})") from err
        try:
            yield client.get_executor(pure=False)  # pure=False: the same log twice is analysed twice
        finally:
            client.close()
        return
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        yield pool


@contextmanager
def _bar(total: int, enabled: bool, label: str) -> Iterator[Callable[[], None]]:
    if not enabled:
        yield lambda: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=Console(stderr=True), transient=True) as bar:  # fmt: skip
        task = bar.add_task(label, total=total)
        yield lambda: bar.advance(task)


def map_logs(
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool | None = None,
    label: str = "logs",
    connect_timeout: float = 10.0,
) -> list[Outcome[R]]:
    """Run fn(item) for every item; one Outcome per item, in input order.

    Args:
        fn: a picklable callable (when jobs > 1 or with a scheduler).
        items: the work, e.g. log paths or seeds.
        jobs: worker processes (1: in this process). Ignored with a scheduler.
        scheduler: a Dask scheduler address ('tcp://HOST:8786'); its workers do the work.
        progress: show a progress bar (None: when standard error is a terminal).
        label: the progress bar's label.
        connect_timeout: how long to try to reach the scheduler (s).

    Raises:
        BadInput: the scheduler cannot be reached, or dask.distributed is not installed.
    """
    show = sys.stderr.isatty() if progress is None else progress
    results: list[Outcome[R] | None] = [None] * len(items)
    with _bar(len(items), show and len(items) > 0, label) as advance:
        if scheduler is None and jobs <= 1:
            for i, item in enumerate(items):
                results[i] = _call(fn, item)
                advance()
        else:
            with _executor(jobs, scheduler, connect_timeout) as ex:
                futures = {ex.submit(_call, fn, item): i for i, item in enumerate(items)}
                try:
                    for fut in cf.as_completed(futures):
                        results[futures[fut]] = fut.result()
                        advance()
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    return [r for r in results if r is not None]


@dataclass
class LogRow:
    """One log's row: metric values (None when missing), why each is missing, the run's parameters."""

    log: str
    values: dict[str, float | int | None]
    reasons: dict[str, str]
    parameters: dict[str, Any]
    truncated: bool = False
    problem: str | None = None
    figures: dict[str, str] = field(default_factory=dict)


def analyze_log(
    path: str, *, plots: str | None = None, thresholds: Thresholds | None = None, stem: str | None = None
) -> LogRow:
    """Read one log, compute its metrics and, if `plots` is a directory, write its figures there.

    The figures are named `<stem>_<figure>.png`, stem defaulting to the log's file name without suffix.
    """
    data = load_log(path)
    result = compute_metrics(data, thresholds)
    figures: dict[str, str] = {}
    if plots is not None:
        from soundservo.analysis.figures import plot_log

        figures = plot_log(data, result, plots, stem=stem or Path(path).stem, thresholds=thresholds)
    return LogRow(path, result.values, result.reasons, data.parameters, data.truncated, data.problem, figures)


def _analyze_item(item: tuple[str, str], *, plots: str | None, thresholds: Thresholds | None) -> LogRow:
    return analyze_log(item[0], plots=plots, thresholds=thresholds, stem=item[1])


def figure_stems(paths: Sequence[str]) -> list[str]:
    """Figure name stems: each log's file stem, prefixed by its folder (then a number) where stems clash."""
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) < len(stems):
        stems = [f"{Path(p).parent.name}_{Path(p).stem}" if stems.count(s) > 1 else s
                 for p, s in zip(paths, stems, strict=True)]  # fmt: skip
    seen: dict[str, int] = {}
    out = []
    for s in stems:
        seen[s] = seen.get(s, 0) + 1
        out.append(s if seen[s] == 1 else f"{s}_{seen[s]}")
    return out


def expand_inputs(paths: Sequence[str]) -> list[str]:
    """Paths as given; a directory stands for its *.mcap files, sorted (not recursive).

    Raises:
        BadInput: a directory holds no .mcap file.
    """
    out: list[str] = []
    for p in paths:
        if Path(p).is_dir():
            logs = sorted(str(f) for f in Path(p).glob("*.mcap") if f.is_file())
            if not logs:
                raise BadInput(f"{p}: no .mcap logs in this directory")
            out.extend(logs)
        else:
            out.append(p)
    return out


@dataclass
class AnalysisReport:
    """Rows of the logs that were read, and the errors of those that were not (one line each)."""

    rows: list[LogRow]
    errors: list[Outcome[LogRow]]


def analyze_logs(
    paths: Sequence[str],
    *,
    plots: str | None = None,
    thresholds: Thresholds | None = None,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool | None = None,
) -> AnalysisReport:
    """Analyse many logs (directories expand to their *.mcap) with `map_logs`."""
    logs = expand_inputs(paths)
    job = partial(_analyze_item, plots=plots, thresholds=thresholds)
    items = list(zip(logs, figure_stems(logs), strict=True))
    outcomes = map_logs(job, items, jobs=jobs, scheduler=scheduler, progress=progress, label="analyze")
    rows = [o.value for o in outcomes if o.ok and o.value is not None]
    errors = [Outcome(o.item[0], error=o.error, bad_input=o.bad_input) for o in outcomes if not o.ok]
    return AnalysisReport(rows, errors)


@dataclass(frozen=True)
class MetricSummary:
    """A metric over a group of logs: how many logs have it, mean, sample standard deviation, range."""

    metric: str
    n: int
    mean: float
    std: float
    min: float
    max: float


def aggregate(rows: Sequence[LogRow], by: Sequence[str] = ()) -> dict[tuple[Any, ...], list[MetricSummary]]:
    """Mean and spread of every metric, per group of rows with equal values of the parameters `by`.

    The standard deviation is the sample one (n - 1), 0 for a single log; empty cells are skipped.
    """
    groups: dict[tuple[Any, ...], list[LogRow]] = {}
    for row in rows:
        key = tuple(json.dumps(row.parameters.get(k)) if isinstance(row.parameters.get(k), list | dict)
                    else row.parameters.get(k) for k in by)  # fmt: skip
        groups.setdefault(key, []).append(row)
    out: dict[tuple[Any, ...], list[MetricSummary]] = {}
    for key, members in groups.items():
        summaries = []
        for name in METRICS:
            vals = [float(v) for r in members if (v := r.values.get(name)) is not None]
            if not vals:
                continue
            n, mean = len(vals), math.fsum(vals) / len(vals)
            std = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else 0.0
            summaries.append(MetricSummary(name, n, mean, std, min(vals), max(vals)))
        out[key] = summaries
    return out


def _param_names(rows: Sequence[LogRow]) -> list[str]:
    return sorted({k for r in rows for k in r.parameters})


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return format(v, ".10g")
    return json.dumps(v) if isinstance(v, list | dict) else str(v)


def render_csv(report: AnalysisReport) -> str:
    """One line per log: log, truncated, every metric (empty when missing), every parameter."""
    params = _param_names(report.rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["log", "truncated", *METRICS, *params])
    for r in report.rows:
        w.writerow([r.log, int(r.truncated), *(_cell(r.values[m]) for m in METRICS),
                    *(_cell(r.parameters.get(p)) for p in params)])  # fmt: skip
    return buf.getvalue()


def render_json(report: AnalysisReport, by: Sequence[str] = ()) -> str:
    """The rows (metrics, reasons for empty cells, parameters, figures), the summary and the errors."""
    summary = [
        {"group": dict(zip(by, key, strict=True)), "metrics": [asdict(s) for s in sums]}
        for key, sums in aggregate(report.rows, by).items()
    ]
    doc = {
        "metrics": {k: {"unit": u, "meaning": m} for k, (u, m) in METRICS.items()},
        "logs": [
            {
                "log": r.log,
                "truncated": r.truncated,
                "problem": r.problem,
                "metrics": r.values,
                "missing": r.reasons,
                "parameters": r.parameters,
                "figures": r.figures,
            }
            for r in report.rows
        ],
        "summary": summary,
        "errors": [{"log": str(o.item), "error": o.error, "bad_input": o.bad_input} for o in report.errors],
    }
    return json.dumps(doc, indent=2, default=str)


# the columns a terminal can hold; CSV and JSON have every metric
TABLE_COLUMNS = (
    "windows", "peaks_per_window", "measured_fraction", "predicted_fraction", "best_peak_median_us",
    "best_peak_outlier_rate", "track_median_us", "track_outlier_rate", "label_swaps", "converge_time_s",
    "steady_error_deg", "lag_max_deg", "final_error_deg", "effort_omega_deg", "path_length_m",
)  # fmt: skip


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def render_table(report: AnalysisReport, console: Any, by: Sequence[str] = ()) -> None:
    """Print the rows (main metrics) and, for several logs, each metric's mean and spread (rich)."""
    from rich.table import Table

    cols = [c for c in TABLE_COLUMNS if any(r.values[c] is not None for r in report.rows)]
    table = Table(title=f"{len(report.rows)} logs ('-': not in this log; the json format says why)")
    table.add_column("log", overflow="fold")
    for c in cols:
        unit = METRICS[c][0]
        bare = c.removesuffix(f"_{unit}") if unit else c  # the unit goes in brackets, not twice
        table.add_column(bare.replace("_", " ") + (f" ({unit})" if unit else ""), justify="right")
    for r in report.rows:
        name = Path(r.log).name + (" (truncated)" if r.truncated else "")
        table.add_row(name, *(_fmt(r.values[c]) for c in cols))
    console.print(table)
    if len(report.rows) < 2:
        return
    for key, sums in aggregate(report.rows, by).items():
        title = ", ".join(f"{k} = {v}" for k, v in zip(by, key, strict=True)) or "all logs"
        st = Table(title=f"Mean and spread over {title}")
        for c in ("metric", "unit", "logs", "mean", "std", "min", "max"):
            st.add_column(c, justify="left" if c in ("metric", "unit") else "right")
        for s in sums:
            spread = (_fmt(x) for x in (s.mean, s.std, s.min, s.max))
            st.add_row(s.metric, METRICS[s.metric][0], str(s.n), *spread)
        console.print(st)


def default_jobs() -> int:
    """The number of cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
