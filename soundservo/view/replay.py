"""Serve a finished log to a view at its recorded pace (or faster or slower), as stored: no re-encoding."""

from __future__ import annotations

import time
from pathlib import Path

from soundservo.log.reader import LogReader
from soundservo.view.server import LiveView

__all__ = ["log_channels", "replay"]


def log_channels(path: str) -> list[tuple[str, str, bytes]]:
    """(topic, schema name, schema text) of each channel in the summary of the file `path`; [] if it
    has no summary (a stream, a crashed run): its topics are then advertised with their first message."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    if path == "-" or not Path(path).is_file():
        return []
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except (McapError, ValueError, OSError):
            return []
    if summary is None:
        return []
    out = []
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        if schema is not None:
            out.append((channel.topic, schema.name, schema.data))
    return out


def replay(source: str, view: LiveView, *, rate: float = 1.0) -> int:
    """Offer every message of `source` to `view`, message k at t0 + (log_time_k - log_time_0) / rate.

    Returns the messages served. `rate` > 0: 1 is the recorded pace, 2 twice as fast.
    """
    served = 0
    origin: tuple[int, float] | None = None  # (first log time ns, its wall time s)
    with LogReader(source) as reader:
        for entry in reader.entries():
            origin = origin or (entry.log_time, time.monotonic())
            due = origin[1] + (entry.log_time - origin[0]) * 1e-9 / rate
            time.sleep(max(0.0, due - time.monotonic()))
            view.offer(entry.topic, entry.schema_name, entry.schema_data, entry.log_time, entry.data, block=True)
            served += 1
    return served
