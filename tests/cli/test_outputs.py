"""Outputs never destroy a good log: refused runs leave no file, failed runs keep their evidence,
`--overwrite` replaces only on a run that produced something, and binary never goes to a terminal."""

from __future__ import annotations

import os
import pty
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from soundservo.log.reader import LogReader
from soundservo.log.writer import LogWriter

A = 0.31 / 343
SCENARIO = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "paper-a.toml"
SS = [sys.executable, "-m", "soundservo"]


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def test_a_failing_init_with_overwrite_keeps_the_good_log(run_cli, peaks_log, tmp_path):
    good = tmp_path / "existing.mcap"
    assert run_cli("init-cluster", peaks_log, "-o", good).exit_code == 0
    before = good.read_bytes()
    res = run_cli("init-cluster", peaks_log, "--sources", "2", "-o", good, "--overwrite")  # fails at its end
    assert res.exit_code == 2 and res.stderr.splitlines()[-1].startswith("Error:")  # after the clusters' table
    assert good.read_bytes() == before and _files(tmp_path) == {"peaks.mcap", "existing.mcap"}


@pytest.mark.parametrize("case", ["robot-bogus", "max-u-negative", "config-typo", "empty-stdin", "duration-negative"])
def test_refused_runs_leave_nothing_and_can_be_rerun(run_cli, peaks_log, tmp_path, case):
    out = tmp_path / "out" / "run.mcap"  # its folder does not exist yet either
    typo = tmp_path / "typo.toml"
    typo.write_text("[tdoa]\npoolng = 'sum'\n")
    args, stdin = {
        "robot-bogus": (["servo", peaks_log, "--robot", "bogus"], None),
        "max-u-negative": (["servo", peaks_log, "--robot", "sim", "--max-u", "-1"], None),
        "config-typo": (["sim", SCENARIO, "--config", typo, "--duration", "0.2"], None),
        "empty-stdin": (["tdoa", "-"], b""),
        "duration-negative": (["servo", peaks_log, "--robot", "sim", "--duration", "-1"], None),
    }[case]
    res = run_cli(*args, "-o", out, input=stdin)
    assert res.exit_code == 2 and len(res.stderr.splitlines()) == 1 and res.stderr.startswith("Error:")
    assert _files(tmp_path) == {"peaks.mcap", "typo.toml"}  # no log, no .part, no folder
    res = run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "-o", out)  # fixed: no "exists"
    assert res.exit_code == 0, res.stderr


class _LostAtTheEnd:
    """A kinematic robot whose link is reported lost once the run is over (a world that closed)."""

    def __init__(self, robot):
        self._robot = robot
        self.lost = "no SIP for 1.10 s (link timeout 1 s)"

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def __enter__(self):
        self._robot.__enter__()
        return self

    def __exit__(self, *exc):
        return self._robot.__exit__(*exc)


def test_a_link_lost_at_the_end_is_exit_1_with_the_log_kept(run_cli, peaks_log, tmp_path, monkeypatch):
    from soundservo.robot import base

    real = base.open_robot
    monkeypatch.setattr(base, "open_robot", lambda spec, **kw: _LostAtTheEnd(real("sim", **kw)))
    out = tmp_path / "run.mcap"
    res = run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "-o", out)
    assert res.exit_code == 1
    assert res.stderr.splitlines()[-2:] == [
        "Error: robot sim: the link was lost during the run (no SIP for 1.10 s (link timeout 1 s)); log kept",
        f"Info: cut short: partial log (262 messages) kept in {out}",
    ]
    reader = LogReader(out)
    assert sum(m.topic == "/cmd_vel" for m in reader) == 60 and not reader.truncated


def test_a_cut_upstream_keeps_the_run_to_where_it_stopped(run_cli, peaks_log, tmp_path):
    small = tmp_path / "small-chunks.mcap"
    with LogWriter(small, chunk_size=1024) as w:
        for m in LogReader(peaks_log):
            w.write(m)
    data = small.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])  # an upstream stage that died: no summary, a torn record
    out = tmp_path / "run.mcap"
    res = run_cli("servo", cut, "--robot", "sim", "--desired", "0", "-o", out)
    assert res.exit_code == 1 and "upstream stage gone" in res.stderr
    reader = LogReader(out)
    cmds = sum(m.topic == "/cmd_vel" for m in reader)
    assert 0 < cmds < 60 and not reader.truncated  # complete (indexed) to where the input stopped


def test_a_binary_stream_is_not_written_to_a_terminal(tmp_path):
    wav = tmp_path / "in.wav"
    sf.write(wav, np.zeros((4800, 2)), 48000, subtype="PCM_16")
    master, slave = pty.openpty()
    try:
        proc = subprocess.Popen([*SS, "capture", "--wav", str(wav), "-o", "-"], stdout=slave, stderr=subprocess.PIPE)
        os.close(slave)
        _, err = proc.communicate(timeout=60)
        shown = b""
        while select.select([master], [], [], 0)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # the terminal's other end is closed
                break
            if not chunk:
                break
            shown += chunk
    finally:
        os.close(master)
    assert proc.returncode == 2 and shown == b""
    assert err.decode().strip() == (
        "Error: -o -: standard output is a terminal, not a pipe; give -o FILE or pipe it to a stage"
    )
