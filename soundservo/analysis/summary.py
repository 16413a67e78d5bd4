"""A summary of one log: per topic its type, count, time span and rate, plus the run parameters."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from soundservo.log.reader import LogReader, parse_metadata
from soundservo.log.writer import METADATA_NAME

__all__ = ["LogSummary", "TopicSummary", "summarise"]


@dataclass
class TopicSummary:
    """One topic: ROS type, message count, first and last log time (s), mean rate (Hz)."""

    topic: str
    schema_name: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def first_s(self) -> float:
        return self.first_ns / 1e9

    @property
    def last_s(self) -> float:
        return self.last_ns / 1e9

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass
class LogSummary:
    """What `soundservo info` prints."""

    name: str
    profile: str | None
    messages: int
    bytes_read: int
    truncated: bool
    problem: str | None
    topics: list[TopicSummary] = field(default_factory=list)
    stages: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for t, src in zip(d["topics"], self.topics, strict=True):
            t.update(first_s=src.first_s, last_s=src.last_s, rate_hz=src.rate_hz)
        return d


def summarise(source: str) -> LogSummary:
    """Read `source` once (without decoding messages) and summarise it."""
    topics: dict[str, TopicSummary] = {}
    with LogReader(source) as reader:
        n = 0
        for e in reader.entries():
            n += 1
            t = topics.get(e.topic)
            if t is None:
                t = topics[e.topic] = TopicSummary(e.topic, e.schema_name, first_ns=e.log_time, last_ns=e.log_time)
            t.count += 1
            t.first_ns, t.last_ns = min(t.first_ns, e.log_time), max(t.last_ns, e.log_time)
    stages = [parse_metadata(values) for name, values in reader.metadata if name == METADATA_NAME]
    return LogSummary(
        reader.name,
        reader.profile,
        n,
        reader.bytes_read,
        reader.truncated,
        reader.problem,
        sorted(topics.values(), key=lambda t: t.topic),
        stages,
    )
