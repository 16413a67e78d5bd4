"""`soundservo analyze`: formats, figures, executors, and exact exit codes on bad input."""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "analysis"))  # the synthetic run generator
from synthetic_logs import write_run


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    write_run(d / "a.mcap", 0, seconds=4.0)
    write_run(d / "b.mcap", 1, seconds=4.0, truth=False)
    write_run(d / "c.mcap", 2, seconds=4.0)
    return d


def _logs(res) -> list[dict]:
    return json.loads(res.stdout)["logs"]


def test_json_rows_with_reasons_and_parameters(run_cli, runs):
    res = run_cli("analyze", "--format", "json", runs)
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    rows = {Path(r["log"]).name: r for r in doc["logs"]}
    assert list(rows) == ["a.mcap", "b.mcap", "c.mcap"]
    assert rows["a.mcap"]["metrics"]["windows"] == 76 and rows["a.mcap"]["parameters"]["sim.seed"] == 0
    assert rows["b.mcap"]["metrics"]["track_rms_us"] is None
    assert "not a simulated log" in rows["b.mcap"]["missing"]["track_rms_us"]
    windows = next(m for g in doc["summary"] for m in g["metrics"] if m["metric"] == "windows")
    assert windows["n"] == 3 and windows["mean"] == 76 and windows["std"] == 0


def test_table_and_csv(run_cli, runs):
    res = run_cli("analyze", runs / "a.mcap", runs / "b.mcap")
    assert res.exit_code == 0
    header = next(line for line in res.stdout.splitlines() if line.strip().startswith("metric"))
    assert header.split() == ["metric", "unit", "a", "b"] and "Mean and spread" in res.stdout
    res = run_cli("analyze", "--format", "csv", runs / "a.mcap", runs / "b.mcap")
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    assert [Path(r["log"]).name for r in rows] == ["a.mcap", "b.mcap"]
    assert rows[1]["converge_time_s"] == "" and rows[0]["converge_time_s"] != ""


def test_group_by_a_parameter(run_cli, runs):
    res = run_cli("analyze", "--format", "json", "--group-by", "sim.truth", runs)
    groups = {json.dumps(g["group"]): g for g in json.loads(res.stdout)["summary"]}
    assert set(groups) == {'{"sim.truth": true}', '{"sim.truth": false}'}


def test_plots_are_written(run_cli, runs, tmp_path):
    res = run_cli("analyze", "--format", "json", "--plots", tmp_path / "plots", runs / "a.mcap")
    assert res.exit_code == 0
    figures = _logs(res)[0]["figures"]
    names = sorted(Path(p).name for p in figures.values())
    assert names == ["a_cmd.png", "a_error.png", "a_path.png", "a_tdoa.png"]
    assert all(Path(p).stat().st_size > 10_000 for p in figures.values())


def test_jobs_and_dask_give_the_same_rows(run_cli, runs):
    one = _logs(run_cli("analyze", "--format", "json", "--jobs", "1", runs))
    two = _logs(run_cli("analyze", "--format", "json", "--jobs", "2", runs))
    assert one == two
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:  # fmt: skip
        res = run_cli("analyze", "--format", "json", "--scheduler", cluster.scheduler_address, runs)
    assert res.exit_code == 0 and _logs(res) == one


def test_a_directory_without_logs_is_bad_input(run_cli, tmp_path):
    (tmp_path / "notes.txt").write_text("no logs here")
    res = run_cli("analyze", tmp_path)
    assert res.exit_code == 2
    assert res.stderr.strip() == f"Error: {tmp_path}: no .mcap logs in this directory"


