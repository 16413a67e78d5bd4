"""`soundservo servo --robot ros2` against a ROS 2 robot played by this test's own DDS participant
(its own types, another process): values, order, and a zero Twist last on every exit path (end of
input, SIGINT, SIGTERM, an upstream stage gone, no odometry, odometry that stops).

Each test runs in a private network namespace (`ros2_peer.in_netns`); the tests wait on what the
peer receives (events), with timeouts that only guard against a hang."""

from __future__ import annotations

import math
import signal
import subprocess
import sys

import numpy as np
import pytest

from soundservo.log.reader import LogReader
from soundservo.log.records import Message, TdoaInit, TdoaPeaks
from soundservo.log.writer import LogWriter
from tests.robot.ros2_peer import HANG, Peer, TwistStamped, in_netns, netns_env

A = 0.31 / 343
WINDOW_NS = 53_333_333
MAX_OMEGA = math.radians(45)


def _write_peaks(path, n):
    rng = np.random.default_rng(5)
    with LogWriter(path) as w:
        w.write(Message("/tdoa/init", 0, TdoaInit(0, [3e-4], [1.0], [0.0], 40)))
        for i in range(1, n + 1):
            t = i * WINDOW_NS
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4 + rng.normal(0, 3e-6), -5e-4], [0.8, 0.2], A)))
    return path


def _servo(tmp_path, source, *extra, stdin=None):
    init = _write_peaks(tmp_path / "init.mcap", 1)
    cmd = [sys.executable, "-m", "soundservo", "servo", str(source), "--robot", "ros2", "--init", str(init),
           "--desired", "0", "-o", str(tmp_path / "run.mcap"), *extra]  # fmt: skip
    return subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=netns_env())  # fmt: skip


def _assert_zero_last(peer):
    """The controller has left the domain, and the last command it sent was a zero Twist."""
    assert peer.wait_writers(0), "the controller did not leave the domain"
    last = peer.received[-1]
    assert (last.u, last.omega) == (0.0, 0.0), peer.received[-5:]


@in_netns
def test_end_of_input_turns_left_within_limits_then_a_zero_twist(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 30)
    with Peer() as peer:
        proc = _servo(tmp_path, peaks)
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 0, err
        _assert_zero_last(peer)
    motion = [r for r in peer.received if (r.u, r.omega) != (0.0, 0.0)]
    assert motion and all(0 < r.omega <= MAX_OMEGA + 1e-12 and r.u == 0.0 for r in motion)  # left, limited
    msgs = list(LogReader(tmp_path / "run.mcap"))
    logged = [(m.record.u, m.record.omega) for m in msgs if m.topic == "/cmd_vel"]
    assert len(logged) == 30 and sum(m.topic == "/odom" for m in msgs) == 30
    assert sum(m.topic == "/tf" for m in msgs) == 30
    # what the log says the robot was sent at each window was published, in that order; between two
    # windows a held command may go out at its cycle and be replaced before the next window logs
    on_wire = _runs([(r.u, r.omega) for r in peer.received[:-1]])
    in_log = _runs(logged)
    assert _is_subsequence(in_log, on_wire), (in_log, on_wire)
    assert in_log[-1] in on_wire[-2:] and len(on_wire) <= 30  # the last one went; no more than one a window
    stamps = [m.record.stamp for m in msgs if m.topic == "/odom"]
    assert stamps == sorted(stamps)


def _is_subsequence(a, b):
    it = iter(b)
    return all(x in it for x in a)


def _runs(values):
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


@in_netns
def test_commands_go_at_most_at_the_ros_rate_and_the_last_one_goes(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 40)  # a window every 53 ms (19 Hz) against 5 Hz
    with Peer() as peer:
        proc = _servo(tmp_path, peaks, "--ros-rate", "5")
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 0, err
        _assert_zero_last(peer)
    motion = [r for r in peer.received[:-1] if (r.u, r.omega) != (0.0, 0.0)]
    gaps = np.diff([r.t for r in motion])
    assert 3 <= len(motion) < 40 and (gaps > 0.2 - 0.02).all(), gaps  # one per 0.2 s cycle, latest wins


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
@in_netns
def test_a_signal_publishes_a_zero_twist_and_closes_the_log(tmp_path, sig, code):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 400)  # about 21 s if not interrupted
    with Peer() as peer:
        proc = _servo(tmp_path, peaks)
        assert peer.wait_for(lambda r: sum(x.omega > 0 for x in r) >= 5)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == code, err
        _assert_zero_last(peer)
    reader = LogReader(tmp_path / "run.mcap")
    assert any(m.topic == "/cmd_vel" for m in reader) and not reader.truncated


