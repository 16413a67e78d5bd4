"""soundservo's own MCAP writer, and the layout of the records it packs by hand (MCAP format, mcap.dev/spec).

The records written once (header, schemas, channels, metadata, the summary, the footer) go through
mcap's public record classes (`mcap.records`, written into mcap's `RecordBuilder`). The three written
per message or per chunk are packed here with `struct`, in one call each: a Message record, a chunk's
MessageIndex records and a Chunk record's head (mcap's classes write a Message in 7 writes and 2 seeks,
a MessageIndex in 2 writes per message: most of a writer's cost per message). The bytes are mcap's
own: tests/log/test_mcap_writer.py compares these records with mcap's classes, and whole files with
what mcap's `Writer` writes for the same calls.

It is a writer of its own, not mcap's `Writer`, for what that one cannot do through its public API:
compress chunks at a chosen zstd level, and write an input's Chunk record as stored (a pass-through
copying its input's chunks without decoding them), with its indexes and statistics in the summary.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from collections.abc import Iterable
from typing import BinaryIO, NamedTuple

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["MAGIC", "ChunkHead", "McapWriter", "chunk_head", "message_index", "record_bytes"]

MAGIC = b"\x89MCAP0\r\n"  # the file's first and last 8 bytes (format version 0)
COMPRESSIONS = ("", "zstd")  # what McapWriter writes chunks as ("": stored as they are)
OP_LEN = struct.Struct("<BQ")  # a record's opcode and body length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_CHUNK_FIELDS = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression name length
_U64 = struct.Struct("<Q")
_FOOTER_HEAD = struct.Struct("<BQQQ")  # opcode, length, summary start, summary offset start (its CRC covers them)


def record_bytes(record: McapRecord) -> bytes:
    """One record as mcap's own class writes it (opcode, length, body)."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()  # type: ignore[no-any-return]


def message_index(channel_id: int, flat: list[int]) -> bytes:
    """A MessageIndex record; `flat` holds (log time, offset in the chunk's records) of each message in turn."""
    n = len(flat)
    return struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n, *flat)


def chunk_head(start: int, end: int, size: int, crc: int, compression: str, length: int) -> bytes:
    """A Chunk record up to its records (`length` bytes of them, compressed as `compression`, follow)."""
    name = compression.encode()
    fields = _CHUNK_FIELDS.pack(start, end, size, crc, len(name))
    return OP_LEN.pack(Opcode.CHUNK, 40 + len(name) + length) + fields + name + _U64.pack(length)


class ChunkHead(NamedTuple):
    """The fields of a Chunk record's body before its records (times in ns, sizes in bytes)."""

    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    records_at: int  # where its (compressed) records start in the body
    records_length: int

    @classmethod
    def parse(cls, body: bytes | memoryview) -> ChunkHead:
        """Read them (struct.error or UnicodeDecodeError: the body is cut or not a chunk's)."""
        start, end, size, crc, n = _CHUNK_FIELDS.unpack_from(body, 0)
        compression = bytes(body[32 : 32 + n]).decode()
        (length,) = _U64.unpack_from(body, 32 + n)
        return cls(start, end, size, crc, compression, 40 + n, length)


