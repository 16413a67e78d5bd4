"""soundservo's MCAP writer (log/_mcap.py): the bytes mcap's own Writer writes for the same calls, zstd
chunks that hold those records, an input's chunks copied as stored with every index and statistic
true, and mcap's modules left as they are (nothing of them replaced when soundservo is imported)."""

from __future__ import annotations

import io
import struct
import subprocess
import sys

import mcap.writer
import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Chunk, MessageIndex
from mcap.writer import CompressionType, Writer

from soundservo.log._mcap import MAGIC, ChunkHead, McapWriter, chunk_head, message_index, record_bytes

_OP = struct.Struct("<BQ")
# One call on a writer: a message on channel 0-3 (registered on first use; channels 0 and 2 share a
# schema, as 1 and 3 do), a metadata record, or a flush.
_MESSAGE = st.tuples(
    st.just("message"),
    st.integers(0, 3),
    st.integers(0, 2**32 - 1),  # sequence
    st.integers(0, 2**64 - 1),  # log time
    st.integers(0, 2**64 - 1),  # publish time
    st.binary(max_size=300),
)
_METADATA = st.tuples(
    st.just("metadata"), st.text(max_size=8), st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=3)
)
CALLS = st.lists(st.one_of(_MESSAGE, _MESSAGE, _MESSAGE, _METADATA, st.just(("flush",))), max_size=50)
MESSAGES = st.lists(_MESSAGE, min_size=1, max_size=50)
CHUNK_SIZES = st.sampled_from([1, 200, 1000, 1 << 20])


def _play(w: Writer | McapWriter, calls: list) -> None:
    """Make the same calls on mcap's Writer or ours, from start to finish."""
    w.start(profile="ros2", library="test")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    for call in calls:
        if call[0] == "message":
            _, c, sequence, log_time, publish_time, data = call
            if c not in channels:
                if c % 2 not in schemas:
                    schemas[c % 2] = w.register_schema(f"pkg/msg/T{c % 2}", "ros2msg", b"int32 x%d" % c)
                channels[c] = w.register_channel(f"/t{c}", "cdr", schemas[c % 2])
            w.add_message(channels[c], log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)
        elif call[0] == "metadata":
            w.add_metadata(call[1], call[2])
        else:
            w.flush()
    w.finish()


def _mcaps(calls: list, chunk_size: int, chunked: bool = True, compression=CompressionType.NONE) -> bytes:
    out = io.BytesIO()
    _play(Writer(out, chunk_size=chunk_size, compression=compression, use_chunking=chunked), calls)
    return out.getvalue()


def _ours(calls: list, chunk_size: int | None, compression: str = "", level: int = 3) -> bytes:
    out = io.BytesIO()
    _play(McapWriter(out, chunk_size=chunk_size, compression=compression, zstd_level=level), calls)
    return out.getvalue()


def _records(data: bytes) -> list[tuple[int, int, bytes]]:
    """(opcode, offset, body) of each record between the magics."""
    assert data[:8] == data[-8:] == MAGIC
    out, o = [], 8
    while o < len(data) - 8:
        op, n = _OP.unpack_from(data, o)
        out.append((op, o, data[o + 9 : o + 9 + n]))
        o += 9 + n
    assert o == len(data) - 8
    return out


def _data_section(data: bytes) -> list[tuple[int, int, bytes]]:
    records = _records(data)
    return records[: [r[0] for r in records].index(Opcode.DATA_END)]


def _chunk(body: bytes) -> Chunk:
    return Chunk.read(ReadDataStream(io.BytesIO(body)))


def _messages(data: bytes, **kw) -> list[tuple]:
    with io.BytesIO(data) as f:
        got = SeekingReader(f, validate_crcs=True).iter_messages(**kw)
        return [(c.topic, m.sequence, m.log_time, m.publish_time, m.data) for _, c, m in got]


