"""The root error of soundservo and the two families the command line maps to exit codes.

`BadInput` (exit status 2): the user gave something unusable (a file, an option, a log).
`RunFailure` (exit status 1): something failed while running (robot lost, device gone).
"""

from __future__ import annotations

__all__ = ["BadInput", "RunFailure", "SoundservoError"]


class SoundservoError(Exception):
    """Root of every error soundservo raises on purpose."""


class BadInput(SoundservoError):
    """Bad usage or bad input; the message names the file or option and what is wrong."""


class RunFailure(SoundservoError):
    """A failure at run time, after the robot was stopped and the log closed."""