class McapWriter:
    """Write an MCAP file or stream: the records mcap's `Writer` writes with its defaults (every index,
    schemas and channels repeated in the summary, statistics, summary offsets, chunk and summary CRCs,
    no data section CRC), in the same order, for the same calls.

    Not thread-safe: the caller serialises its calls. It counts the bytes it writes itself (a pipe has
    no `tell()`), so the stream must be at position 0 and written by nothing else.

    Args:
        stream: a binary stream with `write` and `flush`.
        chunk_size: close a chunk when its records pass this many bytes; None: no chunks (a stream,
            each record written as it comes).
        compression: chunks compressed as "zstd" or stored as they are ("").
        zstd_level: zstd's compression level.
    """

    def __init__(self, stream: BinaryIO, *, chunk_size: int | None, compression: str = "", zstd_level: int = 3) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"chunk compression {compression!r}: expected one of {COMPRESSIONS}")
        self._stream = stream
        self._pos = 0  # bytes written to the stream
        self._held: list[bytes] = []  # records outside chunks not written to the stream yet
        self._chunked = chunk_size is not None
        self._chunk_size = chunk_size or 0
        self._compression = compression
        self._compress = zstandard.ZstdCompressor(level=zstd_level).compress if compression == "zstd" else None
        # the chunk in progress: its records (a list of parts), their size, its messages, times and indexes
        self._parts: list[bytes] = []
        self._size = 0
        self._n = 0
        self._first = self._last = 0
        self._index: dict[int, list[int]] = {}  # channel id -> [log time, offset, log time, offset, ...]
        # the summary
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: defaultdict[int, int] = defaultdict(int)  # channel id -> messages, first seen first
        self._messages = self._chunks = 0
        self._start = self._end = 0  # the log's first and last log times (ns)

    def start(self, profile: str, library: str) -> None:
        """The magic and the Header record."""
        self._write(MAGIC, record_bytes(Header(profile, library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A Schema record (in the chunk in progress, if chunked); its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._add_record(record_bytes(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """A Channel record without metadata (in the chunk in progress, if chunked); its id (1, 2, ...)."""
        channel = Channel(
            id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding, metadata={}, schema_id=schema_id
        )
        self._channels[channel.id] = channel
        self._add_record(record_bytes(channel))
        return channel.id

    def schema_data(self, schema_id: int) -> bytes:
        """The text a schema was registered with."""
        return self._schemas[schema_id].data

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """A Message record: into the chunk in progress (closed once past chunk_size), or written now."""
        if self._messages == 0 or log_time < self._start:
            self._start = log_time
        self._end = max(self._end, log_time)
        self._counts[channel_id] += 1
        self._messages += 1
        head = _MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        if not self._chunked:
            self._write(head + data)  # one write: a pipe's reader gets the record whole
            return
        if self._n == 0 or log_time < self._first:
            self._first = log_time
        self._last = max(self._last, log_time)
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, self._size)
        self._n += 1
        self._parts += (head, data)
        self._size += len(head) + len(data)
        if self._size > self._chunk_size:
            self._close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record, written now (outside any chunk), and its index for the summary."""
        self._write()
        record = record_bytes(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(record), name=name))
        self._write(record)

    def copy_chunk(self, body: bytes, index: dict[int, list[tuple[int, int]]]) -> None:
        """Write a Chunk record whose body is `body` as it is (its records and CRC untouched), then its
        message indexes (`index`: channel id -> [(log time, offset of the Message record in the
        chunk's uncompressed records)], in that order), and count it in the summary.

        The chunk in progress is closed and the stream flushed first; schema and channel records
        waiting for a chunk with messages go before it, outside any chunk, so that a reader in file
        order knows every channel the copied chunk's messages name. Only in a chunked log.
        """
        if not self._chunked:
            raise ValueError("copy_chunk: an unchunked MCAP holds no chunks")
        self.flush()
        if self._parts:
            self._write(*self._parts)
            self._parts, self._size = [], 0
        head = ChunkHead.parse(body)
        start = self._pos
        self._write(OP_LEN.pack(Opcode.CHUNK, len(body)), body)
        flat = {cid: [v for pair in pairs for v in pair] for cid, pairs in index.items()}
        count = sum(len(pairs) for pairs in index.values())
        self._add_chunk_index(head, start, self._pos - start, flat)
        if count:
            if self._messages == 0 or head.message_start_time < self._start:
                self._start = head.message_start_time
            self._end = max(self._end, head.message_end_time)
        self._messages += count
        for cid, pairs in index.items():
            self._counts[cid] += len(pairs)

    def flush(self) -> None:
        """Close the chunk in progress (if it has messages), write what is held, flush the stream."""
        self._close_chunk()
        self._write()
        self._stream.flush()

    def finish(self) -> None:
        """Close the chunk in progress; write the data end, the summary, the footer and the closing
        magic (the stream is not flushed nor closed). Schema and channel records still waiting for a
        chunk with messages are not written in the data section: the summary repeats them."""
        self._close_chunk()
        self._write(record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Iterable[McapRecord]) -> None:
            at = builder.count
            for record in records:
                record.write(builder)
            length = builder.count - at
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + at, group_length=length))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [self._statistics()])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(_FOOTER_HEAD.pack(Opcode.FOOTER, 20, summary_start, offset_start), zlib.crc32(summary))
        footer = Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc)
        self._write(summary, record_bytes(footer), MAGIC)

    def _statistics(self) -> Statistics:
        return Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=dict(self._counts),
            chunk_count=self._chunks,
            message_count=self._messages,
            message_end_time=self._end,
            message_start_time=self._start,
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self._schemas),
        )

    def _add_record(self, record: bytes) -> None:
        """A Schema or Channel record: into the chunk in progress, or held for the next write."""
        if not self._chunked:
            self._held.append(record)
            return
        self._parts.append(record)
        self._size += len(record)
        if self._size > self._chunk_size:
            self._close_chunk()

    def _close_chunk(self) -> None:
        """Write the chunk in progress, if it has messages, and its message indexes."""
        if self._n == 0:
            return
        records = b"".join(self._parts)
        data = records if self._compress is None else self._compress(records)
        crc = zlib.crc32(records)
        start = self._pos
        self._write(chunk_head(self._first, self._last, len(records), crc, self._compression, len(data)), data)
        head = ChunkHead(self._first, self._last, len(records), crc, self._compression, 0, len(data))
        self._add_chunk_index(head, start, self._pos - start, self._index)
        self._parts, self._size, self._n, self._first, self._last, self._index = [], 0, 0, 0, 0, {}

    def _add_chunk_index(self, head: ChunkHead, start: int, length: int, flat: dict[int, list[int]]) -> None:
        """Write the message indexes of the chunk just written (`length` bytes at `start`), and keep
        its chunk index for the summary."""
        at = self._pos
        offsets: dict[int, int] = {}
        indexes = []
        for cid, entries in flat.items():
            offsets[cid] = at
            indexes.append(message_index(cid, entries))
            at += len(indexes[-1])
        self._write(*indexes)
        self._chunks += 1
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=head.message_start_time,
                message_end_time=head.message_end_time,
                chunk_start_offset=start,
                chunk_length=length,
                message_index_offsets=offsets,
                message_index_length=self._pos - start - length,
                compression=head.compression,
                compressed_size=head.records_length,
                uncompressed_size=head.uncompressed_size,
            )
        )

    def _write(self, *parts: bytes) -> None:
        """Write the held records, then `parts`."""
        if self._held:
            parts = (*self._held, *parts)
            self._held.clear()
        for part in parts:
            self._stream.write(part)
            self._pos += len(part)
