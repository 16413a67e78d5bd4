"""Signals that stop a run (Ctrl-C, SIGTERM, SIGHUP) raise their exception between writes, never inside one.

A Python signal handler runs between any two bytecodes of the main thread; an exception raised from
it inside the MCAP writer (halfway through a chunk or the summary) would leave a log that cannot be
closed properly. The writer marks its critical sections with `enter()` / `leave()`; a signal that
arrives inside one is held and raised by `leave()`, so the log is closed whole. Outside them the
exception is raised at once, so a blocking read of a pipe is interrupted as before.

`stopping()` is what every command runs under: SIGINT, SIGTERM and SIGHUP raise `Stopped`, whose exit
status is the shell's 128 + the signal's number (130, 143, 129); docs/design.md has the ending rules.

The first signal wins: once one has been raised or held, or the run is ending (`ending()`: its end, an
error), a later stop signal is ignored (noted in `ignored()`), so that the ending (the robot stopped,
the log closed whole) is not cut short by a second Ctrl-C and the exit status is the first cause's.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from types import FrameType
from typing import ClassVar

__all__ = [
    "STOP_SIGNALS",
    "Stopped",
    "deferred",
    "ending",
    "enter",
    "ignored",
    "install_stopping",
    "leave",
    "stopping",
]

# The signals that end a run cleanly: Ctrl-C, `kill`/`timeout`/systemd, the terminal closed.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Stopped(KeyboardInterrupt):
    """A signal asked the run to stop. A KeyboardInterrupt, so that no `except Exception` swallows it
    and whatever already cleans up after Ctrl-C does so after SIGTERM and SIGHUP too."""

    said = False  # what the run kept was already said (a sweep's summary): no further Info line

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def name(self) -> str:
        """SIGINT, SIGTERM or SIGHUP."""
        return signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        """128 + the signal's number, as a shell reports a process the signal ended."""
        return 128 + self.signum


class _State:
    depth = 0  # critical sections the main thread is in (handlers run in the main thread only)
    pending: BaseException | None = None
    decided = False  # a signal was raised or held, or the run is ending: later signals are ignored
    ignored: ClassVar[list[int]] = []  # the stop signals ignored since (in order)
    installed = 0  # `deferred` handlers in place; the first one in starts a fresh state

    @classmethod
    def reset(cls) -> None:
        cls.pending, cls.decided, cls.ignored = None, False, []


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


def _handler(
    make: Callable[[], BaseException], quiet: Callable[[int], bool] | None = None
) -> Callable[[int, FrameType | None], None]:
    def handler(sig: int, frame: FrameType | None) -> None:
        if quiet is not None and quiet(sig):
            return
        if _State.decided:  # the first signal (or the ending under way) wins
            _State.ignored.append(sig)
            return
        _State.decided = True
        if _State.depth:
            _State.pending = make()
            return
        raise make()

    return handler


@contextmanager
def deferred(signum: int, make: Callable[[], BaseException]) -> Iterator[None]:
    """While inside, `signum` raises `make()` in the main thread, held back in critical sections."""
    if _State.installed == 0:
        _State.reset()
    previous = signal.signal(signum, _handler(make))
    _State.installed += 1
    try:
        yield
    finally:
        signal.signal(signum, previous)
        _State.installed -= 1


def ending() -> None:
    """The run is ending (its end, an error, or a signal already raised): from now on a stop signal is
    ignored, so the ending is finished whole and the exit status stays the first cause's."""
    if threading.current_thread() is threading.main_thread():
        _State.decided = True


def ignored() -> list[int]:
    """The stop signals ignored since the handlers were put in place, in order (the first one won)."""
    return list(_State.ignored)


def _wanted(signum: int) -> bool:
    """A signal the process ignores (SIGINT of `cmd &`, SIGHUP under nohup) stays ignored."""
    return signal.getsignal(signum) is not signal.SIG_IGN


def install_stopping(quiet: Callable[[int], bool] | None = None) -> None:
    """For good (a worker process): each of STOP_SIGNALS not ignored raises `Stopped` between writes,
    unless `quiet(signum)` is true (the process notes the signal itself: a worker between items)."""
    _State.reset()
    for signum in STOP_SIGNALS:
        if _wanted(signum):
            signal.signal(signum, _handler(lambda s=signum: Stopped(s), quiet))


@contextmanager
def stopping() -> Iterator[None]:
    """While inside (main thread only), each of STOP_SIGNALS not ignored raises `Stopped` between writes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with ExitStack() as stack:
        for signum in STOP_SIGNALS:
            if _wanted(signum):
                stack.enter_context(deferred(signum, lambda s=signum: Stopped(s)))
        yield
