"""Robots without hardware: the kinematic unicycle (`--robot sim`) and the recorder (`--robot none`).

`Unicycle` is the robot around `soundservo.model.UnicycleModel`, the non-holonomic unicycle of the paper (section II)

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

from soundservo.errors import RunFailure
from soundservo.log.records import CmdVel, Odometry
from soundservo.model import DEFAULT_ACCEL, DEFAULT_LIMITS, Accel, Limits, UnicycleModel, clamp, wrap_angle
from soundservo.robot.base import RobotContext

__all__ = ["Accel", "NoRobot", "Unicycle"]


class Unicycle(UnicycleModel, RobotContext):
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
        accel: Accel = DEFAULT_ACCEL,
        latency: float = 0.0,
        *,
        start: int = 0,
    ) -> None:
        super().__init__(pose, accel, latency, start=start)
        self.limits = limits
        self._estopped = False
        self._closed = False

    def advance_to(self, stamp: int) -> Odometry:  # type: ignore[override]
        """Integrate up to `stamp` (ns), applying pending commands when they fall due."""
        super().advance_to(stamp)
        return self.odometry()

    def step(self, dt: float) -> Odometry:  # type: ignore[override]
        """Advance by dt seconds; return the odometry at the new time."""
        super().step(dt)
        return self.odometry()

    # -- the Robot protocol ----------------------------------------------------------------------------

    def command(self, u: float, omega: float, stamp: int) -> CmdVel:
        """Clamp, then schedule (u, omega) at `stamp` + latency; integrates up to `stamp` first."""
        if self._closed:
            raise RunFailure("the simulated robot is closed")
        self.advance_to(stamp)
        u_c, w_c = (0.0, 0.0) if self._estopped else clamp(u, omega, self.limits)
        self.schedule(u_c, w_c)
        return CmdVel(u_c, w_c)

    def odometry(self) -> Odometry:
        """Pose and actual twist at the unicycle's current time, frame `odom`."""
        return Odometry(self.time, self.x, self.y, wrap_angle(self.theta), self.u, self.omega)

    def stop(self) -> None:
        """Command zero velocity (it takes effect after the latency and decelerates)."""
        self.schedule(0.0, 0.0)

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
