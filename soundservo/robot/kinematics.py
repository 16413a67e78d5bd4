"""Kinematics of the robot carrying the microphone pair (SPEC section 1, paper equation 7): the robot
model (microphone mounting and the assumed source range), the unicycle Jacobian and velocity limits.

Frames: robot frame F_R at the drive axle (REP-103: x forward, y left, z up); microphone frame F_M
at the midpoint M of the pair, at (D_x, 0) in F_R, axes parallel to F_R.

`RobotModel` owns every model parameter (d, c, D_x, l_hat) and its default, as ViSP's `vpPioneer`
owns its camera mounting: the TDOA stage, the tracker, the control law and the simulator are all
handed the same frozen value. Nothing here imports the rest of soundservo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soundservo.errors import BadInput

__all__ = [
    "DEFAULT_LIMITS",
    "DEFAULT_MODEL",
    "P3DX_LIMITS",
    "Limits",
    "RobotModel",
    "check_limits",
    "clamp",
    "robot_jacobian",
]


def robot_jacobian(d_x: float) -> np.ndarray:
    """Jacobian J_r (3x2) mapping the unicycle input (u m/s, omega rad/s) to the twist of F_M.

    The twist of F_M is (v_x, v_y, omega_z) in m/s, m/s, rad/s, expressed in F_M. With M ahead of the
    axle by `d_x` (m), turning left moves M to the left: v_y = d_x * omega. (The paper's equation 7
    writes the same with the microphone axes rotated; see SPEC section 1.)
    """
    return np.array([[1.0, 0.0], [0.0, d_x], [0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class RobotModel:
    """The model of the robot's ears that every stage assumes (SI units).

    Attributes:
        d: microphone spacing (m); paper Fig. 4: 0.31.
        c: speed of sound (m/s); 343.
        d_x: microphone midpoint M ahead of the drive axle (m); not in the paper, SPEC default 0.1.
        l_hat: assumed range from M to each source (m), used by the interaction matrix and the
            tracker's prediction (paper eq. 9 and 21); paper: 1.
    """

    d: float = 0.31
    c: float = 343.0
    d_x: float = 0.1
    l_hat: float = 1.0

    def __post_init__(self) -> None:
        for name in ("d", "c", "l_hat"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise BadInput(f"model {name} must be a positive number, got {value!r}")
        if not math.isfinite(self.d_x):
            raise BadInput(f"model d_x must be a finite number, got {self.d_x!r}")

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


def check_limits(limits: Limits) -> None:
    """Raise BadInput when `limits` exceed the Pioneer 3-DX's physical ones (`P3DX_LIMITS`)."""
    if not limits.within(P3DX_LIMITS):
        raise BadInput(
            f"robot limits {limits.max_u:g} m/s, {math.degrees(limits.max_omega):g} deg/s exceed the "
            f"Pioneer 3-DX's {P3DX_LIMITS.max_u:g} m/s, {math.degrees(P3DX_LIMITS.max_omega):g} deg/s"
        )
