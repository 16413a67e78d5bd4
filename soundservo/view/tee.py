"""A log writer that also serves what it writes: everything written to the log is offered to a view.

Each message is encoded once; the same CDR bytes go to the log and to the view, with the same schema
(the shipped `.msg` text, or the upstream log's schema for a passed-through message) and log time.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

from soundservo.log.codec import encode, ros_type_of
from soundservo.log.records import Message
from soundservo.log.writer import METADATA_NAME, LogWriter
from soundservo.view.server import LiveView

__all__ = ["ViewTee"]


class ViewTee:
    """Write to `writer` and offer the same messages to `view`; closes both (the log first).

    It stands in for the LogWriter it wraps (same `write`, `write_metadata`, `close`, context manager;
    other attributes are the writer's).
    """

    def __init__(self, writer: LogWriter, view: LiveView) -> None:
        self.writer = writer
        self.view = view

    def write(
        self, msg: Message, *, data: bytes | None = None, schema_data: bytes | None = None, copied: bool = False
    ) -> None:
        """Write one message to the log, then queue it for the view (never waits for the view).

        `copied`: the input's message passed through (see `LogWriter.write`)."""
        payload = encode(msg.record) if data is None else data
        self.writer.write(msg, data=payload, schema_data=schema_data, copied=copied)
        self.view.offer(msg.topic, ros_type_of(msg.record), schema_data, msg.log_time, payload)

    def write_all(self, messages: list[Message]) -> None:
        """Each message as `write` does it (the view gets every one)."""
        for msg in messages:
            self.write(msg)

    def copy_chunk(self, chunk: object) -> bool:
        """Never: the view is offered every message one by one (the caller then writes them so)."""
        return False

    def write_metadata(self, values: dict[str, Any], *, name: str = METADATA_NAME) -> None:
        """Metadata goes to the log only (the WebSocket protocol has no place for it)."""
        self.writer.write_metadata(values, name=name)

    def close(self, *, keep: bool = True, cut: bool = False) -> None:
        try:
            self.writer.close(keep=keep, cut=cut)
        finally:
            self.view.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.writer, name)

    def __enter__(self) -> ViewTee:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:  # the log's own ending rule (kept whole, kept partial, or discarded)
            self.writer.__exit__(exc_type, exc, tb)
        finally:
            self.view.close()
