"""The ROS 2 robot's tests' own side of DDS: a private network namespace, ROS 2's types written
here (not imported from soundservo), and a peer that plays a ROS 2 robot or listens to one.

Every DDS participant of these tests runs inside a private network namespace with nothing but
loopback, and Cyclone is bound to loopback with multicast off and 127.0.0.1 as its only peer
(`cyclonedds-loopback.xml`), so discovery never leaves the machine. A test marked with `@in_netns`
re-runs in a pytest inside `unshare -n` and passes or fails with it there; inside, it runs
as written, and every process it starts (the soundservo commands) is in the same namespace. A
skip inside counts as a failure: these tests must run where they are collected.
"""

# No `from __future__ import annotations`: Cyclone resolves the IDL field types from the annotations.
import functools
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

CONFIG = Path(__file__).with_name("cyclonedds-loopback.xml")
_INSIDE = "SOUNDSERVO_TEST_NETNS"  # set in the namespace's pytest: run the test body here
HANG = 180  # s: a timeout that only catches a hang


def netns_env() -> dict[str, str]:
    """The environment of a DDS participant: Cyclone on loopback, domain 0."""
    env = dict(os.environ, CYCLONEDDS_URI=CONFIG.resolve().as_uri())
    env.pop("ROS_DOMAIN_ID", None)
    return env


def netns_command(argv: list[str]) -> list[str]:
    """`argv` run in a new network namespace whose loopback is up (as root: `unshare -n`; otherwise
    in a user namespace as well, `unshare -rn`, where the kernel allows it)."""
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return ["unshare", flags, "bash", "-c", 'ip link set lo up && exec "$@"', "netns", *argv]


_REGISTRY: dict[str, list[str]] = {}  # test file -> names of its @in_netns tests
_RESULTS: dict[str, str | None] = {}  # node id -> None (passed) or the failure's text


def in_netns(test: Callable[..., Any]) -> Callable[..., Any]:
    """Run `test` inside a private network namespace (see the module docstring).

    The first such test of a file runs all of that file's `@in_netns` tests in one pytest inside
    the namespace (one start-up instead of one each); each then passes or fails with its result."""
    path = Path(sys.modules[test.__module__].__file__ or "").resolve()
    _REGISTRY.setdefault(str(path), []).append(test.__name__)

    @functools.wraps(test)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if os.environ.get(_INSIDE) == "1":
            assert os.environ.get("CYCLONEDDS_URI") == CONFIG.resolve().as_uri()
            return test(*args, **kwargs)
        node = os.environ["PYTEST_CURRENT_TEST"].rsplit(" (", 1)[0]
        if node not in _RESULTS:
            _run_file_in_netns(path, node.split("::")[0])
        if node not in _RESULTS:
            pytest.fail(f"{node} did not run in the network namespace")
        if _RESULTS[node] is not None:
            pytest.fail(f"in the network namespace:\n{_RESULTS[node]}", pytrace=False)
        return None

    return wrapper


def _run_file_in_netns(path: Path, file_node: str) -> None:
    """Run the @in_netns tests of `path` in a pytest inside a namespace; fill _RESULTS from its JUnit XML."""
    import tempfile
    import xml.etree.ElementTree as ET

    root = Path(__file__).parents[2]
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "junit.xml"
        nodes = [f"{file_node}::{name}" for name in _REGISTRY[str(path)]]
        argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider",
                f"--junitxml={report}", "-o", "junit_family=xunit1", *nodes]  # fmt: skip
        env = dict(netns_env(), **{_INSIDE: "1"})
        env.pop("PYTEST_ADDOPTS", None)
        res = subprocess.run(netns_command(argv), env=env, capture_output=True, text=True, timeout=HANG * 10,
                             cwd=root)  # fmt: skip
        if not report.exists():
            pytest.fail(f"the namespace's pytest did not run ({res.returncode}):\n{res.stdout[-4000:]}\n"
                        f"{res.stderr[-3000:]}")  # fmt: skip
        for case in ET.parse(report).getroot().iter("testcase"):
            node = f"{file_node}::{case.get('name')}"
            bad = [e for e in case if e.tag in ("failure", "error", "skipped")]
            _RESULTS[node] = None if not bad else "\n".join(f"{e.tag}: {e.get('message')}\n{e.text or ''}" for e in bad)


# -- ROS 2's types, as ROS 2 names them on DDS (written from the .msg files, independent of soundservo)

from cyclonedds.idl import IdlStruct  # noqa: E402  (after the helpers that need no DDS)
from cyclonedds.idl.types import array, float64, int32, uint32  # noqa: E402


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    header: Header = field(default_factory=Header)
    twist: Twist = field(default_factory=Twist)


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist = field(default_factory=Twist)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass(frozen=True)
class Received:
    """A command the peer received: when (time.monotonic s), linear.x (m/s), angular.z (rad/s), the sample."""

    t: float
    u: float
    omega: float
    sample: Any


