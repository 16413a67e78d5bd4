"""What every robot is to soundservo: the `Robot` protocol, velocity limits and `open_robot`.

Three kinds stand behind the protocol (SPEC section 6):

- `"sim"`: a kinematic unicycle with acceleration limits and an optional command latency, integrated
  on the `stamp` clock given to `command()`, so offline runs are deterministic
  (`soundservo.robot.unicycle.Unicycle`);
- `"none"`: records the commands only, has no odometry (`soundservo.robot.unicycle.NoRobot`);
- a serial device path (`/dev/ttyUSB0`, 9600 baud by default) or any pyserial URL
  (`socket://HOST:8101` for the vendor simulator or a serial-over-TCP bridge, `loop://`): a Pioneer
  3-DX over ARCOS (`soundservo.robot.driver.ArcosRobot`).

Every robot is a context manager whose `__exit__` calls `close()` on every path. Minimal loop::

    with open_robot("socket://127.0.0.1:8101") as robot:
        for stamp, (u, omega) in commands:
            sent = robot.command(u, omega, stamp)       # clamped, sent, returned
            odom = robot.odometry()
"""

from __future__ import annotations

import inspect
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, Self, runtime_checkable

from soundservo.errors import BadInput

if TYPE_CHECKING:
    from collections.abc import Callable
    from types import TracebackType

    from soundservo.log.records import CmdVel, Odometry

__all__ = [
    "DEFAULT_LIMITS",
    "P3DX_LIMITS",
    "Limits",
    "Robot",
    "RobotContext",
    "check_limits",
    "clamp",
    "open_robot",
]


@dataclass(frozen=True, slots=True)
class Limits:
    """Velocity limits of a robot command.

    Attributes:
        max_u: largest |u| (m/s); SPEC default 0.3.
        max_omega: largest |omega| (rad/s); SPEC default 45 deg/s.
    """

    max_u: float = 0.3
    max_omega: float = math.radians(45)

    def __post_init__(self) -> None:
        for name in ("max_u", "max_omega"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise BadInput(f"robot limit {name} must be a positive number, got {value}")

    def within(self, other: Limits) -> bool:
        """True when both limits are no larger than `other`'s."""
        return self.max_u <= other.max_u and self.max_omega <= other.max_omega

    def intersect(self, other: Limits) -> Limits:
        """The tighter of both limits, component by component."""
        return Limits(min(self.max_u, other.max_u), min(self.max_omega, other.max_omega))


DEFAULT_LIMITS = Limits()  # SPEC section 4: 0.3 m/s, 45 deg/s

# Physical limits of a Pioneer 3-DX: the spec-sheet top speed (~1.2 m/s) and the parameter file's
# rotation ceiling rounded down to 300 deg/s (reference section 7). The firmware's CONFIGpac maxima
# tighten these further when the driver reads them.
P3DX_LIMITS = Limits(max_u=1.2, max_omega=math.radians(300))


def clamp(u: float, omega: float, limits: Limits) -> tuple[float, float]:
    """Scale (u m/s, omega rad/s) by one factor so both fit `limits`, keeping the vector's direction.

    Non-finite inputs give (0, 0): a NaN from a singular law must stop the robot, not move it.
    """
    if not (math.isfinite(u) and math.isfinite(omega)):
        return 0.0, 0.0
    scale = max(abs(u) / limits.max_u, abs(omega) / limits.max_omega, 1.0)
    # Divide, then clip against rounding so the result never exceeds a limit by an ulp.
    u_c = max(-limits.max_u, min(limits.max_u, u / scale))
    w_c = max(-limits.max_omega, min(limits.max_omega, omega / scale))
    return u_c, w_c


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


def check_limits(limits: Limits) -> None:
    """Raise BadInput when `limits` exceed the Pioneer 3-DX's physical ones (`P3DX_LIMITS`)."""
    if not limits.within(P3DX_LIMITS):
        raise BadInput(
            f"robot limits {limits.max_u:g} m/s, {math.degrees(limits.max_omega):g} deg/s exceed the "
            f"Pioneer 3-DX's {P3DX_LIMITS.max_u:g} m/s, {math.degrees(P3DX_LIMITS.max_omega):g} deg/s"
        )


def _is_serial_spec(spec: str) -> bool:
    return "://" in spec or spec.startswith(("/", ".")) or os.sep in spec or spec.upper().startswith("COM")


def open_robot(spec: str, *, limits: Limits = DEFAULT_LIMITS, **options: Any) -> Robot:
    """Open the robot named by `spec`: "sim", "none", a serial device path or a pyserial URL.

    Args:
        spec: "sim", "none", "/dev/ttyUSB0", "socket://HOST:PORT", "loop://", ...
        limits: the user's velocity limits; above the Pioneer 3-DX's physical ones -> BadInput.
        options: passed to the robot's constructor: for "sim" `pose`, `accel`, `latency`, `start`
            (see `Unicycle`); for a device `baud`, `bauds`, `hostbaud`, timeouts and retries (see
            `ArcosRobot.connect`).

    Raises:
        BadInput: unknown spec or option, limits too high, a device that does not exist.
        RunFailure: a device or endpoint that does not answer ARCOS after the retries.
    """
    check_limits(limits)
    # Imported here: unicycle imports this module, and the driver pulls in pyserial.
    if spec == "sim":
        from soundservo.robot.unicycle import Unicycle

        return _build(Unicycle, spec, limits=limits, **options)
    if spec == "none":
        from soundservo.robot.unicycle import NoRobot

        return _build(NoRobot, spec, limits=limits, **options)
    if not _is_serial_spec(spec):
        raise BadInput(f"robot {spec!r}: expected 'sim', 'none', a device path or a pyserial URL")
    from soundservo.robot.driver import ArcosRobot

    return _build(ArcosRobot.connect, spec, spec, limits=limits, **options)


def _build(factory: Callable[..., Robot], spec: str, *args: Any, **options: Any) -> Robot:
    """Call factory, turning options it does not take into BadInput (not a TypeError from inside)."""
    try:
        inspect.signature(factory).bind(*args, **options)
    except TypeError as err:
        raise BadInput(f"robot {spec!r}: {err}") from err
    return factory(*args, **options)
