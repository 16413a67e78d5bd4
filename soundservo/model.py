"""The pure model: the microphone pair on the robot, its kinematics and Jacobians, limits, ego-motion.

Nothing here knows of robots' drivers, files or terminals; `soundservo.stages`, `soundservo.sim` and
`soundservo.robot` all import it. Conventions (docs/design.md, "Conventions"): robot frame F_R at the drive
axle (REP-103: x forward, y left, z up, omega > 0 turns left); microphone frame F_M at the midpoint M of
the pair, at (D_x, 0) in F_R, axes parallel to F_R; tau = t_right - t_left = A sin(beta), A = d / c,
nu = sqrt(A^2 - tau^2). In front of the pair, with the source at distance l from M,

    dtau/dt = L_tau @ (v_x, v_y, omega_z),   L_tau = [tau nu / (A l),  -nu^2 / (A l),  -nu]

(the paper's eq. 4 with its axes and sign of omega changed to REP-103), and with J_r the unicycle Jacobian
(eq. 7), J_tau = L_tau @ J_r (eq. 12): dtau/dt = (tau nu / (A l)) u - nu (1 + D_x nu / (A l)) omega.

`RobotModel` owns every model parameter (d, c, D_x, l_hat) and its default, as ViSP's `vpPioneer` owns
its camera mounting: the TDOA stage, the tracker, the control law and the simulator are all handed the
same frozen value. `UnicycleModel` is the robot's response to its commands (acceleration limits, latency):
the simulator's robot and the tracker's ego-motion model of eq. 21 are the same integrator.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from soundservo.errors import BadInput
from soundservo.settings import Settings, setting

__all__ = [
    "DEFAULT_ACCEL",
    "DEFAULT_LIMITS",
    "DEFAULT_MODEL",
    "P3DX_LIMITS",
    "Accel",
    "Limits",
    "RobotModel",
    "UnicycleModel",
    "check_limits",
    "clamp",
    "interaction_matrix",
    "nu_of",
    "robot_jacobian",
    "tdoa_jacobian",
    "wrap_angle",
]


def nu_of(tau: np.ndarray | float, a: float) -> np.ndarray:
    """nu = sqrt(A^2 - tau^2) (s), with tau clipped into [-A, A] so that nu is always real."""
    t = np.clip(np.asarray(tau, dtype=np.float64), -a, a)
    return np.sqrt(a * a - t * t)


def interaction_matrix(tau: np.ndarray | float, a: float, l_hat: np.ndarray | float) -> np.ndarray:
    """Stacked interaction matrices L_tau (k x 3) of k TDOAs (s), for ranges l_hat (m) from M.

    Columns: v_x (m/s), v_y (m/s), omega_z (rad/s) of the microphone frame; rows in s per unit.
    """
    t = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    nu = nu_of(t, a)
    ell = np.broadcast_to(np.asarray(l_hat, dtype=np.float64), t.shape)
    return np.column_stack([t * nu / (a * ell), -nu * nu / (a * ell), -nu])


def tdoa_jacobian(tau: np.ndarray | float, a: float, l_hat: np.ndarray | float, d_x: float) -> np.ndarray:
    """J_tau = L_tau @ J_r (k x 2): how k TDOAs (s) move with the robot input (u m/s, omega rad/s).

    Row i is (tau nu / (A l), -nu (1 + D_x nu / (A l))), (paper eq. 12, REP-103 signs).
    """
    return interaction_matrix(tau, a, l_hat) @ robot_jacobian(d_x)


def robot_jacobian(d_x: float) -> np.ndarray:
    """Jacobian J_r (3x2) mapping the unicycle input (u m/s, omega rad/s) to the twist of F_M.

    The twist of F_M is (v_x, v_y, omega_z) in m/s, m/s, rad/s, expressed in F_M. With M ahead of the
    axle by `d_x` (m), turning left moves M to the left: v_y = d_x * omega. (The paper's equation 7
    writes the same with the microphone axes rotated.)
    """
    return np.array([[1.0, 0.0], [0.0, d_x], [0.0, 1.0]])


@dataclass(frozen=True)
class RobotModel(Settings):
    """The model of the robot's ears that every stage assumes (SI units; the `[model]` table)."""

    d: float = setting(0.31, paper=0.31, unit="m", gt=0, help="Microphone spacing d; A = d / c bounds every TDOA.")
    c: float = setting(343.0, paper=343.0, unit="m/s", gt=0, help="Speed of sound c.")
    d_x: float = setting(
        0.1, paper=0.1, unit="m", help="D_x: the microphones' midpoint M ahead of the drive axle (not in the paper)."
    )
    l_hat: float = setting(
        1.0, paper=1.0, unit="m", gt=0, help="l_hat: assumed range from M to each source (paper eqs. 9 and 21)."
    )

    @property
    def a(self) -> float:
        """A = d / c (s), the largest physical |tau|."""
        return self.d / self.c

    @property
    def jacobian(self) -> np.ndarray:
        """J_r (3x2) of this mounting: (u, omega) -> twist of F_M (see `robot_jacobian`)."""
        return robot_jacobian(self.d_x)


