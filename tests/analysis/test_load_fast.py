"""`load_log`'s column decoding gives exactly what decoding every message by rosbags gives.

The reference reads the same log message by message through the generic (rosbags) decoder into the
collector's per-message path; every array of `LogData` must be equal bit for bit (dtype, shape,
bytes), on synthetic closed-loop runs and on hypothesis-made logs where layouts vary within a topic
(peak counts, source counts, frame names), a topic carries a foreign type, or a message is damaged.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from synthetic_logs import write_run

from soundservo.analysis.metrics import TOPICS, _Collector, load_log
from soundservo.log.codec import decode_generic
from soundservo.log.errors import LogError
from soundservo.log.reader import LogReader, parse_metadata
from soundservo.log.records import CmdVel, Message, Odometry, Pose2D, PoseArray2D, Raw, TdoaPeaks, TdoaTrack
from soundservo.log.writer import METADATA_NAME, LogWriter


def reference_load(path: Path):
    """load_log as it was: each message decoded by rosbags, then the collector's `add`."""
    with LogReader(path, topics=TOPICS) as reader:
        c = _Collector(reader.name)
        for e in reader.entries():
            c.add(Message(e.topic, e.log_time, decode_generic(e.schema_name, e.data)))
    stages = [parse_metadata(v) for n, v in reader.metadata if n == METADATA_NAME]
    return c.freeze(stages, reader.truncated, reader.problem)


def assert_same_data(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert (x.dtype, x.shape, x.tobytes()) == (y.dtype, y.shape, y.tobytes()), f.name
        else:
            assert x == y, f.name


@pytest.mark.parametrize(("seed", "truth"), [(0, True), (1, False), (7, True)])
def test_synthetic_runs(tmp_path, seed, truth):
    path = write_run(tmp_path / "run.mcap", seed, seconds=6, truth=truth, chunk_size=8192)
    assert_same_data(load_log(path), reference_load(path))


FLOATS = st.one_of(st.floats(-1e3, 1e3), st.just(float("nan")))
ANGLES = st.floats(-10.0, 10.0)
FRAMES = st.sampled_from(["odom", "map", "base_link", "é"])


@st.composite
def run(draw: st.DrawFn) -> list[Message]:
    out = []
    for i in range(draw(st.integers(1, 25))):
        t = 1000 * i + draw(st.integers(0, 999))
        kind = draw(st.integers(0, 7))
        if kind == 0:
            n = draw(st.integers(0, 5))
            tdoa = draw(st.lists(FLOATS, min_size=n, max_size=n))
            r = TdoaPeaks(t, tdoa, [0.5] * n, draw(st.sampled_from([0.0, -1.0, 9e-4, 1e-3])), draw(FLOATS))
            out.append(Message("/tdoa/peaks", t, r))
        elif kind in (1, 2):
            k = draw(st.integers(0, 3))
            vals = st.lists(FLOATS, min_size=k, max_size=k)
            r = TdoaTrack(t, draw(vals), draw(st.lists(st.booleans(), min_size=k, max_size=k)), draw(vals))
            out.append(Message("/track" if kind == 1 else "/sim/truth/tdoa", t, r))
        elif kind == 3:
            out.append(Message("/cmd_vel", t, CmdVel(draw(FLOATS), draw(FLOATS))))
        elif kind == 4:
            r = Odometry(t, draw(FLOATS), draw(FLOATS), draw(ANGLES), draw(FLOATS), draw(FLOATS), draw(FRAMES))
            out.append(Message("/odom", t, r))
        elif kind == 5:
            out.append(
                Message("/sim/truth/robot", t, Pose2D(t, draw(FLOATS), draw(FLOATS), draw(ANGLES), draw(FRAMES)))
            )
        elif kind == 6:
            poses = draw(st.lists(st.tuples(FLOATS, FLOATS, ANGLES), max_size=3))
            out.append(Message("/sim/truth/sources", t, PoseArray2D(t, tuple(poses))))
        else:  # a foreign type on a topic the metrics read: ignored by both paths
            out.append(Message("/track", t, Pose2D(t, 1.0, 2.0, 0.5)))
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(run())
def test_generated_logs(tmp_path, messages):
    path = tmp_path / "gen.mcap"
    with LogWriter(path, overwrite=True, chunk_size=2048) as w:
        for m in messages:
            w.write(m)
    assert_same_data(load_log(path), reference_load(path))


def test_a_damaged_message_is_still_an_error(tmp_path):
    path = tmp_path / "bad.mcap"
    with LogWriter(path) as w:
        for i in range(5):
            w.write(Message("/cmd_vel", i, CmdVel(0.1, 0.2)))
        w.write(Message("/cmd_vel", 9, Raw("geometry_msgs/msg/Twist", b"\x00\x01\x00\x00" + bytes(20))))
    with pytest.raises(LogError, match="bad message on /cmd_vel at 9 ns"):
        load_log(path)
