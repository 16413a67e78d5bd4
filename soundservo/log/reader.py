"""The MCAP reader: a path or a stream, messages in file order, truncated files read to their end.

Reading is sequential, so a stream yields each message as soon as its record arrives, and a file cut by
a crash yields every whole record before the cut (`truncated` says so). The record loop is our own
(mcap's StreamReader builds a dataclass for every record, message indexes included, and spent ~1.8 s
on 10 minutes of `/audio`): records are split with `struct` on the bytes as read, the summary and
index records are skipped unparsed, and a message of a topic not asked for is counted and skipped
without copying its data. Schema, Channel, Header and Metadata records are parsed by mcap's classes.
Only `ros2` logs with `cdr` messages and `ros2msg` schemas are accepted; a known type whose schema
differs from soundservo's definition is refused rather than decoded wrongly.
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
from mcap.writer import MCAP0_MAGIC

from soundservo.log.codec import ROS_TYPE, decode
from soundservo.log.errors import LogError
from soundservo.log.records import Message
from soundservo.log.schemas import schema_text

__all__ = ["LogEntry", "LogReader", "parse_metadata"]

log = logging.getLogger("soundservo")
_KNOWN = set(ROS_TYPE.values())
_RECORD_LIMIT = 1 << 28  # 256 MiB: anything larger is garbage, not a record we wrote
_CUT_ERRORS = (EndOfFile, struct.error, zstandard.ZstdError, McapError, ValueError, UnicodeDecodeError)
_OP_LEN = struct.Struct("<BQ")  # a record's opcode and body length
_MSG = struct.Struct("<HIQQ")  # Message: channel id, sequence, log time, publish time; then the data
_CHUNK = struct.Struct("<QQQII")  # Chunk: start, end, uncompressed size, crc, compression name length
_U64 = struct.Struct("<Q")
_PARSED = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata}


class _Cut(Exception):
    """The input ended inside a record."""


def _parse(opcode: int, body: bytes) -> object:
    """A Header, Schema, Channel or Metadata record by mcap's own parser."""
    return _PARSED[opcode].read(ReadDataStream(io.BytesIO(body)))  # type: ignore[attr-defined]


def _chunk_records(body: bytes) -> bytes | memoryview:
    """The uncompressed records of a Chunk record's body (a view of it when stored uncompressed: the
    messages are copied out one by one anyway)."""
    _, _, size, _, n = _CHUNK.unpack_from(body, 0)
    compression = body[32 : 32 + n].decode()
    (length,) = _U64.unpack_from(body, 32 + n)
    data = memoryview(body)[40 + n : 40 + n + length]
    if len(data) != length:
        raise _Cut
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression:
        raise McapError(f"unsupported chunk compression {compression!r}")
    return data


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
                record = decode(self.schema_name, self.data)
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
    ) -> None:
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
                    yield from self._chunk(_chunk_records(body))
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
            opcode, length = _OP_LEN.unpack(head)
            if length > _RECORD_LIMIT:
                raise McapError(f"record of {length} bytes")
            body = read(length) if length else b""
            self._count += 9 + len(body)
            if len(body) < length:
                raise _Cut
            if opcode == Opcode.FOOTER:
                magic = read(len(MCAP0_MAGIC))
                self._count += len(magic)
                if magic != MCAP0_MAGIC:
                    raise _Cut
                return
            yield opcode, body

    def _chunk(self, data: bytes | memoryview) -> Iterator[LogEntry]:
        """The wanted messages of a chunk's records (schemas and channels inside it are registered).

        The message case of `_message` is written out here: this loop runs once per message.
        """
        o, end = 0, len(data)
        unpack, unpack_msg = _OP_LEN.unpack_from, _MSG.unpack_from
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
        magic = self._stream.read(len(MCAP0_MAGIC))
        self._magic_len = len(magic)
        if not magic:
            raise LogError(f"{self.name}: empty, not a readable MCAP log")
        if magic != MCAP0_MAGIC[: len(magic)]:
            raise LogError(f"{self.name}: not an MCAP file")
        if len(magic) < len(MCAP0_MAGIC):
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
        if schema.name in _KNOWN and _normalise(schema.data) != _normalise(schema_text(schema.name)):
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
