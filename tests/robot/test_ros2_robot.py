"""`Ros2Robot` against this test's own DDS peer (`ros2_peer.Peer`, its own ROS 2 types): clamping,
pacing (the latest command wins, the last one goes, a stop is never held back), the command timeout,
the e-stop, odometry; and the pure parts (names, the domain, yaw) without DDS.

The DDS tests run in a private network namespace (`ros2_peer.in_netns`) and wait on what the peer
receives; their timeouts only guard against a hang, except where a latency is the contract (the
0.5 s command timeout), whose bound then allows for scheduling."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.robot.base import Limits, open_robot, robot_kind
from soundservo.robot.ros2 import Ros2Robot, yaw_of
from soundservo.robot.ros2_dds import domain_id, qualified_topic
from tests.robot.ros2_peer import HANG, Peer, in_netns, netns_env

LIMITS = Limits(0.3, math.radians(45))
PAPER_A = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "paper-a.toml"


def _moving(received):
    return [r for r in received if (r.u, r.omega) != (0.0, 0.0)]


@in_netns
def test_clamped_keeping_the_direction_and_the_latest_command_wins():
    with Peer() as peer, open_robot("ros2", limits=LIMITS, rate=2.0) as robot:
        assert isinstance(robot, Ros2Robot)
        sent = robot.command(1.0, 2.0, 0)  # beyond both limits: scaled down together
        scale = min(0.3 / 1.0, math.radians(45) / 2.0)
        assert (sent.u, sent.omega) == pytest.approx((1.0 * scale, 2.0 * scale))
        held = [robot.command(0.1, 0.1 * k, 0) for k in (1, 2, 3)]  # inside the 0.5 s cycle: held, replaced
        assert all(h == sent for h in held)  # the robot still executes the first
        assert peer.wait_for(lambda r: len(_moving(r)) >= 2)
        first, last = _moving(peer.received)[:2]
        assert (first.u, first.omega) == pytest.approx((sent.u, sent.omega))
        assert (last.u, last.omega) == (0.1, pytest.approx(0.3))  # only the latest went, at the next cycle
        assert last.t - first.t > 0.5 - 0.05
        assert robot.counters().coalesced == 2
    assert (peer.received[-1].u, peer.received[-1].omega) == (0.0, 0.0)  # and close() sent a zero


@in_netns
def test_a_stop_after_motion_is_never_held_back():
    with Peer() as peer, open_robot("ros2", limits=LIMITS, rate=0.01) as robot:  # a 100 s cycle
        robot.command(0.1, 0.2, 0)
        robot.command(0.0, 0.0, 0)
        assert peer.wait_for(lambda r: len(r) >= 2, timeout=60.0)  # a held-back stop would wait 100 s
        assert [(r.u, r.omega) for r in peer.received[:2]] == [(0.1, 0.2), (0.0, 0.0)]


@in_netns
def test_the_command_timeout_publishes_a_zero_twist():
    with Peer() as peer, open_robot("ros2", limits=LIMITS) as robot:
        robot.command(0.0, 0.3, 0)
        assert peer.wait_for(lambda r: len(r) >= 2)  # the motion, then the watchdog's zero
        motion, stop = peer.received[:2]
        # not before the 0.5 s timeout (arrival times at the peer: a loaded machine may delay the motion's)
        assert (stop.u, stop.omega) == (0.0, 0.0) and stop.t - motion.t > 0.5 - 0.25
        assert robot.counters().timeout_stops == 1
        robot.command(0.0, 0.2, 0)  # the next command moves it again
        assert peer.wait_for(lambda r: len(r) >= 3) and peer.received[2].omega == 0.2


@in_netns
def test_after_an_estop_every_command_publishes_zeros():
    with Peer() as peer, open_robot("ros2", limits=LIMITS) as robot:
        robot.command(0.2, 0.0, 0)
        robot.estop()
        assert robot.command(0.2, 0.5, 0) == robot.command(0.0, 0.0, 0)
        assert robot.command(0.2, 0.5, 0).u == 0.0
        assert peer.wait_for(lambda r: len(r) >= 2)
        assert [(r.u, r.omega) for r in peer.received] == [(0.2, 0.0), (0.0, 0.0)]


@in_netns
def test_odometry_is_the_peers_pose_on_a_clock_that_never_goes_back():
    with Peer() as peer, open_robot("ros2", limits=LIMITS, rate=50.0) as robot:
        peer.pose = [1.0, -2.0, math.radians(150)]
        peer.velocity = (0.0, 0.5)  # the peer's robot turns in place at 0.5 rad/s
        stamps, thetas = [], []
        for _ in range(500):  # a bound, not a wait: each step waits for the peer's next odometry
            if len(stamps) >= 10:
                break
            assert peer.wait_odom(peer.odom_sent + 1)
            odom = robot.odometry()
            if not stamps or odom.stamp != stamps[-1]:
                stamps.append(odom.stamp)
                thetas.append(odom.theta)
        assert stamps == sorted(stamps)
        assert (odom.frame_id, odom.child_frame_id) == ("odom", "base_link")
        assert odom.x == pytest.approx(1.0) and odom.y == pytest.approx(-2.0) and odom.omega == 0.5
        assert np.all(np.diff(np.unwrap(thetas)) >= 0)  # turning left
        assert robot.counters().odometry >= 10


@in_netns
def test_a_robot_that_wants_twist_stamped_is_named_in_a_warning(caplog):
    with Peer(stamped=True) as peer, open_robot("ros2", limits=LIMITS) as robot:
        assert peer.writers() == 0  # Twist and TwistStamped on one topic do not match in DDS
        robot.command(0.0, 0.2, 0)
    assert "nothing subscribes /cmd_vel as geometry_msgs/msg/Twist" in caplog.text
    assert "--ros-twist stamped" in caplog.text
    assert peer.received == []


@in_netns
def test_a_bad_cyclone_configuration_is_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv("CYCLONEDDS_URI", (tmp_path / "missing.xml").as_uri())
    with pytest.raises(BadInput, match=r"cannot join DDS domain 0: check CYCLONEDDS_URI \(file://"):
        open_robot("ros2")


# -- without DDS ---------------------------------------------------------------------------------


@given(st.floats(-math.pi, math.pi), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_yaw_of_a_quaternion_is_the_heading_of_its_rotation_matrix(yaw, roll, pitch):
    # independent: build R = Rz(yaw) Ry(pitch) Rx(roll), its quaternion (Shepperd), then the heading of R's x axis
    cz, sz, cy, sy = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r = rz @ ry @ rx
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    if w > 0.1:
        q = ((r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w)
    else:
        return  # Shepperd's other branches: the formula under test is checked well enough elsewhere
    assert math.isclose(math.remainder(yaw_of(*q) - math.atan2(r[1, 0], r[0, 0]), 2 * math.pi), 0.0, abs_tol=1e-9)


@pytest.mark.parametrize(
    ("name", "namespace", "topic"),
    [("cmd_vel", "", "rt/cmd_vel"), ("odom", "/robot1", "rt/robot1/odom"), ("odom", "lab/bot_2/", "rt/lab/bot_2/odom")],
)
def test_ros_names_are_dds_topics(name, namespace, topic):
    assert qualified_topic(name, namespace) == topic


@pytest.mark.parametrize("namespace", ["1robot", "a//b", "bad-name", "a b"])
def test_a_bad_namespace_is_bad_input(namespace):
    with pytest.raises(BadInput, match="ROS namespace"):
        qualified_topic("odom", namespace)


@pytest.mark.parametrize(("value", "domain"), [(None, 0), ("", 0), ("7", 7), ("232", 232)])
def test_the_domain_is_ros_domain_id(value, domain):
    assert domain_id({} if value is None else {"ROS_DOMAIN_ID": value}) == domain


@pytest.mark.parametrize("value", ["-1", "233", "x", "1.5"])
def test_a_bad_ros_domain_id_is_bad_input(value):
    with pytest.raises(BadInput, match="ROS_DOMAIN_ID"):
        domain_id({"ROS_DOMAIN_ID": value})


def test_ros2_is_a_robot_kind():
    assert robot_kind("ros2") == "ros2"
    with pytest.raises(BadInput, match="'ros2'"):
        robot_kind("turtlebot")


def test_a_missing_extra_exits_2_with_the_pip_command(tmp_path):
    shadow = tmp_path / "cyclonedds"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ImportError('No module named cyclonedds')\n")
    peaks = tmp_path / "peaks.mcap"
    from soundservo.log.records import Message, TdoaPeaks
    from soundservo.log.writer import LogWriter

    with LogWriter(peaks) as w:
        w.write(Message("/tdoa/peaks", 1, TdoaPeaks(1, [3e-4], [0.9], 0.31 / 343)))
    env = {**netns_env(), "PYTHONPATH": str(tmp_path)}
    for cmd in (["servo", str(peaks), "--robot", "ros2", "--desired", "0", "-o", str(tmp_path / "o.mcap")],
                ["sim", str(PAPER_A), "--serve-ros2", "-o", str(tmp_path / "s.mcap")]):  # fmt: skip
        res = subprocess.run([sys.executable, "-m", "soundservo", *cmd], capture_output=True, text=True,
                             timeout=HANG, env=env)  # fmt: skip
        assert res.returncode == 2, res.stderr
        assert res.stderr.startswith("Error:") and "pip install 'soundservo[ros2]'" in res.stderr, res.stderr
        assert "Traceback" not in res.stderr
    assert not (tmp_path / "o.mcap").exists() and not (tmp_path / "s.mcap").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--serve-ros2", "--seeds", "1-2"], "--serve-ros2 runs one world"),
        (["--ros-namespace", "bot"], "--ros-namespace and --ros-twist need --serve-ros2"),
        (["--serve-ros2", "--ros-namespace", "9bot"], "ROS namespace '9bot'"),
    ],
)
def test_bad_serve_ros2_options_exit_2(tmp_path, extra, message):
    cmd = [sys.executable, "-m", "soundservo", "sim", str(PAPER_A), *extra, "-o", str(tmp_path / "s")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=HANG, env=netns_env())
    assert res.returncode == 2 and res.stderr.startswith("Error:") and message in res.stderr, res.stderr


@in_netns
def test_odometry_published_best_effort_is_heard_too():
    from cyclonedds.core import Policy, Qos
    from cyclonedds.pub import DataWriter

    from tests.robot.ros2_peer import Odometry, Point, Pose, PoseWithCovariance

    with Peer(odom_hz=0) as peer:
        qos = Qos(
            Policy.Reliability.BestEffort,
            Policy.History.KeepLast(5),
            Policy.DataRepresentation(use_cdrv0_representation=True),
        )  # ROS 2's sensor-data QoS
        writer = DataWriter(peer.participant, peer.odom_writer.topic, qos=qos)  # the peer's reliable one is idle
        stop = threading.Event()

        def publish():
            while not stop.wait(0.05):
                writer.write(Odometry(pose=PoseWithCovariance(Pose(Point(0.5, 0.0, 0.0)))))

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            with open_robot("ros2", limits=LIMITS, connect_timeout=20) as robot:
                assert robot.odometry().x == 0.5
        finally:
            stop.set()
            thread.join(timeout=5)
