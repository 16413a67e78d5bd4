"""Errors of the log layer. A log that cannot be read is bad input (exit status 2)."""

from __future__ import annotations

from soundservo.errors import BadInput

__all__ = ["LogError", "LogExistsError"]


class LogError(BadInput):
    """A log that cannot be read or written: the message names the file and the problem."""


class LogExistsError(LogError):
    """The output log exists and overwriting was not asked for."""