def test_a_bad_file_is_reported_and_the_others_analysed(run_cli, runs, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_text("topic,count\n")
    missing = tmp_path / "missing.mcap"
    res = run_cli("analyze", "--format", "csv", runs / "a.mcap", bad, runs / "c.mcap", missing)
    assert res.exit_code == 2
    assert res.stderr.splitlines() == [
        f"Error: {bad}: not an MCAP file",
        f"Error: {missing}: cannot read (No such file or directory)",
    ]
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    assert [Path(r["log"]).name for r in rows] == ["a.mcap", "c.mcap"]


def test_unknown_format_is_a_usage_error(run_cli, runs):
    res = run_cli("analyze", "--format", "xml", runs)
    assert res.exit_code == 2 and "Invalid value for '--format'" in res.stderr


def test_a_truncated_log_is_analysed_to_its_end_with_a_warning(run_cli, runs, tmp_path):
    data = write_run(tmp_path / "whole.mcap", 0, seconds=4.0, chunk_size=8192).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = run_cli("analyze", "--format", "json", cut)
    assert res.exit_code == 0
    row = _logs(res)[0]
    assert row["truncated"] and 0 < row["metrics"]["windows"] < 76
    assert res.stderr.startswith(f"Warning: {cut}: cut off") and "analysed up to there" in res.stderr


def _table_lines(res) -> list[str]:
    return [line.rstrip() for line in res.stdout.splitlines()]


def test_the_table_fits_80_columns_with_every_number_whole(run_cli, runs, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    doc = json.loads(run_cli("analyze", "--format", "json", runs).stdout)
    res = run_cli("analyze", runs)
    lines = _table_lines(res)
    assert res.exit_code == 0 and max(len(line) for line in lines) <= 80 and "…" not in res.stdout
    # few logs: a metric per row, a log per column, each row holds the logs' values in full
    success = next(line for line in lines if line.strip().startswith("success")).split()
    assert success == ["success", "yes", "-", "yes"]  # b has no truth: success unknown, not "no"
    converge = next(line for line in lines if line.strip().startswith("converge time")).split()
    logs = {Path(r["log"]).stem: r["metrics"] for r in doc["logs"]}
    assert converge[-3:] == [f"{logs['a']['converge_time_s']:.3g}", "-", f"{logs['c']['converge_time_s']:.3g}"]
    assert logs["a"]["success"] == 1 and logs["b"]["success"] is None


def test_many_logs_get_one_line_each_within_80_columns(run_cli, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    for seed in range(8):
        write_run(tmp_path / f"sim-paper-a-seed{seed:03d}.mcap", seed, seconds=3.0)
    res = run_cli("analyze", tmp_path)
    lines = _table_lines(res)
    assert res.exit_code == 0 and max(len(line) for line in lines) <= 80 and "…" not in res.stdout
    assert "8 logs sim-paper-a-*" in res.stdout  # the shared prefix once, in the title
    per_log = [line.split() for line in lines if line.strip().startswith("seed")]
    assert [r[0] for r in per_log] == [f"seed{s:03d}" for s in range(8)] and {r[1] for r in per_log} <= {"yes", "no"}


def test_group_by_takes_the_stage_name_or_lists_the_names(run_cli, runs):
    res = run_cli("analyze", "--format", "json", "--group-by", "truth", runs)  # = sim.truth in these logs
    assert res.exit_code == 0, res.stderr
    assert {json.dumps(g["group"]) for g in json.loads(res.stdout)["summary"]} == {
        '{"sim.truth": true}',
        '{"sim.truth": false}',
    }
    res = run_cli("analyze", "--group-by", "tdoa.pooling", runs)
    assert res.exit_code == 2 and len(res.stderr.splitlines()) == 1
    assert res.stderr.startswith("Error: --group-by tdoa.pooling: no such parameter") and "sim.seed" in res.stderr


def test_a_log_without_messages_is_reported(run_cli, runs, tmp_path):
    from soundservo.log.writer import LogWriter

    empty = tmp_path / "empty.mcap"
    LogWriter(empty).close()
    res = run_cli("analyze", "--format", "csv", empty, runs / "a.mcap")
    assert res.exit_code == 2
    assert res.stderr.splitlines() == [f"Error: {empty}: holds no messages, nothing to analyse"]
    assert [Path(r["log"]).name for r in csv.DictReader(io.StringIO(res.stdout))] == ["a.mcap"]


def test_it_says_where_the_figures_went(run_cli, runs, tmp_path):
    res = run_cli("analyze", "--plots", tmp_path / "plots", runs / "a.mcap", runs / "b.mcap")
    assert res.exit_code == 0
    n = len(list((tmp_path / "plots").glob("*.png")))
    assert n > 0 and f"{n} figures written in {tmp_path / 'plots'}" in res.stderr
