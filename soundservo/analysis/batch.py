"""Many logs at once: an executor (in-process, a process pool, or a Dask cluster) and the report.

`map_logs(fn, items, jobs=, scheduler=, progress=)` runs `fn` on every item and returns one `Outcome`
per item in input order, whatever the order of completion; an item whose `fn` raises is reported in
its outcome and the others still run. The same function runs the analysis (`analyze_logs`) and the
simulator's seed sweeps. Backends:

- jobs = 1, no scheduler: in this process, one item after another (no start-up cost);
- jobs > 1: a process pool (forkserver: safe beside the progress bar's thread, cheap per worker: the
  server imports the work's module once, so workers start without importing it);
- scheduler = 'tcp://HOST:8786': the workers of a Dask cluster, through dask.distributed's
  concurrent.futures interface (`Client.get_executor`). dask is imported only then; it is the
  optional extra `soundservo[dask]`, and the workers need soundservo installed too. `fn` and the
  items must be picklable (module-level functions, `functools.partial`).

Items travel to the workers in batches (about 8 per worker, at most 64 items), so that thousands of
short logs do not each pay a round trip. A rich progress bar (items done of total) shows on standard
error when it is a terminal.

A stopping signal (SIGINT, SIGTERM, SIGHUP: `soundservo.signals`), to this process or to a worker,
stops every item in progress (each ends as its own run would: `Outcome.stopped`) and starts no new
one; `map_logs` then raises `SweepStopped`, which carries every item's outcome.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import io
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Generic, TypeVar

from soundservo import signals
from soundservo.analysis.metrics import METRICS, Thresholds, compute_metrics, load_log
from soundservo.errors import BadInput, SoundservoError
from soundservo.signals import Stopped

__all__ = [
    "TABLE_COLUMNS",
    "AnalysisReport",
    "LogRow",
    "MetricSummary",
    "Outcome",
    "SweepStopped",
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
    "resolve_group_by",
]

T = TypeVar("T")
R = TypeVar("R")


NOT_STARTED = "not started"


@dataclass(frozen=True)
class Outcome(Generic[R]):
    """The result of one item: `value`, or `error` (one line) and whether it was bad input.

    `stopped`: a signal stopped the sweep: the signal's name (SIGINT, ...) for an item it cut short,
    `NOT_STARTED` for one it never began; `error` then says what the item kept.
    """

    item: Any
    value: R | None = None
    error: str | None = None
    bad_input: bool = False
    stopped: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class SweepStopped(Stopped):
    """A signal stopped `map_logs`: every item's outcome, in input order (finished, cut, not started)."""

    def __init__(self, signum: int, outcomes: list[Outcome[Any]]) -> None:
        super().__init__(signum)
        self.outcomes = outcomes


class _Stop:
    """This process's stop request (a signal here, or the pool's stop event for a worker)."""

    signum: int | None = None
    busy = False  # a worker is running an item (a signal then stops it; between items it is only noted)
    event: Any = None  # a worker's: the multiprocessing Event the whole pool shares
    number: Any = None  # and the signal's number, shared


def _stop_requested() -> bool:
    return _Stop.signum is not None or (_Stop.event is not None and _Stop.event.is_set())


def _request_stop(signum: int) -> None:
    """Stop this process's later items, and the other workers' (the pool's event)."""
    _Stop.signum = signum
    if _Stop.event is not None:
        _Stop.number.value = signum
        _Stop.event.set()


def _noted(signum: int) -> bool:
    """A worker's signal handler, first: note the stop; raise Stopped (False) only inside an item, once."""
    first = _Stop.signum is None
    _Stop.signum = _Stop.signum or signum
    return not (first and _Stop.busy)


