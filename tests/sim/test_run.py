"""`run_to_writer`'s progress callback (what moves `soundservo sim`'s bar) and the bar's unit."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import pytest
from rich.console import Console

from soundservo.cli.progress import Progress
from soundservo.log.writer import LogWriter
from soundservo.sim.run import SimJob, run_to_writer

SCENARIO = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "paper-a.toml"


def test_progress_moves_every_tenth_of_a_simulated_second(tmp_path):
    calls: list[tuple[float, float]] = []
    job = SimJob(str(SCENARIO), str(tmp_path / "s.mcap"), duration=1.0)
    with LogWriter(job.output) as writer:
        summary = run_to_writer(job, writer, progress=lambda t, total: calls.append((t, total)))
    done = [t for t, _ in calls]
    assert {total for _, total in calls} == {1.0}
    assert done == sorted(done) and 9 <= len(done) <= 12  # about ten calls per simulated second
    assert all(b - a >= 0.1 - 1e-9 for a, b in itertools.pairwise(done[:-1]))  # the last one: the end
    assert done[0] < 0.25 and done[-1] == pytest.approx(summary["simulated_s"]) and done[-1] > 0.9


def test_the_bar_counts_seconds_not_bytes():
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=100)
    with Progress(20.0, enabled=True, label="sim: simulated", unit="s", console=console) as bar:
        bar.update(2.5)
        bar._bar.refresh()  # type: ignore[union-attr]
    assert "2.5/20.0 s" in out.getvalue() and "kB" not in out.getvalue()