UPSTREAM = r"""
import os, sys, time
from soundservo.log.records import Message, TdoaPeaks
from soundservo.log.writer import LogWriter
w = LogWriter("-")
for i in range(1, int(sys.argv[1]) + 1):
    t = i * 53_333_333
    w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4, -5e-4], [0.8, 0.2], 0.31 / 343)))
    time.sleep(0.053)
os._exit(0)  # dies like a killed stage: no summary, no footer
"""


@in_netns
def test_an_upstream_stage_gone_publishes_a_zero_twist(tmp_path):
    up = subprocess.Popen([sys.executable, "-c", UPSTREAM, "30"], stdout=subprocess.PIPE)
    with Peer() as peer:
        proc = _servo(tmp_path, "-", stdin=up.stdout)
        up.stdout.close()
        _, err = proc.communicate(timeout=HANG)
        up.wait(timeout=HANG)
        assert proc.returncode == 1 and "upstream" in err, err
        _assert_zero_last(peer)
    assert sum(m.topic == "/cmd_vel" for m in LogReader(tmp_path / "run.mcap")) == 30


@in_netns
def test_no_odometry_exits_1_with_the_reason_and_a_zero_twist(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 5)
    with Peer(odom_hz=0) as peer:
        proc = _servo(tmp_path, peaks, "--connect-timeout", "2")
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 1, err
        assert err.startswith("Error: robot ros2: no odometry on /odom") and "Traceback" not in err, err
        _assert_zero_last(peer)
        assert all((r.u, r.omega) == (0.0, 0.0) for r in peer.received)  # it never moved
    assert not (tmp_path / "run.mcap").exists()  # no log when the robot never connected


@in_netns
def test_odometry_that_stops_exits_1_with_a_zero_twist(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 400)
    with Peer() as peer:
        proc = _servo(tmp_path, peaks)
        assert peer.wait_for(lambda r: sum(x.omega > 0 for x in r) >= 3)
        peer.pause_odom()
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 1 and "no odometry for" in err and "Traceback" not in err, err
        _assert_zero_last(peer)
    reader = LogReader(tmp_path / "run.mcap")
    list(reader)
    assert not reader.truncated


@in_netns
def test_a_namespace_and_twist_stamped_for_jazzy(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 10)
    with Peer(namespace="/lab/bot1", stamped=True) as peer:
        proc = _servo(tmp_path, peaks, "--ros-namespace", "/lab/bot1", "--ros-twist", "stamped")
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 0, err
        _assert_zero_last(peer)
    samples = [r.sample for r in peer.received]
    assert all(isinstance(s, TwistStamped) and s.header.frame_id == "base_link" for s in samples)
    assert any(r.omega > 0 for r in peer.received) and all(s.header.stamp.sec > 1_600_000_000 for s in samples)


def test_ros_options_need_the_ros2_robot(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 2)
    res = subprocess.run([sys.executable, "-m", "soundservo", "servo", str(peaks), "--robot", "none", "--desired",
                          "0", "--ros-rate", "5", "-o", str(tmp_path / "o.mcap")],
                         capture_output=True, text=True, timeout=HANG)  # fmt: skip
    assert res.returncode == 2 and "--ros-rate need --robot ros2" in res.stderr


@pytest.mark.parametrize(
    ("env", "extra", "message"),
    [
        ({"ROS_DOMAIN_ID": "abc"}, [], "ROS_DOMAIN_ID='abc': expected an integer from 0 to 232"),
        ({}, ["--ros-namespace", "1bad"], "ROS namespace '1bad'"),
        ({}, ["--ros-rate", "0"], "the command rate must be > 0 Hz"),
    ],
)
def test_bad_ros2_settings_exit_2_before_any_dds(tmp_path, env, extra, message):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 2)
    cmd = [sys.executable, "-m", "soundservo", "servo", str(peaks), "--robot", "ros2", "--desired", "0",
           "-o", str(tmp_path / "o.mcap"), *extra]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=HANG, env={**netns_env(), **env})
    assert res.returncode == 2 and res.stderr.startswith("Error:") and message in res.stderr, res.stderr