def _worker_init(event: Any, number: Any) -> None:
    """A pool worker: a signal stops its item between two writes, as in a command; the pool's stop
    event (the parent was signalled, or another worker) is turned into the same signal here."""
    _Stop.event, _Stop.number = event, number
    signals.install_stopping(quiet=_noted)

    def relay() -> None:
        event.wait()
        if _Stop.signum is None:  # not already stopping on a signal of its own
            os.kill(os.getpid(), number.value or signal.SIGTERM)

    threading.Thread(target=relay, name="sweep-stop", daemon=True).start()


def _call_many(fn: Callable[[Any], R], items: list[Any]) -> list[Outcome[R]]:
    """Several items in one task: one round trip to a worker for many short logs."""
    return [_call(fn, item) for item in items]


def _batches(n: int, workers: int) -> list[range]:
    """Consecutive index ranges, ~8 per worker (load balance) and at most 64 items (progress)."""
    size = max(1, min(64, math.ceil(n / (8 * max(1, workers)))))
    return [range(i, min(n, i + size)) for i in range(0, n, size)]


def _call(fn: Callable[[Any], R], item: Any) -> Outcome[R]:
    """Run one item where the work runs (a worker), so that its errors travel back as text."""
    if _stop_requested():
        if _Stop.signum is not None:
            _request_stop(_Stop.signum)  # noted between items: the other workers stop too
        return Outcome(item, error=NOT_STARTED, stopped=NOT_STARTED)
    _Stop.busy = True
    try:
        return Outcome(item, fn(item))
    except Stopped as err:
        _request_stop(err.signum)
        return Outcome(item, error=f"stopped by {err.name}: {_kept()}", stopped=err.name)
    except SoundservoError as err:
        return Outcome(item, error=str(err), bad_input=isinstance(err, BadInput))
    except Exception as err:  # a bug on one log must not lose the other thousand
        return Outcome(item, error=f"{item}: internal error: {type(err).__name__}: {err}")
    finally:
        _Stop.busy = False


def _kept() -> str:
    """What the item that was just stopped kept (its log's ending), in this process."""
    from soundservo.log.writer import take_endings

    return "; ".join(e.describe() for e in take_endings()) or "no log written"


@contextmanager
def _executor(
    jobs: int, scheduler: str | None, timeout: float, preload: str | None = None
) -> Iterator[tuple[cf.Executor, int, Callable[[int], None]]]:
    """An executor, its number of workers (a Dask cluster's at connection time) and a function that
    stops its workers' items on a signal (the signal's number)."""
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
            workers = len(client.scheduler_info().get("workers", {})) or 8  # none yet: assume a few
            # pure=False: the same log twice is analysed twice; a signal cancels what has not begun
            yield client.get_executor(pure=False), workers, lambda signum: None
        finally:
            client.close()
        return
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if preload and preload != "__main__" and "forkserver" in methods:
        # the fork server imports the work's module once; each worker then starts without importing
        ctx.set_forkserver_preload([preload])  # type: ignore[attr-defined]
    event, number = ctx.Event(), ctx.Value("i", 0)

    def stop(signum: int) -> None:  # every worker stops its item and starts no other
        number.value = signum
        event.set()

    pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init, initargs=(event, number))
    with pool:
        yield pool, jobs, stop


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
    _Stop.signum = None
    try:
        with _bar(len(items), show and len(items) > 0, label) as advance:
            if scheduler is None and jobs <= 1:
                for i, item in enumerate(items):
                    results[i] = _call(fn, item)
                    advance()
            else:
                _map_pool(fn, items, results, advance, jobs, scheduler, connect_timeout)
    except Stopped as err:
        _request_stop(err.signum)
    stopped = next((o.stopped for o in results if o is not None and o.stopped not in (None, NOT_STARTED)), None)
    if _Stop.signum is not None or stopped is not None:
        signum = _Stop.signum or getattr(signal, stopped or "SIGTERM")
        _Stop.signum = None
        done = [r or Outcome(items[i], error=NOT_STARTED, stopped=NOT_STARTED) for i, r in enumerate(results)]
        raise SweepStopped(signum, done)
    return [r for r in results if r is not None]


