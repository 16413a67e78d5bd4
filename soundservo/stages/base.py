"""What every stage is: a streaming transform from messages to messages.

A stage consumes the topics it names, one message at a time, and returns the messages it produces.
It never touches a file, a device or a terminal, so it runs the same in a notebook, on a file or live.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any, Protocol

from soundservo.log.records import Message

__all__ = ["Stage", "run_stage"]


class Stage(Protocol):
    """A streaming computation.

    Attributes:
        name: the stage's name (the key of its parameters in the log metadata).
        topics: the topics it consumes; others pass by it.
        writes: the topics it produces; a pass-through of its input drops these (they are replaced).
    """

    name: str
    topics: frozenset[str]
    writes: frozenset[str]

    def process(self, msg: Message) -> list[Message]:
        """Consume one message of `topics`, return what it produces (possibly nothing)."""
        ...

    def finish(self) -> list[Message]:
        """Flush at the end of input."""
        ...

    def parameters(self) -> dict[str, Any]:
        """The stage's configuration, JSON-serialisable, to record in the log."""
        ...


def run_stage(stage: Stage, messages: Iterable[Message]) -> Iterator[Message]:
    """Run `stage` over `messages` in memory (notebook use), yielding only its outputs."""
    for msg in messages:
        if msg.topic in stage.topics:
            yield from stage.process(msg)
    yield from stage.finish()