def _summary(data: bytes):
    summary = SeekingReader(io.BytesIO(data), validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics is not None
    return summary


@settings(max_examples=80, deadline=None)
@given(calls=CALLS, chunk_size=CHUNK_SIZES, chunked=st.booleans())
def test_the_bytes_of_mcaps_writer(calls, chunk_size, chunked) -> None:
    """Chunked (stored as they are) or not: the file mcap's Writer writes, byte for byte."""
    ours = _ours(calls, chunk_size if chunked else None)
    assert ours == _mcaps(calls, chunk_size, chunked)
    read = NonSeekingReader(io.BytesIO(ours), validate_crcs=True).iter_messages(log_time_order=False)
    got = [(m.sequence, m.log_time, m.publish_time, m.data) for _, _, m in read]
    assert sorted(got) == sorted(c[2:] for c in calls if c[0] == "message")


@settings(max_examples=60, deadline=None)
@given(calls=CALLS, chunk_size=CHUNK_SIZES, level=st.sampled_from([1, 3]))
def test_zstd_chunks_hold_mcaps_records(calls, chunk_size, level) -> None:
    """Each zstd chunk holds the records of mcap's chunk (stored as they are) at its place, compressed
    at the level asked for; every other record of the data section is the same; mcap reads the
    messages back through the chunk and message indexes with every CRC checked."""
    ours, theirs = _ours(calls, chunk_size, "zstd", level), _mcaps(calls, chunk_size)
    data_ours, data_theirs = _data_section(ours), _data_section(theirs)
    assert [r[0] for r in data_ours] == [r[0] for r in data_theirs]
    for (op, _, a), (_, _, b) in zip(data_ours, data_theirs, strict=True):
        if op != Opcode.CHUNK:
            assert a == b
            continue
        mine, plain = _chunk(a), _chunk(b)
        assert mine.compression == "zstd" and mine.data == zstandard.compress(plain.data, level=level)
        assert zstandard.ZstdDecompressor().decompress(mine.data) == plain.data
        same = ("message_start_time", "message_end_time", "uncompressed_size", "uncompressed_crc")
        assert all(getattr(mine, f) == getattr(plain, f) for f in same)
    assert _summary(ours).statistics == _summary(theirs).statistics
    assert _messages(ours) == _messages(theirs)
    assert _messages(ours, log_time_order=False) == _messages(theirs, log_time_order=False)


def _copied(source: bytes) -> bytes:
    """Every chunk of `source` copied as stored into a writer of ours, with the message indexes that
    follow it in `source` (read by mcap's class), after the same schemas and channels."""
    out = io.BytesIO()
    w = McapWriter(out, chunk_size=1 << 20)
    w.start(profile="ros2", library="test")
    summary = _summary(source)
    for sid in sorted(summary.schemas):
        s = summary.schemas[sid]
        assert w.register_schema(s.name, s.encoding, s.data) == sid
    for cid in sorted(summary.channels):
        c = summary.channels[cid]
        assert w.register_channel(c.topic, c.message_encoding, c.schema_id) == cid
    records = _records(source)
    for k, (op, _, body) in enumerate(records):
        if op == Opcode.CHUNK:
            index = {}
            for op2, _, body2 in records[k + 1 :]:
                if op2 != Opcode.MESSAGE_INDEX:
                    break
                mi = MessageIndex.read(ReadDataStream(io.BytesIO(body2)))
                index[mi.channel_id] = mi.records
            w.copy_chunk(body, index)
    w.finish()
    return out.getvalue()


@settings(max_examples=60, deadline=None)
@given(calls=MESSAGES, chunk_size=CHUNK_SIZES, zstd=st.booleans())
def test_chunks_copied_as_stored(calls, chunk_size, zstd) -> None:
    """A log made of another's chunks, copied as stored: its chunk records, message indexes, chunk
    indexes (but where they are) and statistics are the source's; mcap reads every message back with
    every CRC checked, in log-time order and in file order."""
    source = _mcaps(calls, chunk_size, compression=CompressionType.ZSTD if zstd else CompressionType.NONE)
    copy = _copied(source)
    kept = {Opcode.CHUNK, Opcode.MESSAGE_INDEX}
    assert [r[2] for r in _records(copy) if r[0] in kept] == [r[2] for r in _records(source) if r[0] in kept]
    mine, theirs = _summary(copy), _summary(source)
    assert mine.statistics == theirs.statistics
    assert len(mine.chunk_indexes) == len(theirs.chunk_indexes) > 0
    for a, b in zip(mine.chunk_indexes, theirs.chunk_indexes, strict=True):
        shift = a.chunk_start_offset - b.chunk_start_offset
        assert {c: at - shift for c, at in a.message_index_offsets.items()} == b.message_index_offsets
        a.chunk_start_offset, a.message_index_offsets = b.chunk_start_offset, b.message_index_offsets
        assert a == b
    assert _messages(copy) == _messages(source)
    assert _messages(copy, log_time_order=False) == _messages(source, log_time_order=False)


def test_a_copy_after_messages_of_its_own_keeps_both_in_order() -> None:
    """The chunk in progress is closed before the copied chunk, so the file order is the call order."""
    calls = [("message", 0, 0, 5, 5, b"copied")]
    source = _mcaps(calls, 1 << 20)
    out = io.BytesIO()
    w = McapWriter(out, chunk_size=1 << 20, compression="zstd")
    w.start(profile="ros2", library="test")
    sid = w.register_schema("pkg/msg/T0", "ros2msg", b"int32 x0")
    cid = w.register_channel("/t0", "cdr", sid)
    w.add_message(cid, log_time=9, data=b"own, before", publish_time=9)
    (chunk,) = [body for op, _, body in _records(source) if op == Opcode.CHUNK]
    w.copy_chunk(chunk, {cid: [(5, 0)]})
    w.add_message(cid, log_time=1, data=b"own, after", publish_time=1)
    w.finish()
    got = _messages(out.getvalue(), log_time_order=False)
    assert [m[4] for m in got] == [b"own, before", b"copied", b"own, after"]
    stats = _summary(out.getvalue()).statistics
    assert (stats.message_count, stats.chunk_count, stats.message_start_time, stats.message_end_time) == (3, 3, 1, 9)


@settings(max_examples=100, deadline=None)
@given(
    cid=st.integers(0, 2**16 - 1),
    pairs=st.lists(st.tuples(st.integers(0, 2**64 - 1), st.integers(0, 2**64 - 1)), max_size=30),
    times=st.tuples(st.integers(0, 2**64 - 1), st.integers(0, 2**64 - 1)),
    crc=st.integers(0, 2**32 - 1),
    compression=st.sampled_from(["", "zstd", "lz4"]),
    data=st.binary(max_size=200),
)
def test_packed_records_are_mcaps(cid, pairs, times, crc, compression, data) -> None:
    flat = [v for pair in pairs for v in pair]
    assert message_index(cid, flat) == record_bytes(MessageIndex(channel_id=cid, records=pairs))
    chunk = Chunk(compression, data, times[1], times[0], crc, len(data) * 3)
    record = record_bytes(chunk)
    assert chunk_head(times[0], times[1], len(data) * 3, crc, compression, len(data)) + data == record
    head = ChunkHead.parse(record[9:])
    assert head == (times[0], times[1], len(data) * 3, crc, compression, 40 + len(compression), len(data))
    assert record[9 + head.records_at :] == data and _chunk(record[9:]) == chunk


def test_the_magic_is_mcaps() -> None:
    assert MAGIC == mcap.writer.MCAP0_MAGIC


def test_refuses_what_it_cannot_write() -> None:
    with pytest.raises(ValueError, match="lz4"):
        McapWriter(io.BytesIO(), chunk_size=1, compression="lz4")
    stream = McapWriter(io.BytesIO(), chunk_size=None)
    with pytest.raises(ValueError, match="unchunked"):
        stream.copy_chunk(b"", {})


# In a fresh interpreter: every attribute of mcap's modules and of their classes, then every soundservo
# module imported, then the same attributes again: soundservo replaces nothing of mcap's, nor zstandard's
# or lz4's, at import.
_UNTOUCHED = r"""
import importlib, pkgutil, sys
import lz4.frame, zstandard, mcap
names = ["zstandard", "lz4.frame"] + ["mcap." + m.name for m in pkgutil.iter_modules(mcap.__path__)]
mods = [importlib.import_module(n) for n in names]
def snapshot():
    out = {}
    for mod in mods:
        for key, value in vars(mod).items():
            out[mod.__name__, key] = value
            if isinstance(value, type) and value.__module__ == mod.__name__:
                for attr, v in vars(value).items():
                    out[mod.__name__, key, attr] = v
    return out
before = snapshot()
import soundservo
imported = 0
for info in pkgutil.walk_packages(soundservo.__path__, "soundservo."):
    if not info.name.endswith("__main__"):
        importlib.import_module(info.name)
        imported += 1
after = snapshot()
changed = sorted(str(k) for k in before.keys() | after.keys() if before.get(k) is not after.get(k))
print(imported, changed)
"""


def test_soundservo_replaces_nothing_of_mcap_at_import() -> None:
    out = subprocess.run([sys.executable, "-c", _UNTOUCHED], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    imported, changed = out.stdout.split(" ", 1)
    assert int(imported) > 30 and changed.strip() == "[]"
