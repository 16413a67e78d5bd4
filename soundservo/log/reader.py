"""The MCAP reader: a path or a stream, messages in file order, truncated files read to their end.

Reading is sequential (mcap's StreamReader), so a stream yields each message as soon as its record
arrives, and a file cut by a crash yields every whole record before the cut (`truncated` says so).
Only `ros2` logs with `cdr` messages and `ros2msg` schemas are accepted; a known type whose schema
differs from soundservo's definition is refused rather than decoded wrongly.
"""

from __future__ import annotations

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
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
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


@dataclass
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
        # the magic is checked here (to tell "not MCAP" from "cut short"), so StreamReader skips it
        self._reader = StreamReader(stream, skip_magic=True, record_size_limit=_RECORD_LIMIT)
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
        self._magic_len = 0

    @property
    def bytes_read(self) -> int:
        """Bytes consumed so far, magic included."""
        return self._magic_len + self._reader._stream.count

    def __iter__(self) -> Iterator[Message]:
        for entry in self.entries():
            yield entry.message

    def entries(self) -> Iterator[LogEntry]:
        """The log's messages in file order, undecoded until `.message` is asked for."""
        self._check_magic()
        records = self._reader.records
        try:
            first = next(records)
        except _CUT_ERRORS as err:
            raise LogError(f"{self.name}: truncated in its header, not a readable MCAP log") from err
        self._check_header(first)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except _CUT_ERRORS as err:
                self.truncated = True
                self.problem = f"cut off inside a record after {self.bytes_read} bytes"
                log.debug("%s: stopped reading: %r", self.name, err)
                break
            entry = self._handle(record)
            if entry is not None:
                yield entry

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

    def _handle(self, record: object) -> LogEntry | None:
        if isinstance(record, Schema):
            self._check_schema(record)
            self._schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.message_encoding != MessageEncoding.CDR:
                raise LogError(f"{self.name}: topic {record.topic} is encoded {record.message_encoding!r}, not 'cdr'")
            self._channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata.append((record.name, dict(record.metadata)))
            if self.on_metadata is not None:
                self.on_metadata(record.name, dict(record.metadata))
        elif isinstance(record, McapMessage):
            return self._entry(record)
        return None

    def _check_schema(self, schema: Schema) -> None:
        if schema.encoding != SchemaEncoding.ROS2:
            raise LogError(f"{self.name}: schema {schema.name!r} is {schema.encoding!r}, not 'ros2msg'")
        if schema.name in _KNOWN and _normalise(schema.data) != _normalise(schema_text(schema.name)):
            raise LogError(f"{self.name}: schema {schema.name!r} differs from soundservo's definition")

    def _entry(self, msg: McapMessage) -> LogEntry | None:
        channel = self._channels.get(msg.channel_id)
        if channel is None:
            raise LogError(f"{self.name}: message on unknown channel {msg.channel_id}")
        schema = self._schemas.get(channel.schema_id)
        if schema is None:
            raise LogError(f"{self.name}: topic {channel.topic} has no schema")
        self.counts[channel.topic] = self.counts.get(channel.topic, 0) + 1
        if self.topics is not None and channel.topic not in self.topics:
            return None
        if (self.start is not None and msg.log_time < self.start) or (
            self.end is not None and msg.log_time >= self.end
        ):
            return None
        return LogEntry(channel.topic, msg.log_time, schema.name, msg.data, schema.data, self.name)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
