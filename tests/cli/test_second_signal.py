"""The first cause of a run's end wins: a second signal during the ending (the final close of a log,
after an error or a first signal) is ignored, so no `.part` is left and the exit status is the first
cause's; and an in-process run leaves the writers its caller holds open alone.

The signals are real: a child process sends them to itself at the moment chosen (inside the MCAP
writer's own code, in the close or in a message), as a user's second Ctrl-C would land there.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from soundservo.log.reader import LogReader
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks
from soundservo.log.writer import LogWriter, take_endings
from soundservo.signals import deferred, enter, ignored, leave

ROOT = Path(__file__).resolve().parents[2]
HANG = 120  # s: only catches a hang
A = 0.31 / 343
CONTRACT = re.compile(r"^(Error|Warning|Info): ")

# The child: `soundservo servo` on a peaks log, with real signals sent to itself from inside the MCAP
# writer (argv: the moment, the signals). `abandon`: the view fails after the output was opened and
# before its `with` (the writer is closed by the command line's final close, where the signal lands).
CHILD = """
import os, signal, sys
from soundservo.errors import RunFailure
from soundservo.log import _mcap
import soundservo.cli.servo as servo
from soundservo.cli.main import main

moment, *names = sys.argv[1].split(",")
signums = [getattr(signal, n) for n in names]
kill = lambda *which: [os.kill(os.getpid(), s) for s in which]
finish, add = _mcap.McapWriter.finish, _mcap.McapWriter.add_message
calls = []

def finish_with(self, *a, **k):
    kill(*signums)  # the handler runs here, inside the close
    return finish(self, *a, **k)

def add_with(self, *a, **k):
    calls.append(1)
    if len(calls) == 5:  # the run's fifth message: inside a write's critical section
        kill(*(signums[:1] if moment == "write-then-close" else signums))
    return add(self, *a, **k)

if moment == "abandon":
    _mcap.McapWriter.finish = finish_with
    servo.open_view = lambda writer, *a, **k: (_ for _ in ()).throw(RunFailure("the view failed"))
elif moment == "write-then-close":
    _mcap.McapWriter.add_message = add_with
    _mcap.McapWriter.finish = lambda self, *a, **k: (kill(*signums[1:]), finish(self, *a, **k))[1]
else:
    _mcap.McapWriter.add_message = add_with
sys.argv = ["soundservo", *sys.argv[2:]]
main()
"""


@pytest.fixture
def logs(tmp_path):
    peaks, init = tmp_path / "peaks.mcap", tmp_path / "init.mcap"
    with LogWriter(peaks) as w:
        for i in range(1, 200):
            t = i * 53_333_333
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4, -2e-4], [0.9, 0.3], A)))
    with LogWriter(init) as w:
        w.write(Message("/tdoa/init", 0, TdoaInit(0, [3e-4], [1.0], [0.0], 40)))
    return peaks, init


def _child(tmp_path: Path, logs, moment: str, *signums: signal.Signals) -> tuple[int, str, Path]:
    peaks, init = logs
    out = tmp_path / "out" / "run.mcap"
    how = ",".join([moment, *(s.name for s in signums)])
    args = ["servo", peaks, "--robot", "none", "--init", init, "--desired", "0", "-o", out]
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, how, *map(str, args)], cwd=ROOT, capture_output=True, timeout=HANG
    )
    err = proc.stderr.decode()
    assert all(CONTRACT.match(line) for line in err.splitlines()), err  # standard error keeps to the contract
    return proc.returncode, err, out


def _parts(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.part"))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_a_signal_during_the_final_close_after_an_error_leaves_no_part(tmp_path, logs, sig):
    status, err, out = _child(tmp_path, logs, "abandon", sig)
    assert status == 1, err  # the error's status: the signal came while the run was ending
    assert err.splitlines()[0] == "Error: the view failed", err
    assert not _parts(tmp_path) and not out.exists() and not out.parent.exists(), err  # nothing of its own


def test_a_second_signal_while_the_first_one_s_ending_closes_the_log_is_ignored(tmp_path, logs):
    status, err, out = _child(tmp_path, logs, "write-then-close", signal.SIGINT, signal.SIGTERM)
    assert status == 130, err  # SIGINT's: the SIGTERM during the close is ignored
    assert err.strip().splitlines()[-1].startswith("Info: stopped by SIGINT: partial log ("), err
    assert not _parts(tmp_path) and not LogReader(out).truncated


def test_a_second_different_signal_in_the_same_critical_section_is_ignored(tmp_path, logs):
    status, err, out = _child(tmp_path, logs, "write", signal.SIGINT, signal.SIGTERM)
    assert status == 130, err
    assert err.strip().splitlines()[-1].startswith("Info: stopped by SIGINT: "), err
    assert not _parts(tmp_path) and (not out.exists() or not LogReader(out).truncated)


class _Stop(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def test_the_first_signal_wins_and_the_later_ones_are_noted():
    with deferred(signal.SIGUSR1, lambda: _Stop(signal.SIGUSR1)), deferred(
        signal.SIGUSR2, lambda: _Stop(signal.SIGUSR2)
    ):
        with pytest.raises(_Stop) as stop:
            enter()
            try:
                signal.raise_signal(signal.SIGUSR1)  # held: the section goes on
                signal.raise_signal(signal.SIGUSR2)  # a second one, different: ignored
            finally:
                leave()
        assert stop.value.signum == signal.SIGUSR1
        signal.raise_signal(signal.SIGUSR2)  # after the first was raised too: the run is ending
        assert ignored() == [signal.SIGUSR2, signal.SIGUSR2]
    with deferred(signal.SIGUSR1, lambda: _Stop(signal.SIGUSR1)), pytest.raises(_Stop):  # handlers anew: fresh
        signal.raise_signal(signal.SIGUSR1)


def test_an_in_process_run_leaves_its_caller_s_open_writer_alone(run_cli, tmp_path, peaks_log):
    held = tmp_path / "notebook.mcap"
    with LogWriter(held) as w:
        w.write(Message("/cmd_vel", 1, CmdVel(0.1, 0.0)))
        res = run_cli("init-cluster", peaks_log, "-o", tmp_path / "init.mcap")
        assert res.exit_code == 0, res.stderr
        res = run_cli("init-cluster", peaks_log, "--sources", "9", "-o", tmp_path / "bad.mcap")
        assert res.exit_code == 2, res.stderr  # a failed run's ending spares it too
        w.write(Message("/cmd_vel", 2, CmdVel(0.2, 0.0)))
    assert [m.record.u for m in LogReader(held)] == [0.1, 0.2]
    (ending,) = take_endings()
    assert ending.kept == held and ending.complete
