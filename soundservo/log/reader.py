"""The MCAP reader: a path or a stream, messages in file order, truncated files read to their end.

Reading is sequential, so a stream yields each message as soon as its record arrives, and a file cut by
a crash yields every whole record before the cut (`truncated` says so). The record loop is our own
(mcap's StreamReader builds a dataclass for every record, message indexes included, which made it slow
on long logs of `/audio`: docs/benchmarks.md, "Log layer"): records are split with `struct` on the bytes
as read, the summary and index records are skipped unparsed, and a message of a topic not asked for is
counted and skipped without copying its data. Schema, Channel, Header and Metadata records are parsed by
mcap's classes. Only `ros2` logs with `cdr` messages and `ros2msg` schemas are accepted; a known type
whose schema differs from soundservo's definition is refused rather than decoded wrongly, unless it is
one of the type's earlier definitions (schemas.PREVIOUS: a log written before a field was added), which
is read with the fields added since as NaN.
"""

from __future__ import annotations

import io
import json
import logging
import struct
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Metadata, Schema
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding

from soundservo.log._mcap import MAGIC, OP_LEN, ChunkHead
from soundservo.log.codec import ROS_TYPE, decode, decode_previous
from soundservo.log.errors import LogError
from soundservo.log.records import Message
from soundservo.log.schemas import PREVIOUS, previous_version, schema_text

__all__ = ["ChunkCopy", "LogEntry", "LogReader", "parse_metadata"]

log = logging.getLogger("soundservo")
_KNOWN = set(ROS_TYPE.values())
_PREVIOUS = set(PREVIOUS)
_RECORD_LIMIT = 1 << 28  # 256 MiB: anything larger is garbage, not a record we wrote
_CUT_ERRORS = (EndOfFile, struct.error, zstandard.ZstdError, McapError, ValueError, UnicodeDecodeError)
_MSG = struct.Struct("<HIQQ")  # Message: channel id, sequence, log time, publish time; then the data
_PARSED = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata}


class _Cut(Exception):
    """The input ended inside a record."""


def _parse(opcode: int, body: bytes) -> object:
    """A Header, Schema, Channel or Metadata record by mcap's own parser."""
    return _PARSED[opcode].read(ReadDataStream(io.BytesIO(body)))  # type: ignore[attr-defined]


def _chunk_records(body: bytes) -> bytes | memoryview:
    """The uncompressed records of a Chunk record's body (a view of it when stored uncompressed: the
    messages are copied out one by one anyway)."""
    head = ChunkHead.parse(body)
    data = memoryview(body)[head.records_at : head.records_at + head.records_length]
    if len(data) != head.records_length:
        raise _Cut
    if head.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=head.uncompressed_size)
    if head.compression == "lz4":  # soundservo writes none; other tools do
        import lz4.frame

        return lz4.frame.decompress(data)
    if head.compression:
        raise McapError(f"unsupported chunk compression {head.compression!r}")
    return data


@dataclass(frozen=True, slots=True)
class ChunkCopy:
    """A Chunk record of the input as stored, offered whole to a pass-through before its messages.

    Attributes:
        body: the Chunk record's body (its header fields and its records, compressed as stored).
        channels: input channel id -> (topic, schema id, schema name, schema text) of every channel
            the chunk's records name (its messages' channels and any Channel record inside it).
        schemas: schema id -> (name, schema text) of the Schema records inside the chunk.
        index: channel id -> [(log time ns, offset of the Message record in the uncompressed records)]
            in record order: the chunk's message indexes, rebuilt from its records.
        topics: the topics of its messages.
        count: its messages.
        start, end: the chunk's message start and end times (ns), as its header says.
    """

    body: bytes
    channels: dict[int, tuple[str, int, str, bytes]]
    schemas: dict[int, tuple[str, bytes]]
    index: dict[int, list[tuple[int, int]]]
    topics: frozenset[str]
    count: int
    start: int
    end: int


def _normalise(schema: bytes) -> list[str]:
    lines = (ln.split("#", 1)[0].strip() for ln in schema.decode(errors="replace").splitlines())
    return [" ".join(ln.split()) for ln in lines if ln]


