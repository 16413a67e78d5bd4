"""A stopping signal raises between writes, never inside one: the log it interrupts closes whole."""

from __future__ import annotations

import os
import signal

import pytest

from soundservo import signals
from soundservo.log.reader import LogReader
from soundservo.log.writer import LogWriter


class Stop(Exception):
    pass


def test_outside_a_critical_section_the_signal_raises_at_once():
    with signals.deferred(signal.SIGUSR1, Stop), pytest.raises(Stop):
        os.kill(os.getpid(), signal.SIGUSR1)  # the handler runs on this thread right after the call


def test_inside_one_it_is_held_until_the_section_ends():
    reached = []
    with signals.deferred(signal.SIGUSR1, Stop), pytest.raises(Stop):
        signals.enter()
        try:
            os.kill(os.getpid(), signal.SIGUSR1)
            reached.append("after the signal")  # still running: the exception waits
        finally:
            signals.leave()
    assert reached == ["after the signal"]


def test_a_signal_in_the_middle_of_a_write_leaves_a_whole_log(tmp_path, messages):
    path = tmp_path / "x.mcap"
    with signals.deferred(signal.SIGUSR1, Stop), pytest.raises(Stop), LogWriter(path) as w:
        real = w._writer.add_message

        def add_message(*args, **kwargs):  # the signal lands inside the MCAP writer's own code
            os.kill(os.getpid(), signal.SIGUSR1)
            return real(*args, **kwargs)

        w.write(messages[0])
        w._writer.add_message = add_message
        w.write(messages[1])
        w.write(messages[2])  # never reached: the signal is raised when the second write is done
    reader = LogReader(path)
    assert [m.topic for m in reader] == [m.topic for m in messages[:2]] and not reader.truncated
