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

The probe (`probe`): tau = 0 is heard both with the speaker in front and behind, and a sound that turns
with the robot (its own fan) stays at tau = 0 whatever the robot does. So before it first drives, once
faced for FACE_HOLD, the robot turns left by PROBE_TURN and stops: a source in front moves right, tau
falls by about A sin(PROBE_TURN) (equation 21 with u = 0: dtau/dt = -nu (1 + D_x nu / (A l)) omega); a
source behind moves the other way (its Jacobian has the opposite sign of nu), and the TDOA law, now off
its unstable rear equilibrium, turns the robot round; a TDOA that does not move, twice in a row, is no
source in the room, and the robot turns half round (open loop) to hear the speaker elsewhere. Driving starts once a
probe saw a source in front (or after PROBE_TRIES probes, so that a run does not stand still forever).

Arriving (`hold` > 0): the feature lags the range (its spectra average over `smoothing`) and reads low
while the robot moves, and one window of it is noisy, so the moving law alone stops short or wanders.
When the driving robot's feature comes within the tolerance of s* (or passes it) it stops (u = 0; the
TDOA law keeps turning), forgets the motion for `smoothing`, and averages e_s over `hold`: a mean
within the tolerance stays (the mean keeps averaging); beyond it the robot steps straight by the range
the feature's measured fall gives for it, -mean / (20 STEP_SLOPE / (ln 10 l_hat)) m, at STEP_SPEED,
and holds again; a step longer than STEP_MAX hands back to the moving law.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from soundservo.log.records import CmdVel, Distance
from soundservo.model import Limits, RobotModel
from soundservo.stages.control import ServoStep, pseudo_inverse
from soundservo.stages.distance import DistanceConfig
from soundservo.stages.features import nu_of, tdoa_jacobian

__all__ = ["Approach", "Phase", "distance_interaction", "distance_jacobian", "probe_verdict", "stacked_command"]

_DB = 20.0 / math.log(10.0)  # d(20 log10 l) / d(ln l)

FACE_HOLD = 0.5  # s faced (|e_tau| < gate) before the probe: the tracker has settled on the TDOA
PROBE_TURN = math.radians(15.0)  # rad: the probe's turn, tau moves by A sin 15 deg = 0.26 A
PROBE_RATE = math.radians(30.0)  # rad/s while probing: a third of the Pioneer's limit, little overshoot
PROBE_SETTLE = 0.6  # s still after the probe's turn (latency, acceleration, the tracker's lag)
PROBE_SHARE = 0.4  # of the expected |delta tau|: the robot turns less than commanded (acceleration)
PROBE_TRIES = 4  # probes before driving anyway
STEP_SPEED = 0.1  # m/s of a correcting step
# kappa of a correcting step's range: the DRR from the coherence falls about 2.8 dB per doubling near
# 1 m (docs/benchmarks.md, "Distance"), kappa = 0.46, the ideal feature 6 dB (kappa = 1). Between the
# two, a step corrects 0.66 of the error of the one and 1.43 of the other's: both converge.
STEP_SLOPE = 0.7
STEP_MAX = 0.5  # m: a longer correction goes back to the moving law


class Phase(enum.Enum):
    """Where the distance task is (see the module doc)."""

    FACE = "face"  # turn only, until faced
    PROBE = "probe"  # the small turn that tells front from behind
    TURN = "turn"  # half a turn, open loop: the probe heard no source in the room
    DRIVE = "drive"  # the stacked law
    HOLD = "hold"  # stopped at the goal, averaging the feature
    STEP = "step"  # a straight correcting step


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


def probe_verdict(delta_tau: float, a: float, turn: float = PROBE_TURN) -> int:
    """+1: the tracked TDOA moved as a source in front when the robot turned left by `turn` (rad);
    -1: as one behind; 0: it did not move (a sound that turns with the robot). `delta_tau` (s) is the
    TDOA after the turn minus before it, `a` = A (s)."""
    expected = a * math.sin(turn)  # |delta tau| of a source straight ahead or behind, far field
    if delta_tau < -PROBE_SHARE * expected:
        return 1
    return -1 if delta_tau > PROBE_SHARE * expected else 0


