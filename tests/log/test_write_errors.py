"""A file the log cannot be written to (a full disk) ends the run with the log's own error, raised by
the next write or by close, also when it is the timer thread's flush that met it; the log is kept as
a partial one, readable up to what reached the disk.

The disk is a wrapper around the real `.part` file that raises ENOSPC from the moment the test
chooses; the writer's clock is the test's, so that a flush comes due when the test says, not when
the wall clock does. The tests wait on events (the flush done, the error met), never on time.
"""

from __future__ import annotations

import errno
import threading

import pytest

import soundservo.log.writer as writer_module
from soundservo.log.errors import LogWriteFailure
from soundservo.log.reader import LogReader
from soundservo.log.records import CmdVel, Message
from soundservo.log.writer import LogWriter

HANG = 60  # s: only catches a hang
FULL = r"cannot write \(No space left on device\)"


class _Disk:
    """The `.part` file, full from the moment `full` is set (for the thread named `only`, if given)."""

    def __init__(self, file, only: str | None = None) -> None:
        self._file = file
        self.only = only
        self.full = threading.Event()
        self.flushed = threading.Event()  # a flush reached the disk
        self.met = threading.Event()  # the full disk was met
        self.met_by: str | None = None
        self.writes_fail = True  # False: only flushes (the bytes wait in the file's buffer)

    def _check(self) -> None:
        me = threading.current_thread().name
        if self.full.is_set() and (self.only is None or self.only == me):
            self.met_by = me
            self.met.set()
            raise OSError(errno.ENOSPC, "No space left on device")

    def write(self, data: bytes) -> int:
        if self.writes_fail:
            self._check()
        return self._file.write(data)

    def flush(self) -> None:
        self._check()
        self._file.flush()
        self.flushed.set()

    def close(self) -> None:
        if self.full.is_set():
            self._file.close()  # the real file is closed, and the buffered bytes are lost
            raise OSError(errno.ENOSPC, "No space left on device")
        self._file.close()


class _Clock:
    """The writer's monotonic clock, moved on by the test."""

    now = 0.0

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def disk(monkeypatch):
    """The disks of the writers opened in the test (the last one: disks[-1]), their clock, the thread
    errors that reached threading's excepthook (a traceback on standard error)."""
    disks: list[_Disk] = []
    real = LogWriter._open_partial

    def open_on_disk(self, path, overwrite):
        disks.append(_Disk(real(self, path, overwrite), only="mcap-flush"))
        return disks[-1]

    clock = _Clock()
    monkeypatch.setattr(LogWriter, "_open_partial", open_on_disk)
    monkeypatch.setattr(writer_module, "time", clock)
    monkeypatch.setattr(writer_module, "_FLUSH_PERIOD_S", 0.01)  # the flusher looks often; the clock says when
    uncaught: list[threading.ExceptHookArgs] = []
    monkeypatch.setattr(threading, "excepthook", uncaught.append)
    return disks, clock, uncaught


def _cmd(i: int) -> Message:
    return Message("/cmd_vel", i * 1_000_000, CmdVel(0.1 * i, 0.0))


def _flusher_meets_a_full_disk(path, disk) -> tuple[LogWriter, _Disk]:
    """Three messages flushed by the timer, then a fourth whose timed flush meets the full disk."""
    disks, clock, _ = disk
    w = LogWriter(path)
    d = disks[-1]
    for i in range(3):
        w.write(_cmd(i))
    clock.now += 1.0  # a flush is due: the timer thread does it (no write comes)
    assert d.flushed.wait(HANG)
    d.full.set()
    w.write(_cmd(3))  # the clock stands still: this write does not flush
    clock.now += 1.0
    assert d.met.wait(HANG) and d.met_by == "mcap-flush"
    w._flusher.join(HANG)  # the flusher stopped at the error
    assert not w._flusher.is_alive()
    return w, d


def test_a_full_disk_met_by_the_flusher_is_raised_by_the_next_write(tmp_path, disk):
    _, _, uncaught = disk
    path = tmp_path / "run.mcap"
    w, _ = _flusher_meets_a_full_disk(path, disk)
    with pytest.raises(LogWriteFailure, match=f"^{path}: {FULL}$"):
        w.write(_cmd(4))
    with pytest.raises(LogWriteFailure, match=FULL):  # and by every later one: the file is written no further
        w.write_metadata({"a": "b"})
    w.close(keep=True, cut=True)  # as __exit__ after the error: it was said once, close does not repeat it
    assert not uncaught  # no traceback from the thread
    assert not list(tmp_path.glob("*.part"))
    reader = LogReader(path)
    assert [m.record.u for m in reader] == pytest.approx([0.0, 0.1, 0.2]) and reader.truncated


def test_a_full_disk_met_by_the_flusher_is_raised_by_close(tmp_path, disk):
    _, _, uncaught = disk
    path = tmp_path / "run.mcap"
    w, _ = _flusher_meets_a_full_disk(path, disk)
    with pytest.raises(LogWriteFailure, match=f"^{path}: {FULL}$"):
        w.__exit__(None, None, None)  # the run ended without writing again
    assert not uncaught
    ending = writer_module.take_endings()[-1]
    assert ending.kept == path and not ending.complete  # a partial log: its summary was never written
    assert len(list(LogReader(path))) == 3


def test_a_full_disk_met_by_a_write_is_the_log_s_error(tmp_path, disk):
    disks, clock, _ = disk
    path = tmp_path / "run.mcap"
    with pytest.raises(LogWriteFailure, match=f"^{path}: {FULL}$"), LogWriter(path) as w:
        disks[-1].only = None  # the main thread meets it too
        w.write(_cmd(0))
        disks[-1].full.set()
        clock.now += 1.0  # this write's flush is due
        w.write(_cmd(1))
    assert disks[-1].met_by == threading.current_thread().name
    assert writer_module.take_endings()[-1].complete is False


def test_a_full_disk_at_the_cli_is_one_error_line_and_the_partial_log(run_cli, peaks_log, tmp_path, monkeypatch):
    real = LogWriter._open_partial
    out = tmp_path / "run.mcap"

    def full_at_the_first_flush(self, path, overwrite):
        d = _Disk(real(self, path, overwrite))
        d.writes_fail = False  # the header and the metadata wait in its buffer: its first flush fails
        d.full.set()
        return d

    monkeypatch.setattr(LogWriter, "_open_partial", full_at_the_first_flush)
    res = run_cli("servo", peaks_log, "--robot", "none", "--desired", "0", "-o", out)
    lines = res.stderr.splitlines()
    assert res.exit_code == 1, res.stderr  # a run-time failure, not bad input
    assert lines[0] == f"Error: {out}: cannot write (No space left on device)", res.stderr
    assert len(lines) == 2 and lines[1].startswith("Info: cut short: partial log ("), res.stderr
    assert not list(tmp_path.glob("*.part"))