def _map_pool(
    fn: Callable[[T], R],
    items: Sequence[T],
    results: list[Outcome[R] | None],
    advance: Callable[[], None],
    jobs: int,
    scheduler: str | None,
    connect_timeout: float,
) -> None:
    """map_logs on a process pool or a Dask cluster, filling `results`; on a signal here, the items in
    progress are stopped (and waited for: each closes its log) and those not begun are not started."""
    module = getattr(getattr(fn, "func", fn), "__module__", None)
    with _executor(jobs, scheduler, connect_timeout, module) as (ex, workers, stop):
        batches = _batches(len(items), workers)
        futures = {ex.submit(_call_many, fn, [items[i] for i in b]): b for b in batches}

        def collect(fut: cf.Future[list[Outcome[R]]]) -> None:
            if fut.cancelled():
                return
            for i, outcome in zip(futures[fut], fut.result(), strict=True):
                results[i] = outcome
                advance()

        try:
            for fut in cf.as_completed(futures):
                collect(fut)
        except BaseException as err:
            for fut in futures:
                fut.cancel()
            if isinstance(err, Stopped):
                stop(err.signum)
            if scheduler is None:  # the workers stop at their next message: wait for their outcomes
                done, _ = cf.wait(futures)
                for fut in done:
                    with contextlib.suppress(Exception):
                        collect(fut)
            raise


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


# the metrics a terminal table shows, in this order; CSV and JSON have every metric
TABLE_COLUMNS = (
    "success", "converge_time_s", "final_error_deg", "steady_error_deg", "lag_max_deg", "track_median_us",
    "track_outlier_rate", "best_peak_median_us", "best_peak_outlier_rate", "label_swaps", "windows",
    "peaks_per_window", "measured_fraction", "predicted_fraction", "effort_omega_deg", "path_length_m",
)  # fmt: skip
# the few a one-line-per-log summary of many logs shows: short header, metric
SUMMARY_COLUMNS = (
    ("ok", "success"), ("conv s", "converge_time_s"), ("final deg", "final_error_deg"),
    ("track us", "track_median_us"), ("outliers", "track_outlier_rate"),
)  # fmt: skip
_LOG_COLUMN = 14  # widest a log's column may be in the metrics-by-logs table (its name folds)


def _fmt(v: Any, metric: str = "") -> str:
    if v is None:
        return "-"
    if metric == "success":
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def _label(metric: str) -> tuple[str, str]:
    """('converge time', 's'): the metric's name without its unit suffix, and the unit."""
    unit = METRICS[metric][0]
    bare = metric.removesuffix(f"_{unit}") if unit else metric
    return bare.replace("_", " "), unit


def _log_names(rows: Sequence[LogRow]) -> tuple[str, list[str]]:
    """The logs' names without the prefix they share (cut at a '-', '_' or '.'), and that prefix:
    ('sim-paper-a-', ['seed000', 'seed001']); a truncated log says '(cut)'."""
    stems = [Path(r.log).stem for r in rows]
    common = min(stems, key=len) if len(stems) > 1 else ""  # then cut to the characters all names start with
    for i, chars in enumerate(zip(*stems, strict=False)):
        if len(set(chars)) > 1:
            common = common[:i]
            break
    cut = max(common.rfind(c) for c in "-_.") + 1
    prefix = common[:cut] if all(len(s) > cut for s in stems) else ""
    return prefix, [s[len(prefix) :] + (" (cut)" if r.truncated else "") for s, r in zip(stems, rows, strict=True)]


def _by_logs_width(rows: Sequence[LogRow], names: Sequence[str], metrics: Sequence[str]) -> int:
    """Characters the metrics-by-logs table needs: label and unit, then a column per log (padding 1+1)."""
    label = max(len(_label(m)[0]) for m in metrics)
    unit = max(4, *(len(_label(m)[1]) for m in metrics))
    cells = [max(min(len(n), _LOG_COLUMN), *(len(_fmt(r.values[m], m)) for m in metrics))
             for n, r in zip(names, rows, strict=True)]  # fmt: skip
    return label + unit + sum(cells) + 2 * (2 + len(cells)) + 2