class Approach:
    """The servo's distance task: the latest /distance, the phases (face, probe, drive, hold, step) and
    the stacked command (see the module doc). One `command` per TDOA window of `config.window` s.

    Args:
        config: the distance config; its `desired` (s*, dB) must be set.
    """

    def __init__(self, config: DistanceConfig) -> None:
        if config.desired is None or not math.isfinite(config.desired):
            raise ValueError("the distance task needs a desired distance feature (dB), from a goal recording")
        self.config = config
        self.latest: Distance | None = None
        self.active = False  # faced: |e_tau| under the gate (twice the gate once in)
        self.last_error: float | None = None
        self.phase = Phase.FACE
        self.verdicts: list[int] = []  # each probe's verdict, in order
        self._count = 0  # windows in the current phase (FACE: windows faced in a row)
        self._taus: list[float] = []  # tracked TDOAs (s) of the phase, for the probe
        self._sum = 0.0  # HOLD: sum of e_s (dB) after the settle, and how many windows
        self._n = 0
        self._step = 0.0  # STEP: the signed range (m) to drive, forward > 0
        self._side = 0  # DRIVE: the side of s* the feature was on (+1 above the tolerance, -1 below)

    def observe(self, record: Distance) -> None:
        """Keep the newest finite /distance value."""
        if math.isfinite(record.value):
            self.latest = record

    def _windows(self, seconds: float) -> int:
        return max(1, round(seconds / self.config.window))

    def _enter(self, phase: Phase) -> None:
        self.phase, self._count, self._taus, self._sum, self._n, self._side = phase, 0, [], 0.0, 0, 0

    def command(self, step: ServoStep, tau: float, a: float, robot: RobotModel, limits: Limits) -> CmdVel:
        """The command for this window, given the TDOA law's step (its error, gain and command).

        Until the speaker is faced (|e_tau| < gate) or while no /distance has come, the TDOA law's own
        command with u = 0 stands.
        """
        c = self.config
        e_tau = float(step.error[0])
        self.active = abs(e_tau) < (2.0 if self.active else 1.0) * c.gate
        turn_only = CmdVel(0.0, step.command[1])
        if self.latest is None:
            return turn_only
        e_s = self.latest.value - c.desired  # type: ignore[operator]
        self._count += 1
        if self.phase is Phase.FACE:
            face = self._face(tau, turn_only)
            if self.phase is not Phase.DRIVE:
                return face
        if self.phase is Phase.PROBE:
            return self._probe(tau, a, limits)
        if self.phase is Phase.TURN:
            if self._count >= self._windows(math.pi / limits.max_omega):
                self._enter(Phase.FACE)
            return CmdVel(0.0, limits.max_omega)
        if not self.active:
            return turn_only
        self.last_error = e_s
        if self.phase is Phase.HOLD:
            return self._hold(e_s, robot, turn_only)
        if self.phase is Phase.STEP:
            if self._count >= self._windows(abs(self._step) / STEP_SPEED):
                self._enter(Phase.HOLD)
            return CmdVel(math.copysign(STEP_SPEED, self._step), step.command[1])
        side = 0 if abs(e_s) <= c.tolerance else (1 if e_s > 0 else -1)
        if c.hold > 0 and side in (0, -self._side):  # reached (or passed) the goal's feature
            self._enter(Phase.HOLD)
            return turn_only
        self._side = side
        u, omega = stacked_command(e_tau, e_s, tau, a, robot, step.lam, c.gain, c.slope, limits)
        return CmdVel(u, omega)

    def _face(self, tau: float, turn_only: CmdVel) -> CmdVel:
        """Turn until faced; then probe (or drive, without the probe or once a probe saw the front)."""
        if not self.active:
            self._count, self._taus = 0, []
            return turn_only
        self._taus.append(tau)
        if not self.config.probe or 1 in self.verdicts or len(self.verdicts) >= PROBE_TRIES:
            self._enter(Phase.DRIVE)  # this window already drives
            return turn_only
        if self._count >= self._windows(FACE_HOLD):
            before = float(np.mean(self._taus[-self._windows(FACE_HOLD / 2) :]))
            self._enter(Phase.PROBE)
            self._taus = [before]
        return turn_only

    def _probe(self, tau: float, a: float, limits: Limits) -> CmdVel:
        """Turn left by PROBE_TURN, stand still for PROBE_SETTLE, then judge the TDOA's move."""
        turning = self._windows(PROBE_TURN / PROBE_RATE)
        if self._count <= turning:
            return CmdVel(0.0, min(PROBE_RATE, limits.max_omega))
        self._taus.append(tau)
        if self._count < turning + self._windows(PROBE_SETTLE):
            return CmdVel(0.0, 0.0)
        after = float(np.mean(self._taus[-3:]))
        verdict = probe_verdict(after - self._taus[0], a)
        again = verdict == 0 and self.verdicts[-1:] == [0]  # twice no source: turn round, once: probe again
        self.verdicts.append(verdict)
        self._enter(Phase.TURN if again else Phase.FACE)
        return CmdVel(0.0, 0.0)

    def _hold(self, e_s: float, robot: RobotModel, turn_only: CmdVel) -> CmdVel:
        """Stand (turning to face), average e_s after the spectra's settle, correct by a step if off."""
        c = self.config
        if self._count <= self._windows(c.smoothing):
            return turn_only
        self._sum, self._n = self._sum + e_s, self._n + 1
        if self._n < self._windows(c.hold):
            return turn_only
        mean = self._sum / self._n
        if abs(mean) <= c.tolerance:
            return turn_only
        forward = -mean / (STEP_SLOPE * _DB / robot.l_hat)  # m: the range change that gives -mean dB
        if abs(forward) > STEP_MAX:
            self._enter(Phase.DRIVE)
            return turn_only
        self._enter(Phase.STEP)
        self._step = forward
        return turn_only
