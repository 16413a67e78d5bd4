"""Face the speaker and stop at a distance, by ear: the distance feature's interaction
matrix and the task that stacks it with the TDOA.

The distance feature s (dB, `stages.distance`) is modelled as s = s_0 - 20 kappa log10(l), l the range
from the pair's midpoint M to the source (an ideal direct-to-reverberant ratio falls as 1 / l^2:
kappa = 1). For a source in front of the pair at bearing beta (cos beta = nu / A, sin beta = tau / A),
M moving with the twist (v_x, v_y, omega_z) of its frame changes the range by
dl/dt = -(v_x cos beta + v_y sin beta), and a turn does not change it, so

    ds/dt = L_s @ (v_x, v_y, omega_z),   L_s = (20 kappa / (ln 10 l)) [cos beta, sin beta, 0],

and with the robot Jacobian J_r (`soundservo.model.robot_jacobian`): J_s = L_s J_r
= (20 kappa / (ln 10 l)) [cos beta, D_x sin beta].

The task stacks the TDOA row (features.tdoa_jacobian) and J_s into a 2 x 2 J and applies each row its
own gain, since the errors have different units (s, dB):

    (u, omega) = -J^-1 (lambda_tau(|e_tau|) e_tau, lambda_d e_s),   e_tau = tau - tau*, e_s = s - s*.

Face first: the distance row is driven only once |e_tau| < gate (and until it exceeds twice the gate):
before that the robot only turns (the TDOA law, u = 0), because behind the pair the model's sign of
cos beta is wrong and driving would take the robot away. The command is clipped per component (u to
max_u, omega to max_omega): a far goal saturates u, and scaling omega down with it would slow the
turn that keeps the speaker in front.
"""

from __future__ import annotations

import math

import numpy as np

from soundservo.log.records import CmdVel, Distance
from soundservo.model import Limits, RobotModel
from soundservo.stages.control import ServoStep, pseudo_inverse
from soundservo.stages.distance import DistanceConfig
from soundservo.stages.features import nu_of, tdoa_jacobian

__all__ = ["Approach", "distance_interaction", "distance_jacobian", "stacked_command"]

_DB = 20.0 / math.log(10.0)  # d(20 log10 l) / d(ln l)


def distance_interaction(tau: float, a: float, l_hat: float, slope: float = 1.0) -> np.ndarray:
    """L_s (1 x 3): how the distance feature (dB) moves with the twist (v_x m/s, v_y m/s, omega rad/s) of F_M.

    Args:
        tau: the source's TDOA (s), in [-A, A] (clipped); the bearing is in front of the pair.
        a: A = d / c (s).
        l_hat: range from M to the source (m).
        slope: kappa, the feature's fall in units of 20 log10 l.
    """
    t = float(np.clip(tau, -a, a))
    k = slope * _DB / l_hat
    return np.array([[k * float(nu_of(t, a)) / a, k * t / a, 0.0]])


def distance_jacobian(tau: float, a: float, l_hat: float, d_x: float, slope: float = 1.0) -> np.ndarray:
    """J_s = L_s J_r (1 x 2): dB per (u m/s, omega rad/s), M at D_x ahead of the axle."""
    return distance_interaction(tau, a, l_hat, slope) @ np.array([[1.0, 0.0], [0.0, d_x], [0.0, 1.0]])


def stacked_command(
    e_tau: float, e_s: float, tau: float, a: float, robot: RobotModel, lam_tau: float, lam_d: float,
    slope: float, limits: Limits,
) -> tuple[float, float]:  # fmt: skip
    """(u m/s, omega rad/s) of the stacked task: -J^-1 (lam_tau e_tau, lam_d e_s), clipped per component.

    Args:
        e_tau: tau - tau* (s); e_s: s - s* (dB).
        tau: the current TDOA (s), where both rows are evaluated; robot: d_x and l_hat.
        lam_tau: the TDOA row's gain (1/s), the servo's lambda(|e_tau|); lam_d: the distance row's (1/s).
    """
    J = np.vstack([
        tdoa_jacobian(tau, a, robot.l_hat, robot.d_x),
        distance_jacobian(tau, a, robot.l_hat, robot.d_x, slope),
    ])  # fmt: skip
    J_pinv, _ = pseudo_inverse(J)
    u, omega = (-J_pinv @ np.array([lam_tau * e_tau, lam_d * e_s])).tolist()
    if not (math.isfinite(u) and math.isfinite(omega)):
        return 0.0, 0.0
    return float(np.clip(u, -limits.max_u, limits.max_u)), float(np.clip(omega, -limits.max_omega, limits.max_omega))


class Approach:
    """The servo's distance task: the latest /distance, the gate, and the stacked command.

    Args:
        config: the distance config; its `desired` (s*, dB) must be set.
    """

    def __init__(self, config: DistanceConfig) -> None:
        if config.desired is None or not math.isfinite(config.desired):
            raise ValueError("the distance task needs a desired distance feature (dB), from a goal recording")
        self.config = config
        self.latest: Distance | None = None
        self.active = False
        self.last_error: float | None = None

    def observe(self, record: Distance) -> None:
        """Keep the newest finite /distance value."""
        if math.isfinite(record.value):
            self.latest = record

    def command(self, step: ServoStep, tau: float, a: float, robot: RobotModel, limits: Limits) -> CmdVel:
        """The command for this window, given the TDOA law's step (its error, gain and command).

        Until the speaker is faced (|e_tau| < gate) or while no /distance has come, the TDOA law's own
        command with u = 0 stands.
        """
        c = self.config
        e_tau = float(step.error[0])
        self.active = abs(e_tau) < (2.0 if self.active else 1.0) * c.gate
        if self.latest is None or not self.active:
            return CmdVel(0.0, step.command[1])
        e_s = self.latest.value - c.desired  # type: ignore[operator]
        self.last_error = e_s
        u, omega = stacked_command(e_tau, e_s, tau, a, robot, step.lam, c.gain, c.slope, limits)
        return CmdVel(u, omega)
