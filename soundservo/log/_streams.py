"""A byte-counting wrapper that lets the `mcap` Writer write to a pipe (it calls `tell()`)."""

from __future__ import annotations

from typing import BinaryIO

__all__ = ["CountingStream"]


class CountingStream:
    """Write-only wrapper of a binary stream that answers `tell()` by counting bytes written."""

    def __init__(self, stream: BinaryIO) -> None:
        self._stream = stream
        self._count = 0

    def write(self, data: bytes) -> int:
        self._stream.write(data)
        self._count += len(data)
        return len(data)

    def tell(self) -> int:
        return self._count

    def flush(self) -> None:
        self._stream.flush()

    def close(self) -> None:
        self._stream.close()
