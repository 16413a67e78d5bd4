"""What every robot is to soundservo: the `Robot` protocol, velocity limits and `open_robot`.

Three kinds stand behind the protocol (docs/design.md, "Robot"):

- `"sim"`: a kinematic unicycle with acceleration limits and an optional command latency, integrated
  on the `stamp` clock given to `command()`, so offline runs are deterministic
  (`soundservo.robot.unicycle.Unicycle`);
- `"none"`: records the commands only, has no odometry (`soundservo.robot.unicycle.NoRobot`);
- a serial device path (`/dev/ttyUSB0`, 9600 baud by default) or any pyserial URL
  (`socket://HOST:8101` for the vendor simulator or a serial-over-TCP bridge, `loop://`): a Pioneer
  3-DX over ARCOS (`soundservo.robot.driver.ArcosRobot`);
- `"ros2"`: any ROS 2 robot, over DDS: `geometry_msgs/msg/Twist` on `cmd_vel`, `nav_msgs/msg/Odometry`
  from `odom` (`soundservo.robot.ros2.Ros2Robot`, the optional `ros2` extra).

Every robot is a context manager whose `__exit__` calls `close()` on every path. Minimal loop::

    with open_robot("socket://127.0.0.1:8101") as robot:
        for stamp, (u, omega) in commands:
            sent = robot.command(u, omega, stamp)       # clamped, sent, returned
            odom = robot.odometry()
"""

from __future__ import annotations

import importlib
import inspect
import os
from typing import TYPE_CHECKING, Any, Protocol, Self, runtime_checkable

from soundservo.errors import BadInput
from soundservo.model import DEFAULT_LIMITS, P3DX_LIMITS, Limits, check_limits, clamp

if TYPE_CHECKING:
    from collections.abc import Callable
    from types import TracebackType

    from soundservo.log.records import CmdVel, Odometry

__all__ = [
    "DEFAULT_LIMITS",
    "P3DX_LIMITS",
    "ROBOT_KINDS",
    "Limits",
    "Robot",
    "RobotContext",
    "check_limits",
    "clamp",
    "open_robot",
    "robot_kind",
]


@runtime_checkable
class Robot(Protocol):
    """A differential-drive robot commanded in (u m/s, omega rad/s), REP-103 (omega > 0 turns left).

    Attributes:
        limits: the limits `command()` clamps to.
    """

    limits: Limits

    def command(self, u: float, omega: float, stamp: int) -> CmdVel:
        """Clamp (keeping the direction of (u, omega)), send, and return what was sent.

        `stamp` (ns) is the time of the data the command answers, on the audio sample clock.
        """
        ...

    def odometry(self) -> Odometry | None:
        """Latest pose (m, rad) and twist (m/s, rad/s) in frame `odom`, or None if there is none."""
        ...

    def stop(self) -> None:
        """Command zero velocity (VEL 0, RVEL 0)."""
        ...

    def estop(self) -> None:
        """Emergency stop (maximum deceleration); motion stays refused until `close()`."""
        ...

    def close(self) -> None:
        """Stop and release the robot (VEL 0, RVEL 0, ENABLE 0, CLOSE); idempotent."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class RobotContext:
    """Mixin giving a robot the context-manager behaviour: `__exit__` always calls `close()`."""

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _is_serial_spec(spec: str) -> bool:
    return "://" in spec or spec.startswith(("/", ".")) or os.sep in spec or spec.upper().startswith("COM")


# The robot kinds behind `open_robot`: spec -> "module:factory", imported only when asked for (the
# driver pulls in pyserial; the unicycle and the driver import this module, never the reverse).
ROBOT_KINDS: dict[str, str] = {
    "sim": "soundservo.robot.unicycle:Unicycle",
    "none": "soundservo.robot.unicycle:NoRobot",
    "serial": "soundservo.robot.driver:ArcosRobot.connect",
    "ros2": "soundservo.robot.ros2:Ros2Robot.connect",
}


def robot_kind(spec: str) -> str:
    """The `ROBOT_KINDS` key of a robot spec; BadInput for a spec that names none."""
    if spec in ROBOT_KINDS and spec != "serial":
        return spec
    if _is_serial_spec(spec):
        return "serial"
    raise BadInput(f"robot {spec!r}: expected 'sim', 'none', 'ros2', a device path or a pyserial URL")


def _factory(kind: str) -> Callable[..., Robot]:
    module, _, attr = ROBOT_KINDS[kind].partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj  # type: ignore[no-any-return]


def open_robot(spec: str, *, limits: Limits = DEFAULT_LIMITS, **options: Any) -> Robot:
    """Open the robot named by `spec`: "sim", "none", "ros2", a serial device path or a pyserial URL.

    Args:
        spec: "sim", "none", "ros2", "/dev/ttyUSB0", "socket://HOST:PORT", "loop://", ...
        limits: the user's velocity limits; above the Pioneer 3-DX's physical ones -> BadInput.
        options: passed to the robot's constructor: for "sim" `pose`, `accel`, `latency`, `start`
            (see `Unicycle`); for a device `baud`, `bauds`, `hostbaud`, timeouts and retries (see
            `ArcosRobot.connect`); for "ros2" `namespace`, `twist`, `rate` and timeouts (see
            `Ros2Robot.connect`).

    Raises:
        BadInput: unknown spec or option, limits too high, a device that does not exist, the `ros2`
            extra not installed.
        RunFailure: a device or endpoint that does not answer ARCOS after the retries; no ROS 2
            odometry within the connect timeout.
    """
    check_limits(limits)
    kind = robot_kind(spec)
    args = (spec,) if kind == "serial" else ()
    return _build(_factory(kind), spec, *args, limits=limits, **options)


def _build(factory: Callable[..., Robot], spec: str, *args: Any, **options: Any) -> Robot:
    """Call factory, turning options it does not take into BadInput (not a TypeError from inside)."""
    try:
        inspect.signature(factory).bind(*args, **options)
    except TypeError as err:
        raise BadInput(f"robot {spec!r}: {err}") from err
    return factory(*args, **options)
