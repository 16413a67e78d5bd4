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
    """A crash after a quiet spell loses nothing written more than about a second before."""
    import time

    path = tmp_path / "open.mcap"
    w = LogWriter(path)
    try:
        for m in messages[:3]:
            w.write(m)
        time.sleep(1.8)  # no more writes: only the timer can close the chunk
        reader = LogReader(path)  # the writer is still open: this is what a crash would leave
        got = list(reader)
        assert reader.truncated and [m.topic for m in got] == [m.topic for m in messages[:3]]
    finally:
        w.close()