def render_table(report: AnalysisReport, console: Any, by: Sequence[str] = ()) -> None:
    """Print the logs' metrics laid out for the console's width, then, for several logs, the mean
    and spread of each metric (per group of `by` values).

    Few logs: a metric per row and a log per column. Too many for the width: one line per log with
    the main control and tracking metrics (the full rows are in --format csv or json).
    """
    from rich import box
    from rich.table import Table

    rows = report.rows
    metrics = [c for c in TABLE_COLUMNS if any(r.values[c] is not None for r in rows)] or ["windows"]
    prefix, names = _log_names(rows)
    logs = f"{len(rows)} log{'s' * (len(rows) != 1)}" + (f" {prefix}*" if prefix else "")
    title = f"{logs}, '-': not in the log (the json format says why)"
    if _by_logs_width(rows, names, metrics) <= console.width:
        table = Table(title=title, box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left")
        table.add_column("metric", no_wrap=True)
        table.add_column("unit", no_wrap=True)
        for name in names:
            table.add_column(name, justify="right", overflow="fold", max_width=_LOG_COLUMN)
        for m in metrics:
            table.add_row(*_label(m), *(_fmt(r.values[m], m) for r in rows))
    else:
        table = Table(title=title, box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left")
        table.add_column("log", overflow="fold", ratio=1)
        shown = [(h, m) for h, m in SUMMARY_COLUMNS if any(r.values[m] is not None for r in rows)]
        for header, _ in shown:
            table.add_column(header, justify="right", no_wrap=True)
        for name, r in zip(names, rows, strict=True):
            table.add_row(name, *(_fmt(r.values[m], m) for _, m in shown))
    console.print(table)
    if len(rows) < 2:
        return
    for key, sums in aggregate(rows, by).items():
        where = ", ".join(f"{k} = {v}" for k, v in zip(by, key, strict=True)) or "all logs"
        st = Table(title=f"Mean and spread over {where}", box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left")
        for c in ("metric", "unit", "logs", "mean", "std", "min", "max"):
            st.add_column(c, justify="left" if c in ("metric", "unit") else "right", no_wrap=True)
        for sm in sorted(sums, key=lambda x: TABLE_COLUMNS.index(x.metric) if x.metric in TABLE_COLUMNS else 0):
            if sm.metric in TABLE_COLUMNS:
                spread = (_fmt(x) for x in (sm.mean, sm.std, sm.min, sm.max))
                st.add_row(*_label(sm.metric), str(sm.n), *spread)
        console.print(st)


def resolve_group_by(rows: Sequence[LogRow], names: Sequence[str]) -> list[str]:
    """Each group-by name as the logs spell it: 'tdoa.pooling' is also 'sim.tdoa.pooling' in a sim log.

    Raises:
        BadInput: a name that no log has (the message lists the names that exist), or that is ambiguous.
    """
    import difflib

    have = sorted({k for r in rows for k in r.parameters})
    out = []
    for name in names:
        if name in have:
            out.append(name)
            continue
        hits = [k for k in have if k.endswith(f".{name}")]
        if len(hits) == 1:
            out.append(hits[0])
            continue
        if hits:
            raise BadInput(f"{name}: ambiguous in these logs, say which: {', '.join(hits)}")
        near = difflib.get_close_matches(name, have, n=6, cutoff=0.5) or have[:6]
        more = f" (and {len(have) - len(near)} more: the json format lists them)" if len(have) > len(near) else ""
        listed = ", ".join(near) if near else "none"
        raise BadInput(f"{name}: no such parameter in these logs; they have {listed}{more}")
    return out


def default_jobs() -> int:
    """The number of cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
