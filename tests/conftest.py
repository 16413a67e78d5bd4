"""Shared fixtures: a sample of every record type, and running the CLI in-process."""

from __future__ import annotations

import signal

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import settings
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType, Writer

from soundservo.cli.main import cli
from soundservo.log.codec import encode, ros_type_of
from soundservo.log.records import (
    Audio,
    CmdVel,
    Distance,
    Message,
    Odometry,
    Pose2D,
    PoseArray2D,
    TdoaInit,
    TdoaPeaks,
    TdoaTrack,
    Transform2D,
)
from soundservo.log.schemas import schema_text
from soundservo.log.writer import LogWriter

# Under nohup the runner ignores SIGHUP, and the commands the tests start would inherit that (soundservo
# honours an ignored SIGHUP, as nohup asks). A handler that does nothing keeps the runner as safe from a
# hangup, yet exec resets a handled signal to its default: the commands hear SIGHUP as a terminal's hangup.
if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN:
    signal.signal(signal.SIGHUP, lambda signum, frame: None)

# Hypothesis' per-example deadline (200 ms) is a clock: on a loaded CI machine it fails tests whose
# code is right. The examples still run; only their timing is not judged (speed is bench/'s business).
settings.register_profile("soundservo", deadline=None)
settings.load_profile("soundservo")

PAIR_A = 0.31 / 343  # s, the paper's pair


def sample_messages() -> list[Message]:
    """One message of every record type soundservo writes, on its usual topic."""
    rng = np.random.default_rng(1)
    audio = rng.integers(-32768, 32767, size=(256, 2), dtype=np.int16)
    return [
        Message("/audio", 0, Audio(0, 48000, audio)),
        Message("/tdoa/peaks", 53_333_333, TdoaPeaks(53_333_333, [3.1e-4, -1e-4], [0.61, 0.2], 0.31 / 343, 1e-3)),
        Message("/distance", 53_333_333, Distance(53_333_333, 2.5, 2.5, -31.25, -33.0)),
        Message("/tdoa/peaks", 106_666_666, TdoaPeaks(106_666_666, [], [], 0.31 / 343, 0.0)),
        Message("/tdoa/init", 2_000_000_000, TdoaInit(2_000_000_000, [-4e-4, 2e-4], [0.9, 0.7], [0.1, 1.2], 40, True)),
        Message("/track", 2_050_000_000, TdoaTrack(2_050_000_000, [-4e-4, 2e-4], [True, False], [-3e-4, 3e-4])),
        Message("/track", 2_060_000_000, TdoaTrack(2_060_000_000, [1e-4], [True], [np.nan])),
        Message("/cmd_vel", 2_050_000_001, CmdVel(0.25, -0.5)),
        Message("/odom", 2_100_000_000, Odometry(2_100_000_000, 1.5, -0.25, 2.5, 0.2, 0.1)),
        Message("/tf", 2_100_000_000, Transform2D(2_100_000_000, 1.5, -0.25, -2.5)),
        Message("/sim/truth/robot", 2_100_000_000, Pose2D(2_100_000_000, 1.0, 2.0, 0.5)),
        Message("/sim/truth/sources", 2_100_000_000, PoseArray2D(2_100_000_000, ((3.0, 1.0, 0.0), (2.0, -1.0, 0.0)))),
    ]


def write_with_mcap(stream, messages: list[Message], *, chunk_size: int, compression=None) -> Writer:
    """Write `messages` with mcap's own Writer (ros2 profile, cdr, channels registered on first use, ids
    in that order) to a binary stream; returns the writer, started, for more records before finish()."""
    w = Writer(stream, chunk_size=chunk_size, compression=CompressionType.NONE if compression is None else compression)
    w.start(profile=Profile.ROS2, library="test")
    ids: dict[str, int] = {}
    for m in messages:
        if m.topic not in ids:
            ros = ros_type_of(m.record)
            sid = w.register_schema(ros, SchemaEncoding.ROS2, schema_text(ros))
            ids[m.topic] = w.register_channel(m.topic, MessageEncoding.CDR, sid)
        w.add_message(ids[m.topic], log_time=m.log_time, data=encode(m.record), publish_time=m.log_time)
    return w


def assert_same(a: Message, b: Message) -> None:
    assert (a.topic, a.log_time) == (b.topic, b.log_time)
    ra, rb = a.record, b.record
    if isinstance(ra, (Odometry, Transform2D, Pose2D)):  # angles go through a quaternion
        for name in ra.__dataclass_fields__:
            va, vb = getattr(ra, name), getattr(rb, name)
            assert va == pytest.approx(vb, abs=1e-12) if isinstance(va, float) else va == vb, name
    elif isinstance(ra, PoseArray2D):
        assert np.allclose(ra.poses, rb.poses, atol=1e-12)
    else:
        assert ra == rb


@pytest.fixture
def peaks_log(tmp_path):
    """60 windows of a still source at +3e-4 s among random peaks."""
    rng = np.random.default_rng(3)
    path = tmp_path / "peaks.mcap"
    with LogWriter(path) as w:
        for i in range(1, 61):
            t = i * 53_333_333
            taus = [3e-4 + rng.normal(0, 4e-6), *rng.uniform(-PAIR_A, PAIR_A, 4)]
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, taus, [0.9, 0.3, 0.2, 0.1, 0.05], PAIR_A)))
    return path


@pytest.fixture
def messages() -> list[Message]:
    return sample_messages()


@pytest.fixture
def run_cli():
    """Invoke the soundservo CLI in-process; returns click's Result (exit_code, output, stderr)."""

    def run(*args: str, input: bytes | None = None):
        return CliRunner().invoke(cli, [str(a) for a in args], input=input, catch_exceptions=False)

    return run
