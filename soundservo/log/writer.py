"""The MCAP writer: profile `ros2`, CDR messages with `ros2msg` schemas, soundservo metadata.

Two modes, chosen from the target:
- a file path: chunked, indexed, zstd-compressed (or not: `compress=False`, for logs of audio, which
  zstd hardly shrinks for CPU paid again at every read: docs/benchmarks.md, "Tuned constants");
  chunks are closed and the file flushed at least once a second (wall time; a timer thread does it
  when no message comes), so a crash loses at most about a second. The log is written beside its target
  (`TARGET.<random>.part`) and renamed onto the target when it is closed, so a target is never
  half-replaced: a run that ends normally puts its log there; a run cut short after writing messages of
  its own (a signal, a robot lost, an upstream stage gone, a bad message in mid-run: the partial log is
  the evidence) puts it there too when no file was there, else beside it as `STEM.interrupted.mcap`
  (`interrupted_name`), so that a complete log is never replaced by a partial one, `overwrite` or not; a
  run that fails before (bad input or options, or having only copied its input through) leaves the
  target (and the folders) as they were. Each file log's ending (`Ending`: where it was kept, whether
  whole) is kept for the command line to report (`take_endings`). A crash (SIGKILL, power) leaves the
  `.part` file, readable up to its last whole record. An error of the file (a full disk), in a write or
  in the timer thread, is raised as `LogWriteFailure` (a run-time failure, exit status 1) by the next
  write or by `close`; the file is written no further and its log is kept as a partial one;
- a stream (`-` or a binary file object such as a pipe): unchunked, uncompressed, flushed after every
  message, so the next stage receives message N before message N+1 is written.
The records are written by soundservo's own MCAP writer (`_mcap.py`), which also copies an input's
chunks as stored for a pass-through.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
import weakref
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, BinaryIO

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding

import soundservo
from soundservo import signals
from soundservo.log._mcap import McapWriter
from soundservo.log.codec import encode, ros_type_of
from soundservo.log.errors import LogError, LogExistsError, LogWriteFailure
from soundservo.log.records import Message, Record
from soundservo.log.schemas import schema_text

if TYPE_CHECKING:
    from soundservo.log.reader import ChunkCopy

__all__ = [
    "METADATA_NAME",
    "Ending",
    "LogWriter",
    "close_abandoned",
    "interrupted_name",
    "open_writers",
    "stage_metadata",
    "take_endings",
]

METADATA_NAME = "soundservo"
_FLUSH_PERIOD_S = 1.0
# zstd's level for chunks: level 1 costs far less CPU than level 3 (zstd's default, and mcap's Writer's)
# for files hardly larger (docs/benchmarks.md, "Tuned constants"). Every zstd reader decodes either.
ZSTD_LEVEL = 1


@dataclass(frozen=True)
class Ending:
    """How one file log ended: the target asked for, where the log is now, whether it is whole.

    `kept` is None when nothing was kept (the run failed before writing data of its own): the
    target was left as it was. `complete` is False for a run cut short (its log ends where it stopped).
    """

    target: Path
    kept: Path | None
    complete: bool
    messages: int
    stream: bool = False  # a stream: what was written is downstream, nothing to keep

    def describe(self) -> str:
        """One phrase for a person: 'partial log (120 messages) kept in x.interrupted.mcap'."""
        if self.stream:
            return f"the output stream closed after {self.messages} messages"
        if self.kept is None:
            return f"nothing written ({self.target} left as it was)"
        kind = "log" if self.complete else "partial log"
        return f"{kind} ({self.messages} messages) kept in {self.kept}"


_ENDINGS: list[Ending] = []  # the file logs this process closed, for take_endings()
_ENDINGS_LOCK = threading.Lock()


_OPEN: weakref.WeakSet[LogWriter] = weakref.WeakSet()  # writers not closed yet


def open_writers() -> weakref.WeakSet[LogWriter]:
    """The file writers open now (a copy that does not keep them alive)."""
    return weakref.WeakSet(_OPEN)


def close_abandoned(spare: Collection[LogWriter] = ()) -> None:
    """Close the writers still open after a run ended by an exception (one that came between opening
    a writer and entering its `with`): by the same rule as `__exit__` after an error. Those in `spare`
    (a caller's, open before the run) stay open."""
    for writer in list(_OPEN):
        if writer not in spare:
            writer.close(keep=writer.produced > 0, cut=True)


def take_endings(*, spare: Collection[LogWriter] = ()) -> list[Ending]:
    """The endings of the file logs closed since the last call, oldest first (and forget them);
    writers still open, but those in `spare`, are closed first (`close_abandoned`)."""
    close_abandoned(spare)
    with _ENDINGS_LOCK:
        taken = list(_ENDINGS)
        _ENDINGS.clear()
    return taken


def interrupted_name(target: Path) -> Path:
    """Where a partial log goes when a file is at its target: `run.mcap` -> `run.interrupted.mcap`."""
    return target.with_name(f"{target.stem if target.suffix else target.name}.interrupted{target.suffix or '.mcap'}")


def stage_metadata(stage_name: str, parameters: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """The `soundservo` metadata record of one stage: its name, the version, its parameters."""
    return {"stage": stage_name, "version": soundservo.__version__, "parameters": parameters, **extra}


class LogWriter:
    """Write soundservo messages to an MCAP file or stream. Use as a context manager.

    Args:
        target: a path, `-` for standard output, or a writable binary stream.
        overwrite: replace an existing file (otherwise LogExistsError).
        chunk_size: bytes of uncompressed messages per chunk (file mode).
        compress: zstd chunks (file mode); False: chunks stored as they are (MCAP compression "").
    """

    def __init__(
        self,
        target: str | Path | BinaryIO,
        *,
        overwrite: bool = False,
        chunk_size: int = 1 << 20,
        compress: bool = True,
    ) -> None:
        signals.enter()  # a signal now is raised once the writer is whole (and known to close_abandoned)
        try:
            self._open(target, overwrite, chunk_size, compress)
        finally:
            signals.leave()

    def _open(self, target: str | Path | BinaryIO, overwrite: bool, chunk_size: int, compress: bool) -> None:
        self.name = str(target) if isinstance(target, (str, Path)) else getattr(target, "name", "<stream>")
        self._closed = True  # until the output is open: nothing to close
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        self._failed: OSError | None = None  # the output's error (disk full), raised by every later write
        self._told = False  # that error was raised once (close need not raise it again)
        self.count = 0  # messages written
        self.produced = 0  # of which the run's own (not copied from its input)
        self._file: BinaryIO | None = None
        self.target: Path | None = None  # the file the log goes to when it is closed (file mode)
        self.partial: Path | None = None  # the file being written (file mode), beside the target
        self._made_dirs: list[Path] = []  # folders created for the output, removed if it is discarded
        self.streaming = not isinstance(target, (str, Path)) or str(target) == "-"
        if self.streaming:
            if str(target) == "-" and sys.stdout.isatty():
                raise LogError("-o -: standard output is a terminal, not a pipe; give -o FILE or pipe it to a stage")
            self._out: BinaryIO = sys.stdout.buffer if str(target) == "-" else target  # type: ignore[assignment]
            self._writer = McapWriter(self._out, chunk_size=None)
        else:
            self.target = Path(target)
            compression = "zstd" if compress else ""
            self._file = self._open_partial(self.target, overwrite)
            self._out = self._file
            self._writer = McapWriter(self._file, chunk_size=chunk_size, compression=compression, zstd_level=ZSTD_LEVEL)
            self._closed = False
            _OPEN.add(self)  # closed by close_abandoned if a signal comes before the caller's `with`
        self._writer.start(profile=Profile.ROS2, library=f"soundservo {soundservo.__version__}")
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False
        self._dirty = False
        # A file's open chunk is closed by a timer too, so that what was written before a quiet spell
        # is on disk within about a second even if no further message comes to trigger the flush.
        self.chunks_copied = 0
        if not self.streaming:
            self._flusher = threading.Thread(target=self._flush_loop, name="mcap-flush", daemon=True)
            self._flusher.start()

    def _open_partial(self, path: Path, overwrite: bool) -> BinaryIO:
        """Create the folders and the `.part` file beside `path` that the log is written into."""
        if path.exists() and not overwrite:
            raise LogExistsError(f"{path}: exists")
        if path.is_dir():
            raise LogError(f"{path}: is a directory, not a log file")
        missing = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
        try:
            for folder in reversed(missing):
                folder.mkdir()
                self._made_dirs.insert(0, folder)
            fd, name = tempfile.mkstemp(prefix=f"{path.name}.", suffix=".part", dir=path.parent)
        except OSError as err:
            self._remove_made_dirs()
            raise LogError(f"{path}: cannot write ({err.strerror})") from err
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # the mode open() would have given it, not mkstemp's 0600
        self.partial = Path(name)
        return os.fdopen(fd, "wb")

    def _remove_made_dirs(self) -> None:
        for folder in self._made_dirs:  # innermost first; a folder something else wrote into stays
            try:
                folder.rmdir()
            except OSError:
                break
        self._made_dirs = []

    def _flush_loop(self) -> None:
        while not self._stop.wait(_FLUSH_PERIOD_S / 2):
            with self._lock:
                if self._dirty and not self._closed and time.monotonic() - self._last_flush >= _FLUSH_PERIOD_S:
                    try:
                        self._flush()
                    except OSError as err:  # disk full: the main thread raises it at its next write or close
                        self._failed = err
                        return

    def _fail(self, err: OSError | None = None) -> None:
        """Raise the output's error (`err`, or the one the flusher kept) as the log's own error; the
        output is written no further, and the log is closed as a partial one."""
        if err is not None:
            self._failed = err
        assert self._failed is not None
        self._told = True
        why = self._failed.strerror or self._failed
        raise LogWriteFailure(f"{self.target or self.name}: cannot write ({why})") from self._failed

    def _schema_id(self, name: str, data: bytes | None) -> int:
        if name not in self._schemas:
            text = data if data is not None else schema_text(name)
            self._schemas[name] = self._writer.register_schema(name, SchemaEncoding.ROS2, text)
        return self._schemas[name]

    def _channel_id(self, topic: str, schema_name: str, schema_data: bytes | None = None) -> int:
        key = (topic, schema_name)
        if key not in self._channels:
            sid = self._schema_id(schema_name, schema_data)
            self._channels[key] = self._writer.register_channel(topic, MessageEncoding.CDR, sid)
        return self._channels[key]

    def write(
        self, msg: Message, *, data: bytes | None = None, schema_data: bytes | None = None, copied: bool = False
    ) -> None:
        """Write one message; `data` may carry its CDR bytes already (pass-through, no re-encoding).

        `copied`: the message is the input's, passed through (it does not count as the run's own data).
        """
        record: Record = msg.record
        payload = encode(record) if data is None else data
        signals.enter()  # Ctrl-C or SIGTERM: raised after this message, not inside the chunk
        try:
            with self._lock:
                if self._failed is not None:
                    self._fail()
                cid = self._channel_id(msg.topic, ros_type_of(record), schema_data)
                self._writer.add_message(cid, log_time=msg.log_time, data=payload, publish_time=msg.log_time)
                self.count += 1
                self.produced += not copied
                self._dirty = True
                self._maybe_flush()
        except BrokenPipeError:
            raise
        except OSError as err:
            self._fail(err)
        finally:
            signals.leave()

    def write_all(self, messages: list[Message]) -> None:
        """Write a stage's outputs for one input message (the same bytes as `write` one by one), in one
        lock and signal section. A stream (flushed after every message) writes them one by one."""
        if self.streaming or len(messages) < 2:
            for msg in messages:
                self.write(msg)
            return
        payloads = [(msg, encode(msg.record)) for msg in messages]
        signals.enter()
        try:
            with self._lock:
                if self._failed is not None:
                    self._fail()
                add = self._writer.add_message
                for msg, payload in payloads:
                    cid = self._channel_id(msg.topic, ros_type_of(msg.record))
                    add(cid, msg.log_time, payload, msg.log_time)
                self.count += len(payloads)
                self.produced += len(payloads)
                self._dirty = True
                self._maybe_flush()
        except OSError as err:  # a file only: a stream wrote them one by one
            self._fail(err)
        finally:
            signals.leave()

    def copy_chunk(self, chunk: ChunkCopy) -> bool:
        """Write an input's Chunk record as stored (its messages not decoded nor re-encoded, its CRC
        kept), with its message indexes, a chunk index and its messages counted in the summary.

        Only if every channel and schema it names gets the same id in this log as in the input (they
        are registered here if new), so that its records stay true here; else nothing is written and
        the caller writes its messages one by one. The chunk in progress is closed first, so the log's
        messages stay in the order they were given. A stream is never written whole chunks (False).
        """
        if self.streaming:
            return False
        signals.enter()  # Ctrl-C or SIGTERM: raised after the whole chunk, not inside it
        try:
            with self._lock:
                if self._failed is not None:
                    self._fail()
                if not self._same_ids(chunk):
                    return False
                self._writer.copy_chunk(chunk.body, chunk.index)  # the chunk in progress first
                self.count += chunk.count
                self.chunks_copied += 1
                self._last_flush = time.monotonic()
                return True
        except OSError as err:  # a file only
            self._fail(err)
        finally:
            signals.leave()

    def _same_ids(self, chunk: ChunkCopy) -> bool:
        """Register the chunk's schemas and channels; True if each has the input's id here."""
        for sid, (name, data) in sorted(chunk.schemas.items()):
            if self._schema_id(name, data) != sid:
                return False
        for cid, (topic, sid, name, data) in sorted(chunk.channels.items()):
            if self._schema_id(name, data) != sid or self._channel_id(topic, name, data) != cid:
                return False
        registered = self._writer.schema_data
        return all(registered(sid) == data for sid, (_, data) in chunk.schemas.items()) and all(
            registered(sid) == data for _, sid, _, data in chunk.channels.values()
        )

    def write_metadata(self, values: dict[str, Any], *, name: str = METADATA_NAME) -> None:
        """Write a metadata record; values that are not strings are stored as JSON."""
        data = {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in values.items()}
        signals.enter()
        try:
            with self._lock:
                if self._failed is not None:
                    self._fail()
                self._writer.add_metadata(name, data)
                self._dirty = True
                self._maybe_flush(force=self.streaming)
        except BrokenPipeError:
            raise
        except OSError as err:
            self._fail(err)
        finally:
            signals.leave()

    def _maybe_flush(self, force: bool = False) -> None:
        if self.streaming or force or time.monotonic() - self._last_flush >= _FLUSH_PERIOD_S:
            self._flush()

    def _flush(self) -> None:
        self._writer.flush()  # closes the chunk in progress (file) and flushes the stream
        self._last_flush = time.monotonic()
        self._dirty = False

    def close(self, *, keep: bool = True, cut: bool = False) -> None:
        """Write the summary and close; safe to call twice. A closed pipe downstream is not an error.

        A file is renamed onto its target if `keep`, else deleted with any folder made for it. `cut`:
        the run was cut short, so its log does not replace a file at the target (`interrupted_name`).
        """
        signals.enter()  # the summary is written whole even if Ctrl-C or SIGTERM comes now
        try:
            self._close(keep, cut)
        finally:
            signals.leave()

    def _close(self, keep: bool, cut: bool = False) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        _OPEN.discard(self)
        self._stop.set()
        if self._flusher is not None and self._flusher.is_alive():
            self._flusher.join()
        error = self._failed  # a failed output is written no further: its log ends at its last whole record
        try:
            if error is None:
                self._writer.finish()  # a writer closed in its __init__ (a signal) has its header at least
                self._out.flush()
        except BrokenPipeError:
            pass
        except OSError as err:
            error = err
        finally:
            if self._file is not None:
                try:
                    self._file.close()  # after a failure it tries the buffered bytes once more
                except OSError as err:
                    error = error or err
                self._settle(keep, cut or error is not None)
            else:
                with _ENDINGS_LOCK:
                    _ENDINGS.append(Ending(Path(self.name), None, not cut and error is None, self.count, stream=True))
        if error is not None and not self._told:
            self._fail(error)

    def _settle(self, keep: bool, cut: bool) -> None:
        assert self.partial is not None and self.target is not None
        kept: Path | None = None
        if keep:
            # a partial log never replaces a file at the target (with --overwrite, the complete log
            # of an earlier run): it goes beside it under a name that says so
            kept = interrupted_name(self.target) if cut and self.target.exists() else self.target
            os.replace(self.partial, kept)  # atomic: the target is the old log or the new one
        else:
            self.partial.unlink(missing_ok=True)
            self._remove_made_dirs()
        with _ENDINGS_LOCK:
            _ENDINGS.append(Ending(self.target, kept, complete=not cut, messages=self.count))

    def discard(self) -> None:
        """Close without keeping the file: the target stays as it was."""
        self.close(keep=False)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # kept: a run that ended; or one cut short (a signal, robot lost, upstream gone, a bad message)
        # after writing data of its own, as the evidence. Failed before that: the target is untouched.
        self.close(keep=exc is None or self.produced > 0, cut=exc is not None)
