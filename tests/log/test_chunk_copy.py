"""A pass-through copies whole chunks (LogWriter.copy_chunk): the output holds the same messages, in the
same file order when each chunk ends where the stage writes, with a summary, chunk indexes and message
indexes that mcap's own readers (seeking and streaming, CRCs checked) and rosbags read, checked here
record by record against the file's bytes."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.writer import CompressionType
from rosbags.highlevel import AnyReader

from soundservo.cli.runner import AUDIO_CHUNK_SIZE, run_stage_on_logs
from soundservo.log.codec import encode
from soundservo.log.reader import LogReader
from soundservo.log.records import Audio, CmdVel, Message, TdoaPeaks
from soundservo.log.writer import LogWriter
from soundservo.view.tee import ViewTee
from tests.conftest import write_with_mcap

_OP = struct.Struct("<BQ")
A = 0.31 / 343


class _Echo:
    """A stage that answers every /audio message with one /tdoa/peaks message (its own topic)."""

    name = "echo"
    topics = frozenset({"/audio"})
    writes = frozenset({"/tdoa/peaks"})

    def process(self, msg: Message) -> list[Message]:
        n = float(msg.record.samples.shape[0])
        return [Message("/tdoa/peaks", msg.log_time + 1, TdoaPeaks(msg.log_time + 1, [n * 1e-9], [0.5], A))]

    def finish(self) -> list[Message]:
        return []

    def parameters(self) -> dict[str, object]:
        return {}


def _audio(k: int, frames: int, t: int) -> Message:
    samples = (np.arange(frames * 2, dtype=np.int64).reshape(frames, 2) * (k + 3) % 65536 - 32768).astype(np.int16)
    return Message("/audio", t, Audio(t, 48000, samples))


def _input(path: Path, messages: list[Message], chunk_size: int, compression=CompressionType.NONE) -> None:
    """A log written by mcap's own Writer, channels registered on first use (ids in that order)."""
    with open(path, "wb") as f:
        write_with_mcap(f, messages, chunk_size=chunk_size, compression=compression).finish()


def _run(src: Path, dst: Path, *, whole: bool = True) -> LogWriter:
    writer = LogWriter(dst, overwrite=True, compress=False, chunk_size=AUDIO_CHUNK_SIZE)
    with writer:
        if not whole:  # the message-by-message pass-through, as before whole chunks
            writer.copy_chunk = lambda chunk: False  # type: ignore[method-assign]
        run_stage_on_logs(_Echo(), str(src), writer, metadata={"stage": "echo"})
    return writer


def _stored(path: Path) -> list[tuple[str, int, bytes]]:
    with LogReader(path) as r:
        return [(e.topic, e.log_time, e.data) for e in r.entries()]


def _records(data: bytes, start: int, end: int):
    """(opcode, body start, body end) of the records in data[start:end]."""
    o = start
    while o < end:
        op, n = _OP.unpack_from(data, o)
        yield op, o + 9, o + 9 + n
        o += 9 + n


