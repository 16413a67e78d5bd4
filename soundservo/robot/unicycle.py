"""Robots without hardware: the kinematic unicycle (`--robot sim`) and the recorder (`--robot none`).

`Unicycle` integrates the non-holonomic unicycle of the paper (section II, SPEC section 1)

    x' = u cos(theta),  y' = u sin(theta),  theta' = omega

at the drive axle, with the actual (u, omega) ramping towards the commanded ones at bounded
accelerations, and each command taking effect `latency` seconds after it is given. Time is the
`stamp` clock passed to `command()` (ns, the audio sample clock), or advanced explicitly with
`step(dt)`, so an offline run is deterministic. Minimal use::

    robot = Unicycle((0.0, 0.0, 0.0), Limits(), Accel(0.3, math.radians(100)), latency=0.05)
    robot.command(0.2, 0.1, stamp=0)
    odom = robot.step(0.1)          # pose and twist 100 ms later
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from soundservo.errors import BadInput, RunFailure
from soundservo.log.records import CmdVel, Odometry
from soundservo.robot.base import RobotContext
from soundservo.robot.kinematics import DEFAULT_LIMITS, Limits, clamp

__all__ = ["Accel", "NoRobot", "Unicycle"]

_NS = 1_000_000_000
_RAMP_STEP = 0.002  # s: sub-step while a velocity ramps (pose error O(step^2), far below a mm)


@dataclass(frozen=True, slots=True)
class Accel:
    """Acceleration limits: linear (m/s^2) and angular (rad/s^2); math.inf for none.

    Defaults are the P3-DX firmware's TransAccel 300 mm/s^2 and RotAccel 100 deg/s^2.
    """

    linear: float = 0.3
    angular: float = math.radians(100)

    def __post_init__(self) -> None:
        for name in ("linear", "angular"):
            value = getattr(self, name)
            if math.isnan(value) or value <= 0:
                raise BadInput(f"acceleration limit {name} must be positive, got {value}")


def _ramp(v: float, target: float, a: float, dt: float) -> float:
    """Velocity after dt seconds of moving from v towards target at rate a."""
    step = a * dt
    return target if abs(target - v) <= step else v + math.copysign(step, target - v)


def _arc(pose: tuple[float, float, float], u: float, omega: float, dt: float) -> tuple[float, float, float]:
    """Exact unicycle motion for constant (u, omega) over dt: a chord of the arc at the mid heading."""
    x, y, theta = pose
    half = 0.5 * omega * dt
    sinc = math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0
    chord = u * dt * sinc
    mid = theta + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), theta + omega * dt


def _wrap(theta: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    w = math.remainder(theta, 2 * math.pi)
    return math.pi if w == -math.pi else w


class Unicycle(RobotContext):
    """A kinematic unicycle robot with acceleration limits and command latency (a `Robot`).

    Args:
        pose: initial (x m, y m, theta rad) of the drive axle in frame `odom`.
        limits: velocity limits `command()` clamps to (keeping the direction of (u, omega)).
        accel: acceleration limits of the actual velocities.
        latency: seconds between `command()` and the command taking effect (>= 0).
        start: the initial time (ns).
    """

    def __init__(
        self,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        limits: Limits = DEFAULT_LIMITS,
        accel: Accel = Accel(),
        latency: float = 0.0,
        *,
        start: int = 0,
    ) -> None:
        if not (math.isfinite(latency) and latency >= 0):
            raise BadInput(f"command latency must be >= 0 s, got {latency}")
        self.limits = limits
        self.accel = accel
        self.latency = latency
        self.x, self.y, self.theta = (float(v) for v in pose)
        self.u = self.omega = 0.0
        self._target = (0.0, 0.0)
        self._pending: deque[tuple[int, float, float]] = deque()
        self._time = int(start)
        self._estopped = False
        self._closed = False

    @property
    def time(self) -> int:
        """The unicycle's clock (ns)."""
        return self._time

    # -- integration ---------------------------------------------------------------------------------

    def advance_to(self, stamp: int) -> Odometry:
        """Integrate up to `stamp` (ns), applying pending commands when they fall due."""
        while self._pending and self._pending[0][0] <= stamp:
            due, u, omega = self._pending.popleft()
            self._integrate(max(0, due - self._time) / _NS)
            self._time = max(self._time, due)
            self._target = (u, omega)
        if stamp > self._time:
            self._integrate((stamp - self._time) / _NS)
            self._time = stamp
        return self.odometry()

    def step(self, dt: float) -> Odometry:
        """Advance by dt seconds; return the odometry at the new time."""
        if dt < 0:
            raise ValueError(f"step must be >= 0 s, got {dt}")
        return self.advance_to(self._time + round(dt * _NS))

    def _integrate(self, dt: float) -> None:
        u_t, w_t = self._target
        while dt > 0:
            # Time left on each velocity ramp; an infinite acceleration jumps at once.
            t_u = abs(u_t - self.u) / self.accel.linear
            t_w = abs(w_t - self.omega) / self.accel.angular
            if t_u == 0:
                self.u = u_t
            if t_w == 0:
                self.omega = w_t
            ramps = [t for t in (t_u, t_w) if t > 0]
            # Sub-steps end where a ramp ends, so velocities are linear inside each one.
            h = min(dt, _RAMP_STEP, *ramps) if ramps else dt
            u1 = _ramp(self.u, u_t, self.accel.linear, h)
            w1 = _ramp(self.omega, w_t, self.accel.angular, h)
            # Midpoint velocities over the sub-step: exact for constant velocities, O(h^2) on ramps.
            self.x, self.y, self.theta = _arc(
                (self.x, self.y, self.theta), 0.5 * (self.u + u1), 0.5 * (self.omega + w1), h
            )
            self.u, self.omega = u1, w1
            dt -= h

    # -- the Robot protocol ----------------------------------------------------------------------------

    def command(self, u: float, omega: float, stamp: int) -> CmdVel:
        """Clamp, then schedule (u, omega) at `stamp` + latency; integrates up to `stamp` first."""
        if self._closed:
            raise RunFailure("the simulated robot is closed")
        self.advance_to(stamp)
        u_c, w_c = (0.0, 0.0) if self._estopped else clamp(u, omega, self.limits)
        self._pending.append((self._time + round(self.latency * _NS), u_c, w_c))
        return CmdVel(u_c, w_c)

    def odometry(self) -> Odometry:
        """Pose and actual twist at the unicycle's current time, frame `odom`."""
        return Odometry(self._time, self.x, self.y, _wrap(self.theta), self.u, self.omega)

    def stop(self) -> None:
        """Command zero velocity (it takes effect after the latency and decelerates)."""
        self._pending.append((self._time + round(self.latency * _NS), 0.0, 0.0))

    def estop(self) -> None:
        """Stop at once (no latency, no ramp) and refuse motion until closed."""
        self._estopped = True
        self._pending.clear()
        self._target = (0.0, 0.0)
        self.u = self.omega = 0.0

    def close(self) -> None:
        """Stop; idempotent. Further `command()` calls raise RunFailure."""
        if not self._closed:
            self.stop()
            self._closed = True


class NoRobot(RobotContext):
    """`--robot none`: clamps and records the commands, moves nothing, has no odometry.

    Attributes:
        commands: every (stamp ns, CmdVel) sent, in order; stop() and close() record CmdVel(0, 0).
    """

    def __init__(self, limits: Limits = DEFAULT_LIMITS) -> None:
        self.limits = limits
        self.commands: list[tuple[int, CmdVel]] = []
        self._last_stamp = 0
        self._estopped = False
        self._closed = False

    def command(self, u: float, omega: float, stamp: int) -> CmdVel:
        if self._closed:
            raise RunFailure("the robot 'none' is closed")
        u_c, w_c = (0.0, 0.0) if self._estopped else clamp(u, omega, self.limits)
        sent = CmdVel(u_c, w_c)
        self._last_stamp = stamp
        self.commands.append((stamp, sent))
        return sent

    def odometry(self) -> None:
        return None

    def stop(self) -> None:
        self.commands.append((self._last_stamp, CmdVel(0.0, 0.0)))

    def estop(self) -> None:
        self._estopped = True
        self.stop()

    def close(self) -> None:
        if not self._closed:
            self.stop()
            self._closed = True