class Peer:
    """A ROS 2 robot's side of DDS in this process: subscribes `rt/<ns>/cmd_vel` (ROS 2's QoS:
    reliable, volatile, keep last 10, plain CDR) and publishes `rt/<ns>/odom` at `odom_hz` (0: not),
    the pose moving with the commands received (a unicycle, no acceleration limits)."""

    def __init__(self, *, namespace: str = "", stamped: bool = False, odom_hz: float = 20.0) -> None:
        from cyclonedds.core import InstanceState, Policy, Qos, ReadCondition, SampleState, ViewState, WaitSet
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        self._duration = duration
        qos = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.Volatile,
                  Policy.History.KeepLast(10), Policy.DataRepresentation(use_cdrv0_representation=True))  # fmt: skip
        prefix = "rt/" + (namespace.strip("/") + "/" if namespace.strip("/") else "")
        self.participant = DomainParticipant(0)
        self.kind = TwistStamped if stamped else Twist
        cmd_topic = Topic(self.participant, prefix + "cmd_vel", self.kind, qos=qos)
        self.cmd_reader = DataReader(self.participant, cmd_topic, qos=qos)
        self.odom_writer = DataWriter(self.participant, Topic(self.participant, prefix + "odom", Odometry, qos=qos),
                                      qos=qos)  # fmt: skip
        self._waitset = WaitSet(self.participant)
        self._waitset.attach(ReadCondition(self.cmd_reader, SampleState.Any | ViewState.Any | InstanceState.Any))
        self.received: list[Received] = []
        self.odom_sent = 0
        self.odom_hz = odom_hz
        self.pose = [0.0, 0.0, 0.0]  # x m, y m, theta rad; moved by `velocity` (u m/s, omega rad/s)
        self.velocity = (0.0, 0.0)
        self._lock = threading.Condition()
        self._publishing = threading.Event()
        self._publishing.set()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._listen, daemon=True)]
        if odom_hz > 0:
            self._threads.append(threading.Thread(target=self._odom_loop, daemon=True))
        for t in self._threads:
            t.start()

    def __enter__(self) -> "Peer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)

    def _listen(self) -> None:
        while not self._stop.is_set():
            self._waitset.wait(self._duration(milliseconds=20))
            for s in self.cmd_reader.take(10):
                if not isinstance(s, self.kind):
                    continue
                twist = s.twist if self.kind is TwistStamped else s
                with self._lock:
                    self.received.append(Received(time.monotonic(), twist.linear.x, twist.angular.z, s))
                    self.velocity = (twist.linear.x, twist.angular.z)
                    self._lock.notify_all()

    def _odom_loop(self) -> None:
        period, last = 1.0 / self.odom_hz, time.monotonic()
        while not self._stop.wait(max(0.0, last + period - time.monotonic())):
            now = time.monotonic()
            dt, last = now - last, now
            if self._publishing.is_set():
                self.publish_odom(dt)

    def publish_odom(self, dt: float = 0.0) -> None:
        """Move the pose by the last command over dt s and publish it."""
        u, w = self.velocity
        x, y, th = self.pose
        self.pose = [x + u * math.cos(th) * dt, y + u * math.sin(th) * dt, th + w * dt]
        q = Quaternion(0.0, 0.0, math.sin(self.pose[2] / 2), math.cos(self.pose[2] / 2))
        pose = PoseWithCovariance(Pose(Point(self.pose[0], self.pose[1], 0.0), q))
        twist = TwistWithCovariance(Twist(Vector3(u, 0.0, 0.0), Vector3(0.0, 0.0, w)))
        ns = time.time_ns()
        self.odom_writer.write(Odometry(Header(Time(ns // 10**9, ns % 10**9), "odom"), "base_link", pose, twist))
        with self._lock:
            self.odom_sent += 1
            self._lock.notify_all()

    def wait_odom(self, count: int, timeout: float = HANG) -> bool:
        """Wait until `count` odometry messages have been published; whether they were."""
        with self._lock:
            return self._lock.wait_for(lambda: self.odom_sent >= count, timeout)

    def pause_odom(self) -> None:
        """Stop publishing odometry (a robot whose driver died)."""
        self._publishing.clear()

    def wait_for(self, predicate: Callable[[list[Received]], bool], timeout: float = HANG) -> bool:
        """Wait until predicate(the commands received so far) holds; whether it did."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while not predicate(self.received):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.1))
            return True

    def writers(self) -> int:
        """How many cmd_vel writers are matched now (0 once the controller has left the domain)."""
        return int(self.cmd_reader.get_subscription_matched_status().current_count)

    def wait_writers(self, count: int, timeout: float = HANG) -> bool:
        deadline = time.monotonic() + timeout
        while self.writers() != count:
            if time.monotonic() > deadline:
                return False
            with self._lock:
                self._lock.wait(0.02)
        return True
