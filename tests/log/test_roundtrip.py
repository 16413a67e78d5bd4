"""Every record type survives a file and a stream, and the file is what MCAP tools expect."""

from __future__ import annotations

import io

import pytest
from mcap.reader import make_reader

from soundservo.log.reader import LogReader
from soundservo.log.writer import LogWriter
from tests.conftest import assert_same


def _write_file(path, messages, **meta):
    with LogWriter(path) as w:
        w.write_metadata({"stage": "test", "parameters": meta})
        for m in messages:
            w.write(m)


def test_file_roundtrip(tmp_path, messages):
    path = tmp_path / "all.mcap"
    _write_file(path, messages, a=1)
    with LogReader(path) as r:
        got = list(r)
    assert len(got) == len(messages)
    for a, b in zip(messages, got, strict=True):
        assert_same(a, b)
    assert not r.truncated
    assert r.metadata == [("soundservo", {"stage": "test", "parameters": '{"a": 1}'})]


def test_stream_roundtrip(messages):
    buf = io.BytesIO()
    with LogWriter(buf) as w:  # a binary stream that is not a file path -> stream mode
        assert w.streaming
        for m in messages:
            w.write(m)
        data = buf.getvalue()
    got = list(LogReader(io.BytesIO(data)))
    for a, b in zip(messages, got, strict=True):
        assert_same(a, b)


def test_file_is_chunked_zstd_ros2(tmp_path, messages):
    path = tmp_path / "x.mcap"
    _write_file(path, messages)
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert summary.statistics.message_count == len(messages)


def test_topic_and_time_window(tmp_path, messages):
    path = tmp_path / "x.mcap"
    _write_file(path, messages)
    got = list(LogReader(path, topics={"/track", "/odom"}, start=2_050_000_000, end=2_100_000_000))
    assert [(m.topic, m.log_time) for m in got] == [("/track", 2_050_000_000), ("/track", 2_060_000_000)]


def test_refuses_to_overwrite(tmp_path, messages):
    path = tmp_path / "x.mcap"
    _write_file(path, messages)
    from soundservo.log.errors import LogExistsError

    with pytest.raises(LogExistsError, match="exists"):
        LogWriter(path)
    LogWriter(path, overwrite=True).close()


def test_a_quiet_file_is_on_disk_within_a_second(tmp_path, messages):
    """A crash after a quiet spell loses nothing written before it: the timer closes the open chunk.

    Waits on the file's content (not a fixed sleep), so a loaded machine only makes it slower."""
    import time

    from soundservo.log.errors import LogError

    path = tmp_path / "open.mcap"
    w = LogWriter(path)
    try:
        for m in messages[:3]:
            w.write(m)
        assert not path.exists() and w.partial.parent == tmp_path  # written beside the target
        deadline, got = time.monotonic() + 60, []
        while len(got) < 3 and time.monotonic() < deadline:  # no more writes: only the timer can close it
            time.sleep(0.1)
            reader = LogReader(w.partial)  # the writer is still open: this is what a crash would leave
            try:
                got = list(reader)
            except LogError:  # nothing on disk yet
                continue
        assert reader.truncated and [m.topic for m in got] == [m.topic for m in messages[:3]]
    finally:
        w.close()
    assert path.exists() and not w.partial.exists()


def _log_with(path, messages, n):
    with LogWriter(path, overwrite=True) as w:
        for m in messages[:n]:
            w.write(m)


def test_a_failed_run_never_half_replaces_a_good_log(tmp_path, messages):
    from soundservo.errors import BadInput, RunFailure

    path = tmp_path / "good.mcap"
    _log_with(path, messages, 5)
    good = path.read_bytes()
    # bad input found after copying the input through (an init that fails at its end): the old log stays
    with pytest.raises(BadInput), LogWriter(path, overwrite=True) as w:
        w.write(messages[0], copied=True)
        raise BadInput("x: too few windows")
    assert path.read_bytes() == good and list(tmp_path.iterdir()) == [path]
    # a run-time failure before any message: nothing to keep, the old log stays
    with pytest.raises(RunFailure), LogWriter(path, overwrite=True):
        raise RunFailure("robot lost before the first window")
    assert path.read_bytes() == good and list(tmp_path.iterdir()) == [path]
    # a failure after writing data of its own: the log up to there is the evidence, whole and indexed,
    # beside the complete log (never over it), or at the target when nothing was there
    cut = tmp_path / "good.interrupted.mcap"
    for error in (RunFailure("robot lost"), BadInput("bad message in mid-run"), KeyboardInterrupt()):
        for where in (cut, path):
            with pytest.raises(type(error)), LogWriter(path, overwrite=True) as w:
                w.write(messages[0], copied=True)
                w.write(messages[1])
                raise error
            reader = LogReader(where)
            assert [m.topic for m in reader] == [m.topic for m in messages[:2]] and not reader.truncated
            if where == cut:
                assert path.read_bytes() == good and set(tmp_path.iterdir()) == {path, cut}
                path.unlink()
            else:
                assert set(tmp_path.iterdir()) == {path, cut}
        cut.unlink()
        path.write_bytes(good)


def test_a_refused_run_leaves_no_file_and_no_folder(tmp_path, messages):
    from soundservo.errors import BadInput

    target = tmp_path / "new" / "deeper" / "x.mcap"
    with pytest.raises(BadInput), LogWriter(target) as w:
        w.write(messages[0], copied=True)
        raise BadInput("bad option")
    assert list(tmp_path.iterdir()) == []
    # and the same target can be written afterwards without --overwrite
    _log_with(target, messages, 1)
    assert [m.topic for m in LogReader(target)] == [messages[0].topic]


def test_the_log_gets_the_usual_file_mode(tmp_path, messages):
    import os
    import stat

    path = tmp_path / "m.mcap"
    _log_with(path, messages, 1)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_a_track_without_a_tdoa_or_a_goal_has_no_error_and_no_warning() -> None:
    """TdoaTrack's error is tdoa - desired: NaN where either is missing (inf - inf, NaN), a number
    elsewhere, and no RuntimeWarning for the missing ones (a lost track is normal, not a fault)."""
    import warnings

    import numpy as np

    from soundservo.log.records import TdoaTrack

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        track = TdoaTrack(0, [np.inf, np.nan, 2e-4], [False, False, True], [np.inf, 1e-4, 1e-4])
    assert np.isnan(track.error[:2]).all() and track.error[2] == pytest.approx(1e-4)
