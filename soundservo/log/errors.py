"""Errors of the log layer. A log that cannot be read or opened is bad input (exit status 2); one that
cannot be written further during a run is a run-time failure (exit status 1)."""

from __future__ import annotations

from soundservo.errors import BadInput, RunFailure

__all__ = ["LogError", "LogExistsError", "LogWriteFailure"]


class LogError(BadInput):
    """A log that cannot be read or written: the message names the file and the problem."""


class LogWriteFailure(RunFailure):
    """The output log could not be written any further during a run (a full disk): a run-time failure
    (exit status 1), not bad input; the log is kept as a partial one."""


class LogExistsError(LogError):
    """The output log exists and overwriting was not asked for."""