def parse_metadata(values: dict[str, str]) -> dict[str, Any]:
    """Decode a soundservo metadata record (values stored as JSON where they were not strings)."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


@dataclass(slots=True)
class LogEntry:
    """One message as stored: its topic, time, type and CDR bytes; decoded on first use."""

    topic: str
    log_time: int
    schema_name: str
    data: bytes
    schema_data: bytes
    source: str
    _message: Message | None = field(default=None, repr=False)

    @property
    def message(self) -> Message:
        if self._message is None:
            try:
                old = self.schema_name in _PREVIOUS
                version = previous_version(self.schema_name, self.schema_data) if old else None
                if version is None:
                    record = decode(self.schema_name, self.data)
                else:
                    record = decode_previous(self.schema_name, version, self.data)
            except ValueError as err:
                raise LogError(f"{self.source}: bad message on {self.topic} at {self.log_time} ns: {err}") from err
            self._message = Message(self.topic, self.log_time, record)
        return self._message


class LogReader:
    """Read a soundservo MCAP log from a path, `-` (standard input) or a binary stream.

    Args:
        source: the log.
        topics: keep only these topics (None: all).
        start, end: keep log times in [start, end) (ns; None: unbounded).
        on_metadata: called with (name, values) for each metadata record as it is read.
        on_chunk: called with each Chunk record (a `ChunkCopy`) whose records are whole, before its
            messages are yielded; it returns True if it copied the chunk (`chunk_copied` is then True
            while that chunk's messages are yielded). Only without topic or time filters.

    After iteration: `truncated` (the log ended inside a record, or had no summary), `problem` (why),
    `bytes_read`, `metadata` (list of (name, values)), `counts` per topic.
    """

    def __init__(
        self,
        source: str | Path | BinaryIO,
        *,
        topics: set[str] | frozenset[str] | None = None,
        start: int | None = None,
        end: int | None = None,
        on_metadata: Callable[[str, dict[str, str]], None] | None = None,
        on_chunk: Callable[[ChunkCopy], bool] | None = None,
    ) -> None:
        if on_chunk is not None and (topics is not None or start is not None or end is not None):
            raise ValueError("on_chunk copies whole chunks: not with a topic or time filter")
        self.name = (
            "<stdin>"
            if str(source) == "-"
            else (str(source) if isinstance(source, (str, Path)) else getattr(source, "name", "<stream>"))
        )
        self._file: BinaryIO | None = None
        if isinstance(source, (str, Path)) and str(source) != "-":
            try:
                self._file = open(source, "rb")  # noqa: SIM115 (closed in close())
            except OSError as err:
                raise LogError(f"{source}: cannot read ({err.strerror})") from err
            stream: BinaryIO = self._file
        else:
            stream = sys.stdin.buffer if str(source) == "-" else source  # type: ignore[assignment]
        self._stream = stream
        self._count = 0  # bytes consumed after the magic
        self.topics = topics
        self.start, self.end = start, end
        self.on_metadata = on_metadata
        self.on_chunk = on_chunk
        self.chunk_copied = False  # the messages being yielded are of a chunk on_chunk copied
        self.truncated = False
        self.problem: str | None = None
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.counts: dict[str, int] = {}
        self.profile: str | None = None
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        # channel id -> (topic, schema name, schema text, wanted), filled as Channel records come
        self._routes: dict[int, tuple[str, str, bytes, bool]] = {}
        self._magic_len = 0

    @property
    def bytes_read(self) -> int:
        """Bytes consumed so far, magic included."""
        return self._magic_len + self._count

    def __iter__(self) -> Iterator[Message]:
        for entry in self.entries():
            yield entry.message

    def entries(self) -> Iterator[LogEntry]:
        """The log's messages in file order, undecoded until `.message` is asked for."""
        self._check_magic()
        records = self._records()
        try:
            first = next(records)
            if first[0] != Opcode.HEADER:
                raise LogError(f"{self.name}: MCAP without a header record")
            header = _parse(*first)
        except (_Cut, StopIteration, *_CUT_ERRORS) as err:
            raise LogError(f"{self.name}: truncated in its header, not a readable MCAP log") from err
        self._check_header(header)
        try:
            for opcode, body in records:
                if opcode == Opcode.MESSAGE:
                    entry = self._message(body, 0, len(body))
                    if entry is not None:
                        yield entry
                elif opcode == Opcode.CHUNK:
                    records = _chunk_records(body)
                    self.chunk_copied = self.on_chunk is not None and self._offer(body, records)
                    yield from self._chunk(records)
                    self.chunk_copied = False
                elif opcode in _PARSED:
                    self._handle(_parse(opcode, body))
        except (_Cut, *_CUT_ERRORS) as err:
            self.truncated = True
            self.problem = f"cut off inside a record after {self.bytes_read} bytes"
            log.debug("%s: stopped reading: %r", self.name, err)

    def _records(self) -> Iterator[tuple[int, bytes]]:
        """(opcode, body) of each top-level record up to the footer (and the closing magic)."""
        read = self._stream.read
        while True:
            head = read(9)
            if len(head) < 9:
                raise _Cut
            opcode, length = OP_LEN.unpack(head)
            if length > _RECORD_LIMIT:
                raise McapError(f"record of {length} bytes")
            body = read(length) if length else b""
            self._count += 9 + len(body)
            if len(body) < length:
                raise _Cut
            if opcode == Opcode.FOOTER:
                magic = read(len(MAGIC))
                self._count += len(magic)
                if magic != MAGIC:
                    raise _Cut
                return
            yield opcode, body

    def _chunk(self, data: bytes | memoryview) -> Iterator[LogEntry]:
        """The wanted messages of a chunk's records (schemas and channels inside it are registered).

        The message case of `_message` is written out here: this loop runs once per message.
        """
        o, end = 0, len(data)
        unpack, unpack_msg = OP_LEN.unpack_from, _MSG.unpack_from
        routes, counts, first, stop = self._routes, self.counts, self.start, self.end
        while o < end:
            opcode, length = unpack(data, o)
            start, o = o + 9, o + 9 + length
            if o > end:
                raise _Cut
            if opcode == Opcode.MESSAGE:
                channel_id, _, log_time, _ = unpack_msg(data, start)
                route = routes.get(channel_id) or self._route(channel_id)
                topic = route[0]
                counts[topic] = counts.get(topic, 0) + 1
                if route[3] and (first is None or log_time >= first) and (stop is None or log_time < stop):
                    yield LogEntry(topic, log_time, route[1], bytes(data[start + 22 : o]), route[2], self.name)
            elif opcode in _PARSED:
                self._handle(_parse(opcode, bytes(data[start:o])))

    def _offer(self, body: bytes, data: bytes | memoryview) -> bool:
        """Offer a chunk to `on_chunk`: its channels and message indexes from one pass over its records.

        Nothing is registered here (the records are read again as its messages are yielded, errors
        included): a chunk with a cut or unreadable record, or a channel without its schema, or with
        channel metadata (the writer registers channels without), is not offered (False)."""
        try:
            found = self._scan(data)
        except (*_CUT_ERRORS, LogError):
            return False
        if found is None:
            return False
        named, schemas, index = found
        head = ChunkHead.parse(body)
        topics = frozenset(named[c][0] for c in index)
        count = sum(len(v) for v in index.values())
        chunk = ChunkCopy(body, named, schemas, index, topics, count, head.message_start_time, head.message_end_time)
        return bool(self.on_chunk(chunk))  # type: ignore[misc]

    def _scan(
        self, data: bytes | memoryview
    ) -> (
        tuple[dict[int, tuple[str, int, str, bytes]], dict[int, tuple[str, bytes]], dict[int, list[tuple[int, int]]]]
        | None
    ):
        """The chunk's channels, Schema records and message indexes (see ChunkCopy); None if not copyable."""
        o, end = 0, len(data)
        index: dict[int, list[tuple[int, int]]] = {}
        schemas, channels = dict(self._schemas), dict(self._channels)
        inside: set[int] = set()  # Channel records inside the chunk
        schema_ids: dict[int, tuple[str, bytes]] = {}  # Schema records inside the chunk
        unpack, unpack_msg = OP_LEN.unpack_from, _MSG.unpack_from
        while o < end:
            opcode, length = unpack(data, o)
            if o + 9 + length > end:
                return None
            if opcode == Opcode.MESSAGE:
                if length < _MSG.size:
                    return None
                channel_id, _, log_time, _ = unpack_msg(data, o + 9)
                entries = index.get(channel_id)
                if entries is None:
                    entries = index[channel_id] = []
                entries.append((log_time, o))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                record = _parse(opcode, bytes(data[o + 9 : o + 9 + length]))
                if isinstance(record, Schema):
                    self._check_schema(record)  # LogError: not copied; raised again as it is read
                    schemas[record.id] = record
                    schema_ids[record.id] = (record.name, record.data)
                elif isinstance(record, Channel):
                    if record.message_encoding != MessageEncoding.CDR:
                        return None
                    channels[record.id] = record
                    inside.add(record.id)
            else:  # nothing else belongs in a chunk
                return None
            o += 9 + length
        named: dict[int, tuple[str, int, str, bytes]] = {}
        for channel_id in sorted(inside | set(index)):
            channel = channels.get(channel_id)
            schema = None if channel is None else schemas.get(channel.schema_id)
            if channel is None or schema is None or channel.metadata:
                return None
            named[channel_id] = (channel.topic, schema.id, schema.name, schema.data)
        return named, schema_ids, index

    def _message(self, data: bytes, start: int, end: int) -> LogEntry | None:
        """The entry of the Message record data[start:end] (its body), or None if filtered out."""
        channel_id, _, log_time, _ = _MSG.unpack_from(data, start)
        route = self._routes.get(channel_id)
        if route is None:
            route = self._route(channel_id)
        topic, schema_name, schema_data, wanted = route
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if not wanted or (self.start is not None and log_time < self.start):
            return None
        if self.end is not None and log_time >= self.end:
            return None
        return LogEntry(topic, log_time, schema_name, data[start + 22 : end], schema_data, self.name)

    def _route(self, channel_id: int) -> tuple[str, str, bytes, bool]:
        channel = self._channels.get(channel_id)
        if channel is None:
            raise LogError(f"{self.name}: message on unknown channel {channel_id}")
        schema = self._schemas.get(channel.schema_id)
        if schema is None:
            raise LogError(f"{self.name}: topic {channel.topic} has no schema")
        wanted = self.topics is None or channel.topic in self.topics
        self._routes[channel_id] = route = (channel.topic, schema.name, schema.data, wanted)
        return route

    def _check_magic(self) -> None:
        magic = self._stream.read(len(MAGIC))
        self._magic_len = len(magic)
        if not magic:
            raise LogError(f"{self.name}: empty, not a readable MCAP log")
        if magic != MAGIC[: len(magic)]:
            raise LogError(f"{self.name}: not an MCAP file")
        if len(magic) < len(MAGIC):
            raise LogError(f"{self.name}: truncated in its header, not a readable MCAP log")

    def _check_header(self, record: object) -> None:
        if not isinstance(record, Header):
            raise LogError(f"{self.name}: MCAP without a header record")
        self.profile = record.profile
        if record.profile != Profile.ROS2:
            raise LogError(f"{self.name}: MCAP profile {record.profile!r}, soundservo reads 'ros2' logs")

    def _handle(self, record: object) -> None:
        if isinstance(record, Schema):
            self._check_schema(record)
            self._schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.message_encoding != MessageEncoding.CDR:
                raise LogError(f"{self.name}: topic {record.topic} is encoded {record.message_encoding!r}, not 'cdr'")
            self._channels[record.id] = record
            self._routes.pop(record.id, None)
        elif isinstance(record, Metadata):
            self.metadata.append((record.name, dict(record.metadata)))
            if self.on_metadata is not None:
                self.on_metadata(record.name, dict(record.metadata))

    def _check_schema(self, schema: Schema) -> None:
        if schema.encoding != SchemaEncoding.ROS2:
            raise LogError(f"{self.name}: schema {schema.name!r} is {schema.encoding!r}, not 'ros2msg'")
        if (
            schema.name in _KNOWN
            and _normalise(schema.data) != _normalise(schema_text(schema.name))
            and previous_version(schema.name, schema.data) is None
        ):
            raise LogError(f"{self.name}: schema {schema.name!r} differs from soundservo's definition")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
