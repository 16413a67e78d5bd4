"""The simulated world as a ROS 2 robot: `cmd_vel` in, `odom` out over DDS, the room's sound live.

`serve_world_ros2` is `soundservo.sim.live.serve_world` with a ROS 2 robot in place of the ARCOS
emulator: it subscribes `cmd_vel` (`geometry_msgs/msg/Twist`, or `TwistStamped`), publishes `odom`
(`nav_msgs/msg/Odometry`, frame `odom`, child `base_link`) at 20 Hz, and writes the room's `/audio`
for the robot's current pose to its log, paced like a sound card. So a user can try the ROS 2 path
with no robot:

    soundservo sim paper-a.toml --serve-ros2 -o - | soundservo tdoa - -o - |
        soundservo servo - --robot ros2 --desired 0 -o run.mcap

The robot is the scenario's unicycle (its acceleration limits) on the world's clock (the audio
rendered so far), as with `--serve-robot`; like `diff_drive_controller` it stops when no command came
for 0.5 s. The audio starts once a controller's `cmd_vel` publisher has joined, and after it the
robot is still served until that publisher has gone (the controller's final zero Twist).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Literal

import numpy as np

from soundservo.log.writer import LogWriter, stage_metadata
from soundservo.model import Accel
from soundservo.robot import ros2_dds
from soundservo.robot.base import Limits
from soundservo.robot.unicycle import Unicycle
from soundservo.sim.live import _CLIENT_GONE_TIMEOUT, _Room, _stream_world
from soundservo.sim.scenario import Scenario
from soundservo.stages.capture import CaptureConfig, CaptureStage

__all__ = ["Ros2World", "serve_world_ros2"]

log = logging.getLogger(__name__)

_NS = 1_000_000_000
_ODOM_HZ = 20.0  # odometry rate of a typical ROS 2 base (TurtleBot 3/4, diff_drive_controller's default)
_CMD_TIMEOUT = 0.5  # s: diff_drive_controller's cmd_vel_timeout: no command for this long -> stop
_WALL_LIMITS = Limits(1.5, math.radians(300))  # the base's own limits (the controller clamps tighter)


class Ros2World:
    """A unicycle served as a ROS 2 robot on DDS; its time is `clock()` (ns, never decreasing).

    Attributes:
        commands: (time.monotonic s, u m/s, omega rad/s) of every command received, in order.
        odometry_sent: odometry messages published.
    """

    def __init__(
        self,
        pose: tuple[float, float, float],
        accel: Accel,
        clock: Any,
        *,
        namespace: str = "",
        twist: Literal["plain", "stamped"] = "plain",
        domain: int = 0,
    ) -> None:
        from soundservo.robot import ros2_types as rt

        self._rt, self._clock, self._twist = rt, clock, twist
        self._robot = Unicycle(pose, _WALL_LIMITS, accel, start=clock())
        self._dds = ros2_dds.Endpoints(domain)
        kind = rt.TwistStamped if twist == "stamped" else rt.Twist
        self._cmd = self._dds.reader(ros2_dds.qualified_topic("cmd_vel", namespace), kind)
        self._odom = self._dds.writer(ros2_dds.qualified_topic("odom", namespace), rt.Odometry)
        self._lock = threading.Lock()
        self._joined = threading.Event()
        self._stop = threading.Event()
        self._last_cmd = time.monotonic()
        self.commands: list[tuple[float, float, float]] = []
        self.odometry_sent = 0
        self._thread = threading.Thread(target=self._serve, name="ros2-world", daemon=True)
        self._thread.start()

    def __enter__(self) -> Ros2World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving and leave the domain; idempotent."""
        self._stop.set()
        self._thread.join(timeout=5)
        self._dds.close()

    @property
    def pose(self) -> tuple[float, float, float]:
        """The robot's (x m, y m, theta rad) now, on the world's clock."""
        with self._lock:
            self._robot.advance_to(self._clock())
            return self._robot.x, self._robot.y, self._robot.theta

    def wait_controller(self, timeout: float) -> bool:
        """Wait until a controller's cmd_vel publisher has joined; whether one did."""
        return self._joined.wait(timeout)

    def wait_controller_gone(self, timeout: float) -> bool:
        """Wait until the controller that joined has left the domain; whether it did."""
        deadline = time.monotonic() + timeout
        while self._dds.matched(self._cmd) > 0:
            if time.monotonic() > deadline:
                return False
            self._stop.wait(0.02)
        return True

    def _serve(self) -> None:
        period = 1.0 / _ODOM_HZ
        next_odom = time.monotonic()
        while not self._stop.is_set():
            for sample in self._dds.wait(self._cmd, max(0.0, next_odom - time.monotonic())):
                twist = sample.twist if self._twist == "stamped" else sample
                self._command(twist.linear.x, twist.angular.z)
            if not self._joined.is_set() and self._dds.matched(self._cmd) > 0:
                self._joined.set()
            now = time.monotonic()
            if now >= next_odom:
                if now - self._last_cmd > _CMD_TIMEOUT:
                    self._command(0.0, 0.0, record=False)
                self._publish_odometry()
                next_odom = max(next_odom + period, now)

    def _command(self, u: float, omega: float, *, record: bool = True) -> None:
        with self._lock:
            self._robot.command(u, omega, self._clock())
        if record:
            self._last_cmd = time.monotonic()
            self.commands.append((self._last_cmd, u, omega))

    def _publish_odometry(self) -> None:
        rt = self._rt
        with self._lock:
            odom = self._robot.advance_to(self._clock())
        q = rt.Quaternion(0.0, 0.0, math.sin(odom.theta / 2), math.cos(odom.theta / 2))
        pose = rt.PoseWithCovariance(rt.Pose(rt.Point(odom.x, odom.y, 0.0), q))
        twist = rt.TwistWithCovariance(rt.Twist(rt.Vector3(odom.u, 0.0, 0.0), rt.Vector3(0.0, 0.0, odom.omega)))
        stamp = rt.Time(odom.stamp // _NS, odom.stamp % _NS)  # the world's clock: its simulated time
        self._odom.write(rt.Odometry(rt.Header(stamp, "odom"), "base_link", pose, twist))
        self.odometry_sent += 1


def serve_world_ros2(
    scenario: Scenario,
    writer: LogWriter,
    *,
    duration: float,
    namespace: str = "",
    twist: Literal["plain", "stamped"] = "plain",
    rate: int = 48000,
    block: int = 2560,
    wait_controller: float = 60.0,
) -> int:
    """Serve the robot on DDS and stream the room's audio for `duration` s; returns the blocks written.

    The robot's frame is the room's (it starts at the scenario's start pose) and it moves on the
    world's clock; the world waits for the chain downstream rather than run ahead of it (see
    `soundservo.sim.live.serve_world`). The domain is `ROS_DOMAIN_ID`, Cyclone configured by
    `CYCLONEDDS_URI`.
    """
    domain = ros2_dds.domain_id()
    ros2_dds.qualified_topic("odom", namespace)  # a bad namespace: BadInput before any output
    desired = tuple(scenario.task.desired_tdoa or ())
    labels = np.argsort(scenario.true_tdoa(scenario.start_pose(), 0.0), kind="stable")
    params = {"scenario": str(scenario.path), "seed": scenario.seed, "serve_ros2": namespace or "/", "rate": rate}
    writer.write_metadata(stage_metadata("sim", params))
    world = [0]  # ns: the world's clock, the audio rendered so far; the robot moves on it
    accel = Accel(scenario.robot.accel_u, scenario.robot.accel_omega)
    with Ros2World(scenario.start_pose(), accel, lambda: world[0], namespace=namespace, twist=twist,
                   domain=domain) as robot:  # fmt: skip
        renderer = scenario.renderer(rate=rate)
        capture = CaptureStage(rate, 2, CaptureConfig())
        if not robot.wait_controller(wait_controller):
            log.warning("sim: no controller published cmd_vel within %g s; starting", wait_controller)
        room = _Room(scenario, renderer, capture, labels, desired)
        steps = _stream_world(room, writer, lambda: robot.pose, world, rate=rate, block=block, duration=duration)
        writer.close()  # the audio ends; the robot is served until its controller has stopped it
        if robot.commands and not robot.wait_controller_gone(_CLIENT_GONE_TIMEOUT):
            log.warning("sim: the controller did not leave within %g s of the end", _CLIENT_GONE_TIMEOUT)
    return steps
