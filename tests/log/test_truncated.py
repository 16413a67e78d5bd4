"""A log cut anywhere (a crash) is read up to its last whole record, never with an exception: a stream,
a file of zstd chunks, a file of chunks stored as they are (one that carries /audio), and a
pass-through's file of chunks copied whole from its input."""

from __future__ import annotations

import io
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Chunk
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk

from soundservo.cli.runner import run_stage_on_logs
from soundservo.log.errors import LogError
from soundservo.log.reader import LogReader
from soundservo.log.records import Audio, CmdVel, Message, TdoaPeaks
from soundservo.log.writer import LogWriter

N = 120  # /audio messages, each followed by a /cmd_vel one
_OP = struct.Struct("<BQ")


def _write(w: LogWriter) -> None:
    with w:
        for i in range(N):
            w.write(Message("/audio", i * 5_333_333, Audio(i * 5_333_333, 48000, np.full((256, 2), i, np.int16))))
            w.write(Message("/cmd_vel", i * 5_333_333, CmdVel(i / 10, 0.0)))


class _Answer:
    name = "answer"
    topics = frozenset({"/audio"})
    writes = frozenset({"/tdoa/peaks"})

    def process(self, msg: Message) -> list[Message]:
        return [Message("/tdoa/peaks", msg.log_time, TdoaPeaks(msg.log_time, [1e-4], [0.5], 0.31 / 343))]

    def finish(self) -> list[Message]:
        return []

    def parameters(self) -> dict[str, object]:
        return {}


def _log(kind: str) -> bytes:
    if kind == "stream":
        buf = io.BytesIO()
        _write(LogWriter(buf))
        return buf.getvalue()
    with tempfile.TemporaryDirectory() as tmp:
        return _file(kind, Path(tmp))


def _file(kind: str, folder: Path) -> bytes:
    path = folder / "x.mcap"
    small = 4096  # small chunks: many whole records to recover
    if kind == "zstd file":
        _write(LogWriter(path, chunk_size=small))
    elif kind == "file of stored chunks":
        _write(LogWriter(path, chunk_size=small, compress=False))
    else:
        src = folder / "input.mcap"
        _write(LogWriter(src, chunk_size=small, compress=False))
        writer = LogWriter(path, chunk_size=small, compress=False)
        with writer:
            run_stage_on_logs(_Answer(), str(src), writer, metadata={"stage": "answer"})
        assert writer.chunks_copied > 10
    return path.read_bytes()


def _whole_records(data: bytes) -> list[tuple[int, int]]:
    """(end offset, messages in it) of each record of a whole log; a chunk's messages counted by mcap's
    own parser, its CRC checked."""
    out, o = [], 8
    while o < len(data) - 8:
        op, n = _OP.unpack_from(data, o)
        body = data[o + 9 : o + 9 + n]
        o += 9 + n
        if op == Opcode.CHUNK:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
            out.append((o, sum(isinstance(r, McapMessage) for r in breakup_chunk(chunk, validate_crc=True))))
        else:
            out.append((o, int(op == Opcode.MESSAGE)))
    return out


KINDS = ("stream", "zstd file", "file of stored chunks", "pass-through")
LOGS = {kind: _log(kind) for kind in KINDS}
RECORDS = {kind: _whole_records(data) for kind, data in LOGS.items()}
WHOLE = {k: [(e.topic, e.log_time, e.data) for e in LogReader(io.BytesIO(log)).entries()] for k, log in LOGS.items()}


@pytest.mark.parametrize("kind", KINDS)
@given(frac=st.floats(0.0, 1.0))
@settings(max_examples=60, deadline=None)
def test_cut_anywhere(kind, frac):
    """Every message of the records that end before the cut, in order, and no other."""
    data = LOGS[kind]
    cut = int(frac * len(data))
    reader = LogReader(io.BytesIO(data[:cut]))
    try:
        got = [(m.topic, m.log_time, m.data) for m in reader.entries()]
    except LogError as err:  # only a cut inside the magic or header record may refuse the file
        assert cut < RECORDS[kind][0][0], f"cut at {cut} refused: {err}"
        return
    assert got == WHOLE[kind][: sum(n for end, n in RECORDS[kind] if end <= cut)]
    assert reader.truncated == (cut < len(data))


def test_the_logs_hold_every_message():
    for kind in KINDS:
        topics = [t for t, _, _ in WHOLE[kind]]
        assert topics.count("/audio") == topics.count("/cmd_vel") == N, kind
        assert sum(n for _, n in RECORDS[kind]) == len(WHOLE[kind])
    audio = [m.record for m in LogReader(io.BytesIO(LOGS["pass-through"])) if m.topic == "/audio"]
    assert all(np.all(a.samples == k) for k, a in enumerate(audio))  # message i of /audio holds the value i


def test_stream_cut_loses_at_most_the_last_message():
    stream = LOGS["stream"]
    cut = len(stream) - 200  # inside the summary or the last records
    got = list(LogReader(io.BytesIO(stream[:cut])))
    assert len(got) >= 2 * N - 2


def test_garbage_after_magic_is_a_truncated_log_not_a_crash():
    data = LOGS["stream"][:8] + bytes(range(256)) * 4
    with pytest.raises(LogError):
        list(LogReader(io.BytesIO(data)))
