"""Any ROS 2 robot over DDS (`--robot ros2`): commands on `cmd_vel`, odometry from `odom`.

The robot is whatever ROS 2 node subscribes `cmd_vel` (`geometry_msgs/msg/Twist`, or `TwistStamped`
with frame `base_link` as Jazzy's `diff_drive_controller` expects) and publishes `odom`
(`nav_msgs/msg/Odometry`): a TurtleBot, a Clearpath base, a Pioneer behind its ROS driver, or
`soundservo sim --serve-ros2`. It is reached directly through DDS (`soundservo.robot.ros2_dds`), so no
ROS 2 install is needed on this side. The safety behaviours are the ARCOS driver's
(`soundservo.robot.driver`), over a different wire:

- commands are clamped to `limits` (keeping the direction of (u, omega)) and published at most once
  per cycle (`rate`, 20 Hz): a command inside a cycle waits for the next one and a newer one replaces
  it (the latest wins, and the last one is always sent); a stop after motion is never held back;
- command timeout: no `command()` for `command_timeout` (0.5 s) -> a zero Twist;
- odometry is read best effort, so a driver that publishes it reliable (ROS 2's default) or best
  effort (sensor-data QoS) is heard alike; none within `connect_timeout` (10 s) of connecting ->
  RunFailure (after a zero Twist); none for `odom_timeout` (1 s) later -> the link is lost: a zero
  Twist, and every later `command()` raises RunFailure;
- `close()` (also `__exit__`, and at interpreter exit) publishes a zero Twist and waits (at most
  1 s) until the robot's subscriber has acknowledged it before the participant goes; SIGINT and
  SIGTERM wait for it.

Odometry stamps are the receive times in ns since the first odometry (time.monotonic), one clock
that never goes back, as with ARCOS; the pose and twist are the message's (frame `odom`).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

from soundservo.errors import RunFailure
from soundservo.log.records import CmdVel, Odometry
from soundservo.robot import ros2_dds
from soundservo.robot.base import DEFAULT_LIMITS, Limits, RobotContext, check_limits, clamp
from soundservo.robot.driver import _signals_deferred

__all__ = ["TWIST_KINDS", "Ros2Counters", "Ros2Robot", "odometry_from_ros", "yaw_of"]

log = logging.getLogger(__name__)

TWIST_KINDS = ros2_dds.TWIST_KINDS
_WATCH_PERIOD = 0.02  # s between two looks of the writer thread at the timeouts
_POLL = 0.02  # s the reader thread waits for odometry before it looks at its stop flag
_ACK_WAIT = 1.0  # s close() waits for the robot to acknowledge the final zero Twist
_MATCH_WAIT = 2.0  # s after the first odometry for the robot's cmd_vel subscriber to be discovered
_NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class Ros2Counters:
    """What went over DDS: command() calls, Twists published (at most one per cycle, stops apart),
    commands replaced before their cycle came, stops of the command timeout, odometry received."""

    commands: int
    published: int
    coalesced: int
    timeout_stops: int
    odometry: int


def yaw_of(x: float, y: float, z: float, w: float) -> float:
    """Rotation about z (rad, CCW) of a unit quaternion, in (-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def odometry_from_ros(sample: Any, stamp: int) -> Odometry:
    """The `Odometry` record of a `nav_msgs/msg/Odometry` sample, stamped `stamp` (ns)."""
    p, q = sample.pose.pose.position, sample.pose.pose.orientation
    t = sample.twist.twist
    frame = sample.header.frame_id or "odom"
    child = sample.child_frame_id or "base_link"
    return Odometry(stamp, p.x, p.y, yaw_of(q.x, q.y, q.z, q.w), t.linear.x, t.angular.z, frame, child)


class Ros2Robot(RobotContext):
    """A ROS 2 robot reached over DDS; a `Robot`. Build it with `connect()`.

    Attributes:
        limits: the limits commands are clamped to. namespace: the ROS namespace of both topics.
        twist: "plain" (Twist) or "stamped" (TwistStamped, frame base_link). rate: Hz of commands.
        domain: the DDS domain (ROS_DOMAIN_ID). cmd_topic, odom_topic: the DDS topic names.
    """

    def __init__(
        self,
        *,
        limits: Limits,
        namespace: str,
        twist: Literal["plain", "stamped"],
        rate: float,
        odom_timeout: float,
        command_timeout: float,
        domain: int,
    ) -> None:
        from soundservo.robot import ros2_types as rt

        self.limits, self.namespace, self.twist, self.rate = limits, namespace, twist, rate
        self.odom_timeout, self.command_timeout, self.domain = odom_timeout, command_timeout, domain
        self.cmd_topic = ros2_dds.qualified_topic("cmd_vel", namespace)
        self.odom_topic = ros2_dds.qualified_topic("odom", namespace)
        self._types = rt
        self._dds = ros2_dds.Endpoints(domain)
        self._writer: Any = self._dds.writer(self.cmd_topic, rt.TwistStamped if twist == "stamped" else rt.Twist)
        self._reader: Any = self._dds.reader(self.odom_topic, rt.Odometry, reliable=False)  # any odom QoS
        self._io = threading.Condition()  # publishing and the command state
        self._state = threading.Lock()  # odometry
        self._first_odom = threading.Event()
        self._odom: Odometry | None = None
        self._first_odom_ns: int | None = None
        self._last_odom = self._last_command = time.monotonic()
        self._sent = (0.0, 0.0)  # what the robot was last told (it is assumed to start stopped)
        self._pending: tuple[float, float] | None = None
        self._next_slot = -math.inf
        self._estopped = self._closing = self._stop_threads = False
        self._lost: str | None = None
        self._counts = dict.fromkeys(("commands", "published", "coalesced", "timeout_stops", "odometry"), 0)
        self._reader_thread = threading.Thread(target=self._read_loop, name="ros2-odom", daemon=True)
        self._watchdog = threading.Thread(target=self._watch_loop, name="ros2-cmd", daemon=True)
        self._reader_thread.start()
        self._watchdog.start()
        atexit.register(self.close)

    @classmethod
    def connect(
        cls,
        *,
        limits: Limits = DEFAULT_LIMITS,
        namespace: str = "",
        twist: Literal["plain", "stamped"] = "plain",
        rate: float = 20.0,
        connect_timeout: float = 10.0,
        odom_timeout: float = 1.0,
        command_timeout: float = 0.5,
    ) -> Ros2Robot:
        """Join the ROS 2 domain (`ROS_DOMAIN_ID`, Cyclone configured by `CYCLONEDDS_URI`) and wait
        for the robot's first odometry.

        Args:
            limits: velocity limits (m/s, rad/s). namespace: ROS namespace of `cmd_vel` and `odom`.
            twist: "plain" (geometry_msgs/msg/Twist) or "stamped" (TwistStamped, frame base_link).
            rate: most commands per second (Hz). connect_timeout: s to wait for the first odometry.
            odom_timeout: s without odometry that lose the link. command_timeout: s without a
                command after which a zero Twist is sent.

        Raises:
            BadInput: the `ros2` extra is missing, a bad namespace, ROS_DOMAIN_ID or option value.
            RunFailure: no odometry within `connect_timeout` (a zero Twist has been published).
        """
        check_limits(limits)
        _check_options(twist, rate, connect_timeout, odom_timeout, command_timeout)
        ros2_dds.qualified_topic("odom", namespace)  # a bad namespace: BadInput before joining the domain
        domain = ros2_dds.domain_id()
        ros2_dds.load()
        robot = cls(limits=limits, namespace=namespace, twist=twist, rate=rate, odom_timeout=odom_timeout,
                    command_timeout=command_timeout, domain=domain)  # fmt: skip
        if not robot._first_odom.wait(min(0.5, connect_timeout)):
            log.info("robot ros2: waiting up to %g s for odometry on %s (domain %d)", connect_timeout,
                     robot.odom_topic[2:], domain)  # fmt: skip
            if not robot._first_odom.wait(max(0.0, connect_timeout - 0.5)):
                robot.close()
                raise RunFailure(
                    f"robot ros2: no odometry on /{robot.odom_topic[3:]} (nav_msgs/msg/Odometry) within "
                    f"{connect_timeout:g} s in ROS_DOMAIN_ID {domain}; is the robot's driver running, in this "
                    "domain and namespace, and can DDS reach it (CYCLONEDDS_URI)? robot stopped"
                )
        robot._check_subscribed()
        return robot

    def _check_subscribed(self) -> None:
        """Warn when nothing subscribes cmd_vel with our type: the robot would not move (a type that
        differs, Twist against TwistStamped, does not match in DDS)."""
        deadline = time.monotonic() + _MATCH_WAIT
        while self._dds.matched(self._writer) == 0:
            if time.monotonic() > deadline:
                kind, other = ("Twist", "stamped") if self.twist == "plain" else ("TwistStamped", "plain")
                log.warning("robot ros2: odometry arrives but nothing subscribes /%s as geometry_msgs/msg/%s: the "
                            "robot will not move (try --ros-twist %s)", self.cmd_topic[3:], kind, other)  # fmt: skip
                return
            time.sleep(0.01)  # discovery of the subscriber: a few ms on a LAN

    # -- publishing --------------------------------------------------------------------------------

    def _message(self, u: float, omega: float) -> Any:
        rt = self._types
        twist = rt.Twist(rt.Vector3(u, 0.0, 0.0), rt.Vector3(0.0, 0.0, omega))
        if self.twist == "plain":
            return twist
        now = time.time_ns()  # ROS time: the wall clock, as a robot's nodes stamp by default
        return rt.TwistStamped(rt.Header(rt.Time(now // _NS, now % _NS), "base_link"), twist)

    def _publish(self, pair: tuple[float, float], now: float, *, motion: bool = True, due: bool = False) -> None:
        """Publish (u, omega) (under self._io); a motion command takes the cycle's slot."""
        self._writer.write(self._message(*pair))
        self._sent = pair
        self._counts["published"] += 1
        if motion:
            cycle = 1.0 / self.rate
            on_grid = due and now - self._next_slot < cycle  # keep the slots on their grid
            self._next_slot = self._next_slot + cycle if on_grid else now + cycle

    def _moving(self) -> bool:
        return self._sent != (0.0, 0.0) or self._pending not in (None, (0.0, 0.0))

    # -- threads -----------------------------------------------------------------------------------

    def _read_loop(self) -> None:
        try:
            while not self._stop_threads:
                samples = self._dds.wait(self._reader, _POLL)
                if samples:
                    self._on_odometry(samples[-1], len(samples))
        except Exception as err:  # a bug here must stop the robot now, not at an odometry timeout
            log.exception("robot ros2: odometry thread failed")
            self._lose(f"odometry thread failed ({type(err).__name__}: {err})")

    def _on_odometry(self, sample: Any, count: int) -> None:
        t_ns = time.monotonic_ns()
        with self._state:
            if self._first_odom_ns is None:
                self._first_odom_ns = t_ns
            self._odom = odometry_from_ros(sample, t_ns - self._first_odom_ns)
            self._last_odom = t_ns / _NS
            self._counts["odometry"] += count
        self._first_odom.set()

    def _watch_loop(self) -> None:
        while True:
            with self._io:
                if self._stop_threads:
                    return
                self._io.wait(self._writer_wait(time.monotonic()))
                if self._stop_threads:
                    return
                lost = self._watch_tick(time.monotonic())
            if lost is not None:
                self._lose(lost)

    def _writer_wait(self, now: float) -> float:
        if self._pending is not None:
            return max(0.0, min(_WATCH_PERIOD, self._next_slot - now))
        return _WATCH_PERIOD

    def _watch_tick(self, now: float) -> str | None:
        """One writer step under self._io: odometry timeout, command timeout, or a due command."""
        if self._closing or self._lost is not None:
            return None
        with self._state:
            silent = now - self._last_odom if self._first_odom.is_set() else 0.0
        if silent > self.odom_timeout:
            return f"no odometry for {silent:.2f} s (odometry timeout {self.odom_timeout:g} s)"
        if self._moving() and now - self._last_command > self.command_timeout:
            self._pending = None
            self._publish((0.0, 0.0), now, motion=False)
            self._counts["timeout_stops"] += 1
            log.warning("robot ros2: no command for %.2f s; stopped", now - self._last_command)
        elif self._pending is not None and now >= self._next_slot:
            pair, self._pending = self._pending, None
            self._publish(pair, now, due=True)
        return None

    def _lose(self, reason: str) -> None:
        """Declare the link lost: publish a zero Twist (best effort) and refuse further commands."""
        with self._io:
            if self._lost is not None or self._closing:
                return
            self._lost = reason
            self._pending = None
            with contextlib.suppress(Exception):  # the stop must not raise where the loss is found
                self._publish((0.0, 0.0), time.monotonic(), motion=False)
        log.error("robot ros2: link lost: %s", reason)

    # -- the Robot protocol ------------------------------------------------------------------------

    def command(self, u: float, omega: float, stamp: int) -> CmdVel:
        """Command (u m/s, omega rad/s); return what the robot has been sent, as a CmdVel.

        The command is published now when this cycle has none yet (a stop after motion: always now);
        otherwise it waits for the next cycle, replaced by any newer command. `stamp` (ns) is not
        used (odometry has its own clock).

        Raises:
            RunFailure: the link is lost, or the robot is closed.
        """
        u_c, w_c = (0.0, 0.0) if self._estopped else clamp(u, omega, self.limits)
        pair = (float(u_c), float(w_c))
        with self._io:
            if self._closing:
                raise RunFailure("robot ros2 is closed")
            if self._lost is not None:
                raise RunFailure(f"robot ros2: link lost: {self._lost}")
            now = time.monotonic()
            self._last_command = now
            self._counts["commands"] += 1
            if pair == (0.0, 0.0) and self._moving():
                self._pending = None
                self._publish(pair, now, motion=False)
            elif now >= self._next_slot:
                self._pending = None
                self._publish(pair, now)
            else:
                self._counts["coalesced"] += self._pending is not None
                self._pending = pair
                self._io.notify()
            return CmdVel(*self._sent)

    def odometry(self) -> Odometry | None:
        """The latest odometry (m, rad, m/s, rad/s; frame `odom`), None before the first."""
        with self._state:
            return self._odom

    def counters(self) -> Ros2Counters:
        """What went over DDS so far."""
        return Ros2Counters(**self._counts)

    @property
    def lost(self) -> str | None:
        """Why the link was lost, or None while it is up."""
        return self._lost

    def stop(self) -> None:
        """Publish a zero Twist now (nothing once closed or lost: the loss already sent one)."""
        with self._io:
            if self._closing or self._lost is not None:
                return
            self._pending = None
            self._publish((0.0, 0.0), time.monotonic(), motion=False)

    def estop(self) -> None:
        """Publish a zero Twist; later commands publish zeros (ROS has no e-stop message of its own)."""
        self._estopped = True
        self.stop()

    def close(self) -> None:
        """Publish a zero Twist, wait for its acknowledgement (at most 1 s), leave the domain.

        Idempotent, never raises. Ctrl-C or SIGTERM arriving during close waits until it is done.
        """
        with _signals_deferred():
            with self._io:
                if self._closing:
                    return
                self._closing = True  # from here on no thread and no caller publishes a motion command
                self._pending = None
                self._stop_threads = True
                self._io.notify_all()
            for thread in (self._watchdog, self._reader_thread):
                if thread.is_alive() and thread is not threading.current_thread():
                    thread.join(timeout=2.0)
            try:
                with self._io:
                    self._publish((0.0, 0.0), time.monotonic(), motion=False)
                if not self._dds.flush(self._writer, _ACK_WAIT):
                    log.warning("robot ros2: the final zero Twist was not acknowledged within %g s", _ACK_WAIT)
            except Exception as err:  # DDS errors at exit: say so, the robot's own timeout then stops it
                log.warning("robot ros2: final zero Twist not sent: %s", err)
            self._writer = self._reader = None
            self._dds.close()
            atexit.unregister(self.close)


def _check_options(twist: str, rate: float, *timeouts: float) -> None:
    from soundservo.errors import BadInput

    if twist not in TWIST_KINDS:
        raise BadInput(f"robot ros2: twist must be one of {', '.join(TWIST_KINDS)}, got {twist!r}")
    if not (math.isfinite(rate) and rate > 0):
        raise BadInput(f"robot ros2: the command rate must be > 0 Hz, got {rate}")
    if not all(math.isfinite(t) and t > 0 for t in timeouts):
        raise BadInput(f"robot ros2: timeouts must be > 0 s, got {timeouts}")
