"""The reader's own record loop: topic filtering, counts, every chunk compression, records it skips."""

from __future__ import annotations

import io

import pytest
from mcap.writer import CompressionType

from soundservo.log.reader import LogReader
from soundservo.log.writer import LogWriter
from tests.conftest import assert_same, sample_messages, write_with_mcap


def test_topics_not_asked_for_are_counted_not_returned(tmp_path):
    messages = sample_messages()
    path = tmp_path / "all.mcap"
    with LogWriter(path) as w:
        for m in messages:
            w.write(m)
    with LogReader(path, topics={"/track", "/odom"}) as r:
        got = list(r)
    assert [m.topic for m in got] == [m.topic for m in messages if m.topic in ("/track", "/odom")]
    for a, b in zip([m for m in messages if m.topic in ("/track", "/odom")], got, strict=True):
        assert_same(a, b)
    assert r.counts == {t: sum(m.topic == t for m in messages) for t in {m.topic for m in messages}}
    assert not r.truncated and r.bytes_read == path.stat().st_size


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD])
@pytest.mark.parametrize("chunk_size", [200, 1 << 20])
def test_files_of_other_writers_settings(compression, chunk_size):
    """mcap's own Writer, any compression and chunk size (indexes, statistics, summary offsets)."""
    messages = sample_messages()
    buf = io.BytesIO()
    w = write_with_mcap(buf, messages, chunk_size=chunk_size, compression=compression)
    w.add_metadata("soundservo", {"stage": "x"})
    w.finish()
    r = LogReader(io.BytesIO(buf.getvalue()))
    got = list(r)
    assert len(got) == len(messages) and not r.truncated
    for a, b in zip(messages, got, strict=True):
        assert_same(a, b)
    assert r.metadata == [("soundservo", {"stage": "x"})]


def test_a_log_without_its_closing_magic_is_truncated_but_whole(tmp_path):
    messages = sample_messages()
    path = tmp_path / "a.mcap"
    with LogWriter(path) as w:
        for m in messages:
            w.write(m)
    data = path.read_bytes()[:-8]
    r = LogReader(io.BytesIO(data))
    assert len(list(r)) == len(messages) and r.truncated
