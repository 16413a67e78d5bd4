"""Signals that stop a run (Ctrl-C, SIGTERM) raise their exception between writes, never inside one.

A Python signal handler runs between any two bytecodes of the main thread; an exception raised from
it inside the MCAP writer (halfway through a chunk or the summary) would leave a log that cannot be
closed properly. The writer marks its critical sections with `enter()` / `leave()`; a signal that
arrives inside one is held and raised by `leave()`, so the log is closed whole. Outside them the
exception is raised at once, so a blocking read of a pipe is interrupted as before.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["deferred", "enter", "leave"]


class _State:
    depth = 0  # critical sections the main thread is in (handlers run in the main thread only)
    pending: BaseException | None = None


_MAIN = threading.main_thread().ident


def enter() -> None:
    """Start a section the signal's exception must not interrupt (nestable; other threads: no-op)."""
    if threading.get_ident() == _MAIN:
        _State.depth += 1


def leave() -> None:
    """End it; a signal that came in the meantime raises its exception now (at the outermost end)."""
    if threading.get_ident() != _MAIN:
        return
    _State.depth -= 1
    if _State.depth == 0 and _State.pending is not None:
        exc, _State.pending = _State.pending, None
        raise exc


@contextmanager
def deferred(signum: int, make: Callable[[], BaseException]) -> Iterator[None]:
    """While inside, `signum` raises `make()` in the main thread, held back in critical sections."""

    def handler(sig: int, frame: FrameType | None) -> None:
        if _State.depth:
            _State.pending = _State.pending or make()
            return
        raise make()

    previous = signal.signal(signum, handler)
    try:
        yield
    finally:
        signal.signal(signum, previous)