DEFAULT_MODEL = RobotModel()


@dataclass(frozen=True, slots=True)
class Limits:
    """Velocity limits of a robot command.

    Attributes:
        max_u: largest |u| (m/s); 0.3 by default.
        max_omega: largest |omega| (rad/s); 45 deg/s by default.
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


DEFAULT_LIMITS = Limits()  # the paper's Pioneer limits: 0.3 m/s, 45 deg/s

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


def check_limits(limits: Limits) -> None:
    """Raise BadInput when `limits` exceed the Pioneer 3-DX's physical ones (`P3DX_LIMITS`)."""
    if not limits.within(P3DX_LIMITS):
        raise BadInput(
            f"robot limits {limits.max_u:g} m/s, {math.degrees(limits.max_omega):g} deg/s exceed the "
            f"Pioneer 3-DX's {P3DX_LIMITS.max_u:g} m/s, {math.degrees(P3DX_LIMITS.max_omega):g} deg/s"
        )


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


def wrap_angle(theta: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    w = math.remainder(theta, 2 * math.pi)
    return math.pi if w == -math.pi else w


DEFAULT_ACCEL = Accel()


class UnicycleModel:
    """The unicycle x' = u cos(theta), y' = u sin(theta), theta' = omega at the drive axle, whose actual
    (u, omega) ramp towards the commanded ones at bounded accelerations, each command taking effect
    `latency` seconds after it is given. Time is a clock in ns advanced by `advance_to` or `step`, so a
    run is deterministic.

    Args:
        pose: initial (x m, y m, theta rad) of the drive axle in frame `odom`.
        accel: acceleration limits of the actual velocities.
        latency: seconds between `schedule()` and the command taking effect (>= 0).
        start: the initial time (ns).
    """

    def __init__(
        self,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        accel: Accel = DEFAULT_ACCEL,
        latency: float = 0.0,
        *,
        start: int = 0,
    ) -> None:
        if not (math.isfinite(latency) and latency >= 0):
            raise BadInput(f"command latency must be >= 0 s, got {latency}")
        self.accel = accel
        self.latency = latency
        self.x, self.y, self.theta = (float(v) for v in pose)
        self.u = self.omega = 0.0
        self._target = (0.0, 0.0)
        self._pending: deque[tuple[int, float, float]] = deque()
        self._time = int(start)

    @property
    def time(self) -> int:
        """The unicycle's clock (ns)."""
        return self._time

    def advance_to(self, stamp: int) -> None:
        """Integrate up to `stamp` (ns), applying pending commands when they fall due."""
        while self._pending and self._pending[0][0] <= stamp:
            due, u, omega = self._pending.popleft()
            self._integrate(max(0, due - self._time) / _NS)
            self._time = max(self._time, due)
            self._target = (u, omega)
        if stamp > self._time:
            self._integrate((stamp - self._time) / _NS)
            self._time = stamp

    def step(self, dt: float) -> None:
        """Advance by dt seconds."""
        if dt < 0:
            raise ValueError(f"step must be >= 0 s, got {dt}")
        self.advance_to(self._time + round(dt * _NS))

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

    def schedule(self, u: float, omega: float) -> None:
        """Command (u m/s, omega rad/s) now; it takes effect `latency` seconds later (no clamping here)."""
        self._pending.append((self._time + round(self.latency * _NS), u, omega))
