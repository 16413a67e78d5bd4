"""The executor: results in input order, errors per item, the same rows in-process, in a pool, on Dask."""

from __future__ import annotations

import math
import os
import time

import pytest
from synthetic_logs import write_run

from soundservo.analysis.batch import (
    LogRow,
    aggregate,
    analyze_logs,
    expand_inputs,
    figure_stems,
    map_logs,
    render_csv,
)
from soundservo.errors import BadInput


def _slow_square(x: int) -> int:
    time.sleep(0.02 * (5 - x % 5))  # later items finish first in a pool
    return x * x


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise BadInput(f"item {x}: bad")
    if x == 4:
        raise ZeroDivisionError("boom")
    return x


def _pid(_: int) -> int:
    time.sleep(0.05)
    return os.getpid()


def test_results_come_back_in_input_order():
    items = list(range(10))
    for jobs in (1, 2):
        out = map_logs(_slow_square, items, jobs=jobs, progress=False)
        assert [o.item for o in out] == items and [o.value for o in out] == [x * x for x in items]


def test_a_pool_uses_other_processes():
    pids = {o.value for o in map_logs(_pid, list(range(6)), jobs=2, progress=False)}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


@pytest.mark.parametrize("jobs", [1, 2])
def test_errors_stay_with_their_item(jobs):
    out = map_logs(_fails_on_three, [1, 3, 4, 5], jobs=jobs, progress=False)
    assert [o.ok for o in out] == [True, False, False, True]
    assert out[1].bad_input and out[1].error == "item 3: bad"
    assert not out[2].bad_input and "internal error: ZeroDivisionError: boom" in out[2].error
    assert out[3].value == 5


def test_unreachable_scheduler_is_bad_input():
    pytest.importorskip("distributed")
    with pytest.raises(BadInput, match="cannot reach the Dask scheduler"):
        map_logs(_slow_square, [1], scheduler="tcp://127.0.0.1:1", progress=False, connect_timeout=1.0)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    return [str(write_run(d / f"seed{s}.mcap", s, seconds=4.0, truth=s != 2)) for s in range(4)]


def _rows(report) -> list[tuple]:
    return [(r.log, r.values, r.reasons, r.parameters) for r in report.rows]


def test_pool_and_dask_give_the_rows_of_one_process(logs):
    one = analyze_logs(logs, progress=False)
    assert len(one.rows) == 4 and not one.errors
    assert _rows(analyze_logs(logs, jobs=2, progress=False)) == _rows(one)
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:  # fmt: skip
        on_dask = analyze_logs(logs, scheduler=cluster.scheduler_address, progress=False)
    assert _rows(on_dask) == _rows(one)


def test_directories_expand_to_their_logs(logs, tmp_path):
    folder = os.path.dirname(logs[0])
    assert expand_inputs([folder]) == sorted(logs)
    with pytest.raises(BadInput, match=r"no \.mcap logs"):
        expand_inputs([str(tmp_path)])


def test_figure_stems_are_unique():
    paths = ["x/run.mcap", "y/run.mcap", "y/other.mcap", "z/y/run.mcap"]
    assert figure_stems(paths) == ["x_run", "y_run", "other", "y_run_2"]


def test_aggregate_gives_mean_and_sample_spread():
    rows = [LogRow(f"{i}", {"windows": w, "track_rms_us": None}, {}, {"tdoa.pooling": p})
            for i, (w, p) in enumerate([(10, "max"), (20, "max"), (60, "sum")])]  # fmt: skip
    both = {s.metric: s for s in aggregate(rows)[()]}
    assert both["windows"].n == 3 and both["windows"].mean == 30.0
    assert both["windows"].std == pytest.approx(math.sqrt((400 + 100 + 900) / 2))
    assert "track_rms_us" not in both  # no log has it
    by = aggregate(rows, ["tdoa.pooling"])
    assert {k: v[0].mean for k, v in by.items()} == {("max",): 15.0, ("sum",): 60.0}
    assert by[("sum",)][0].std == 0.0


def test_csv_has_a_header_and_empty_cells(logs):
    text = render_csv(analyze_logs(logs[1:3], progress=False))
    header, *lines = text.splitlines()
    cols = header.split(",")
    assert cols[:3] == ["log", "truncated", "duration_s"] and "sim.seed" in cols
    no_truth = dict(zip(cols, lines[1].split(","), strict=True))
    assert no_truth["track_rms_us"] == "" and no_truth["sim.seed"] == "2" and float(no_truth["windows"]) == 76
