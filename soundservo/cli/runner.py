"""Run a stage from an input log to an output log: read, pass through, process, write, report.

The pass-through copies every input topic but the ones the stage writes (`stage.writes`): running a
stage again on a log that holds its topics replaces them, so no channel carries two runs.

The output log is closed on every exit path (end of input, error, Ctrl-C, a closed downstream pipe),
so whatever was written stays readable. Upstream metadata records are copied, and the stage's own
parameters are added as one more `soundservo` record.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from soundservo.cli.progress import Progress
from soundservo.errors import BadInput
from soundservo.log.reader import ChunkCopy, LogReader
from soundservo.log.records import Message, Raw
from soundservo.log.writer import LogWriter, stage_metadata
from soundservo.stages.base import Stage

__all__ = ["Hook", "RunReport", "open_output", "run_stage_on_logs", "stage_metadata"]

log = logging.getLogger("soundservo")
# Chunks of a log that carries /audio: 128 KiB, less than one 1 s message read from a file (192 kB),
# so that a stage passing such a log through copies its chunks whole (LogWriter.copy_chunk) and still
# writes each message's outputs right after it, as it would message by message; live capture closes
# its chunks every second anyway.
AUDIO_CHUNK_SIZE = 1 << 17


@dataclass(frozen=True)
class RunReport:
    """What a run did: messages read and written, and whether the input was cut short."""

    read: int
    consumed: int
    written: int
    truncated: bool
    problem: str | None


class Hook(Protocol):
    """What a caller adds around each message the stage consumes (servo: pacing and the robot)."""

    def before(self, msg: Message) -> bool:
        """Called before the stage sees `msg`; False ends the run."""
        ...

    def after(self, msg: Message, outputs: list[Message]) -> list[Message]:
        """Called with the stage's outputs; returns what to write instead (servo: the commands as
        the robot received them, then its odometry)."""
        ...

    def done(self) -> bool:
        """True ends the run after this message."""
        ...


def open_output(target: str, *, overwrite: bool, audio: bool = False) -> LogWriter:
    """Open the output log ('-' is standard output). `audio`: it will carry `/audio` (a capture, or a
    stage passing its input through): chunks uncompressed, since zstd saves only 8-14 % of int16
    audio for about as much CPU as the TDOA stage's resampler, paid on writing and again on reading."""
    return LogWriter(target, overwrite=overwrite, compress=not audio, chunk_size=AUDIO_CHUNK_SIZE if audio else 1 << 20)


def _size(source: str) -> int | None:
    return None if source == "-" else os.path.getsize(source)


def run_stage_on_logs(
    stage: Stage,
    source: str,
    writer: LogWriter,
    *,
    passthrough: bool = True,
    metadata: dict[str, Any] | None = None,
    hook: Hook | None = None,
) -> RunReport:
    """Run `stage` over the log `source`, writing its outputs (and the input's, if passthrough).

    Raises:
        BadInput: the input holds none of the stage's topics, or the stage refused a message.
    """
    writer.write_metadata(metadata or stage_metadata(stage.name, stage.parameters()))
    writes = frozenset(getattr(stage, "writes", ()))

    def copy(chunk: ChunkCopy) -> bool:  # a chunk of none of the stage's topics is passed through whole
        return not (chunk.topics & writes) and writer.copy_chunk(chunk)

    # Whole chunks only when nothing stops the run early (a hook) and the writer can (a file, no view):
    # the chunk is written before the stage sees its messages.
    whole = passthrough and hook is None and getattr(writer, "copy_chunk", None) is not None
    reader = LogReader(
        source,
        on_metadata=lambda name, values: writer.write_metadata(values, name=name),
        on_chunk=copy if whole else None,
    )
    read = consumed = 0
    replaced: dict[str, int] = {}  # the input's copies of the stage's own topics, dropped
    show = not writer.streaming and sys.stderr.isatty()
    with reader, Progress(_size(source), enabled=show, label=f"{stage.name} {Path(source).name}") as bar:
        for entry in reader.entries():
            read += 1
            # a bad message is not copied (but a chunk copied whole is written before it is decoded)
            msg = entry.message if entry.topic in stage.topics else None
            if passthrough and entry.topic in writes:
                replaced[entry.topic] = replaced.get(entry.topic, 0) + 1
            elif passthrough and not reader.chunk_copied:
                raw = Raw(entry.schema_name, entry.data)  # copied as stored, never re-encoded
                writer.write(Message(entry.topic, entry.log_time, raw), schema_data=entry.schema_data, copied=True)
            if msg is not None:
                if hook is not None and not hook.before(msg):
                    break
                consumed += 1
                outputs = _named(source, stage.process, msg)
                if hook is None:
                    writer.write_all(outputs)
                else:
                    for out in hook.after(msg, outputs):
                        writer.write(out)
                if hook is not None and hook.done():
                    break
            if read % 256 == 0:
                bar.update(reader.bytes_read)
        for out in _named(source, stage.finish):
            writer.write(out)
    for topic, n in sorted(replaced.items()):
        log.info("%s: its %d %s messages replaced by this %s run's", reader.name, n, topic, stage.name)
    if reader.truncated:
        log.warning("%s: %s; read %d messages up to there", reader.name, reader.problem, read)
    if consumed == 0:
        raise BadInput(f"{reader.name}: no {' or '.join(sorted(stage.topics))} messages in {read} read")
    return RunReport(read, consumed, writer.count, reader.truncated, reader.problem)


def _named(source: str, fn: Callable[..., list[Message]], *args: Any) -> list[Message]:
    """Call a stage; its bad-input errors get the input's name in front."""
    try:
        return fn(*args)
    except BadInput as err:
        name = "<stdin>" if source == "-" else source
        if str(err).startswith(name):
            raise
        raise BadInput(f"{name}: {err}") from err