def _check_indexes(path: Path) -> int:
    """Check every chunk index and message index of `path` against its bytes; return the chunks."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics is not None
    seen: dict[int, int] = {}
    for ci in summary.chunk_indexes:
        op, n = _OP.unpack_from(data, ci.chunk_start_offset)
        assert op == Opcode.CHUNK and ci.chunk_length == 9 + n
        body = data[ci.chunk_start_offset + 9 : ci.chunk_start_offset + 9 + n]
        start, end, size, _, clen = struct.unpack_from("<QQQII", body)
        assert (start, end, size) == (ci.message_start_time, ci.message_end_time, ci.uncompressed_size)
        assert body[32 : 32 + clen].decode() == ci.compression
        (length,) = struct.unpack_from("<Q", body, 32 + clen)
        assert length == ci.compressed_size
        records = body[40 + clen : 40 + clen + length]
        if ci.compression == "zstd":
            records = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
        messages = {}
        for op, s, _ in _records(records, 0, len(records)):
            if op == Opcode.MESSAGE:
                channel, _, log_time, _ = struct.unpack_from("<HIQQ", records, s)
                messages[s - 9] = (channel, log_time)
                assert start <= log_time <= end
        indexed = {}
        first = min(ci.message_index_offsets.values())
        assert first == ci.chunk_start_offset + ci.chunk_length
        total = 0
        for channel, at in ci.message_index_offsets.items():
            op, n = _OP.unpack_from(data, at)
            total += 9 + n
            assert op == Opcode.MESSAGE_INDEX and struct.unpack_from("<H", data, at + 9)[0] == channel
            pairs = struct.unpack_from(f"<{n - 6 >> 3}Q", data, at + 15)
            for t, offset in zip(pairs[::2], pairs[1::2], strict=True):
                indexed[offset] = (channel, t)
        assert total == ci.message_index_length
        assert indexed == messages  # each message of the chunk once, at its offset, with its time
        for channel, _ in messages.values():
            seen[channel] = seen.get(channel, 0) + 1
    stats = summary.statistics
    assert dict(stats.channel_message_counts) == seen and stats.message_count == sum(seen.values())
    assert stats.chunk_count == len(summary.chunk_indexes)
    return len(summary.chunk_indexes)


def _same_per_topic(got: list, want: list) -> None:
    """The same messages on each topic in the same order, and each /audio message before the stage's
    answer to it."""
    for topic in {x[0] for x in got + want}:
        assert [x for x in got if x[0] == topic] == [x for x in want if x[0] == topic], topic
    answered = 0
    for topic, _, _ in got:
        answered += topic == "/audio"
        if topic == "/tdoa/peaks":
            answered -= 1
            assert answered >= 0


def _by_mcap(path: Path, **kw) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in SeekingReader(f, validate_crcs=True).iter_messages(**kw)]


def _streamed(path: Path) -> list[tuple[str, int, bytes]]:
    reader = NonSeekingReader(io.BytesIO(path.read_bytes()), validate_crcs=True)
    return [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]


def test_whole_chunks_give_the_same_log(tmp_path):
    """One 1 s message per chunk (capture's from a file): the same messages in the same file order as
    the message-by-message pass-through, the input's chunks byte for byte in the output."""
    src, whole, each = tmp_path / "a.mcap", tmp_path / "whole.mcap", tmp_path / "each.mcap"
    messages = [_audio(k, 48000, k * 1_000_000_000) for k in range(7)]
    with LogWriter(src, compress=False, chunk_size=AUDIO_CHUNK_SIZE) as w:
        for m in messages:
            w.write(m)
    _check_indexes(src)
    assert (
        _streamed(src) == _stored(src) == _by_mcap(src) == [("/audio", m.log_time, encode(m.record)) for m in messages]
    )
    writer = _run(src, whole)
    assert writer.chunks_copied == 7 and writer.count == 14
    assert _run(src, each, whole=False).chunks_copied == 0
    assert _stored(whole) == _stored(each)
    assert [(t, d) for t, _, d in _stored(whole) if t == "/audio"] == [("/audio", encode(m.record)) for m in messages]
    assert _by_mcap(whole) == _by_mcap(each) and _streamed(whole) == _streamed(each)
    assert _by_mcap(whole, log_time_order=False) == _stored(whole)
    _check_indexes(whole)
    data = whole.read_bytes()
    for op, s, e in _records(src.read_bytes(), 8, src.stat().st_size - 8):
        if op == Opcode.CHUNK:
            assert src.read_bytes()[s - 9 : e] in data  # copied as stored, its CRC too
    with LogReader(whole) as r:
        assert len(list(r.entries())) == 14
        assert r.metadata == [("soundservo", {"stage": "echo"})] and not r.truncated


def test_chunks_of_many_messages_keep_every_index_true(tmp_path):
    """Many 256-sample messages per chunk (a live capture's): each chunk's messages come before the
    stage's answers to them; every index, the statistics and every reader agree."""
    src, whole, each = tmp_path / "a.mcap", tmp_path / "whole.mcap", tmp_path / "each.mcap"
    messages = [_audio(k, 256, k * 5_333_333) for k in range(400)]
    _input(src, messages, chunk_size=20_000)
    assert _run(src, whole).chunks_copied > 10
    _run(src, each, whole=False)
    _same_per_topic(_stored(whole), _stored(each))
    assert _by_mcap(whole) == _by_mcap(each)  # in log-time order the same sequence
    assert _streamed(whole) == _stored(whole)
    assert _check_indexes(whole) > 10
    with AnyReader([whole]) as reader:
        got = sorted((c.topic, t, bytes(raw)) for c, t, raw in reader.messages())
    assert got == sorted(_stored(each))


def test_channel_ids_that_differ_are_copied_message_by_message(tmp_path):
    """A /cmd_vel that first comes after the stage wrote its own topic: its input id (2) is the
    stage's channel here, so the chunks that hold it are passed through message by message."""
    src, whole, each = tmp_path / "a.mcap", tmp_path / "whole.mcap", tmp_path / "each.mcap"
    audio = [_audio(k, 4800, 1 + k * 100_000_000) for k in range(30)]
    messages = [*audio[:15], Message("/cmd_vel", 1_450_000_000, CmdVel(0.1, 0.0)), *audio[15:]]
    _input(src, messages, chunk_size=50_000)
    writer = _run(src, whole)
    _run(src, each, whole=False)
    _same_per_topic(_stored(whole), _stored(each))
    assert _check_indexes(whole) > 1
    assert _by_mcap(whole) == _by_mcap(each) and _streamed(whole) == _stored(whole)
    chunks = sum(op == Opcode.CHUNK for op, _, _ in _records(src.read_bytes(), 8, src.stat().st_size - 8))
    assert 0 < writer.chunks_copied < chunks  # the chunk of the /cmd_vel was not copied


def test_a_view_or_a_stream_gets_every_message_one_by_one(tmp_path):
    src = tmp_path / "a.mcap"
    _input(src, [_audio(k, 4800, k * 100_000_000) for k in range(5)], chunk_size=10_000)
    seen = []

    class _View:
        def offer(self, topic, *args):
            seen.append(topic)

        def close(self):
            pass

    tee = ViewTee(LogWriter(tmp_path / "v.mcap", compress=False), _View())  # type: ignore[arg-type]
    with tee:
        run_stage_on_logs(_Echo(), str(src), tee)
    assert seen.count("/audio") == 5 and tee.writer.chunks_copied == 0
    out = io.BytesIO()
    stream = LogWriter(out)
    with stream:
        run_stage_on_logs(_Echo(), str(src), stream)
    assert stream.chunks_copied == 0 and sorted(_stored(tmp_path / "v.mcap")) == sorted(
        (e.topic, e.log_time, e.data) for e in LogReader(io.BytesIO(out.getvalue())).entries()
    )


def test_a_filtered_reader_offers_no_chunks(tmp_path):
    with pytest.raises(ValueError, match="filter"):
        LogReader(tmp_path / "x.mcap", topics={"/audio"}, on_chunk=lambda chunk: True)


_MESSAGE = st.one_of(
    st.tuples(st.just("/audio"), st.integers(1, 600)),
    st.tuples(st.just("/cmd_vel"), st.just(0)),
    st.tuples(st.just("/tdoa/peaks"), st.just(0)),  # the stage's own topic: that chunk is not copied
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    kinds=st.lists(_MESSAGE, min_size=1, max_size=60).filter(lambda k: any(t == "/audio" for t, _ in k)),
    steps=st.lists(st.integers(0, 3), min_size=60, max_size=60),
    chunk_size=st.sampled_from([1, 300, 3000, 1 << 20]),
    zstd=st.booleans(),
)
def test_any_log_passes_through_the_same(tmp_path, kinds, steps, chunk_size, zstd):
    """Any mix of topics, message sizes, times going back, chunk sizes, zstd or not: the same messages
    per topic in the same order as message by message, each input message before the stage's answer
    to it, and indexes true (zstd chunks are copied compressed)."""
    t, messages = 0, []
    for k, ((topic, frames), step) in enumerate(zip(kinds, steps, strict=False)):
        t = max(0, t + (step - 1) * 1000)
        if topic == "/audio":
            messages.append(_audio(k, frames, t))
        elif topic == "/cmd_vel":
            messages.append(Message(topic, t, CmdVel(0.1 * k, 0.0)))
        else:
            messages.append(Message(topic, t, TdoaPeaks(t, [1e-4], [0.5], A)))
    src, whole, each = tmp_path / "a.mcap", tmp_path / "whole.mcap", tmp_path / "each.mcap"
    _input(src, messages, chunk_size, CompressionType.ZSTD if zstd else CompressionType.NONE)
    _run(src, whole)
    _run(src, each, whole=False)
    got, want = _stored(whole), _stored(each)
    _same_per_topic(got, want)
    assert _by_mcap(whole) == _by_mcap(each) or sorted(_by_mcap(whole)) == sorted(_by_mcap(each))
    with open(whole, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics.message_count == len(want)
    assert _streamed(whole) == got
    _check_indexes(whole)
