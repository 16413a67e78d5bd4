"""Sound-based control laws (paper section II): gains, saturation, the law and the task.

Model (docs/design.md, "Conventions"; REP-103: x forward, y left, omega > 0 turns left; tau = t_right - t_left). For
a source in front of the pair at range l from the midpoint M, M at (D_x, 0) in the robot frame:

    dtau_i/dt = J_i (u, omega)^T,   J_i = L_i J_r = [tau_i nu_i / (A l_i),  -nu_i (1 + D_x nu_i / (A l_i))],

L_i the interaction matrix (paper eq. 9, `features.interaction_matrix`), J_r the robot Jacobian
(eq. 7, `soundservo.model.robot_jacobian`). The law is paper eq. 8 with e = tau - tau* (eq. 1):

    (u, omega) = -lambda(||e||_inf) J^+ e,   J = stack of the J_i (k x 2; eq. 16 for k = 2).

For a moving source the error also changes on its own, de/dt = J qdot + de/dt_source, and a
regulator lags by construction. The moving-target term of visual servoing (Chaumette and
Hutchinson, "Visual servo control, Part I", IEEE RAM 2006) feeds an estimate of that part forward
through the same pseudo-inverse:

    (u, omega) = -lambda J^+ e - J^+ de/dt_hat,

de/dt_hat being the tracker's estimate of each TDOA's own rate (what equation 21 with the commanded
velocity does not explain), bounded and faded out when it is uncertain (`target_motion`).

Modes (`Inputs`): OMEGA keeps only the omega column, u = 0 (eq. 11 for k = 1:
omega = lambda e / (nu (1 + D_x nu / (A l_hat)))); U_OMEGA uses both columns: for k = 1 the
pseudo-inverse J^+ = J^T (J J^T)^-1 of the 1 x 2 row (the paper's printed eqs. 13-14 are not
it), for k = 2 the inverse of the square eq. 16, for k >= 3 the least-squares (J^T J)^-1 J^T.

Signs: a source on the left (tau > 0) with tau* = 0 gives e > 0 and J_omega < 0, hence omega > 0: the
robot turns left, toward the source.

Minimal loop (the servo stage does this once per window):

    task = Task(pairs=((TdoaFeature(tau, A), TdoaFeature(0.0, A)),))   # one source, face it
    step = task.step(RobotModel(d_x=0.1))
    u, omega = step.command                                          # m/s, rad/s, saturated
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from soundservo.log.records import TdoaTrack
from soundservo.model import DEFAULT_MODEL, Limits, RobotModel, clamp
from soundservo.stages.features import FeatureError, TdoaFeature

__all__ = [
    "AdaptiveGain",
    "Gain",
    "Inputs",
    "Limits",
    "PaperGain",
    "ServoStep",
    "Task",
    "WhichL",
    "control_law",
    "integrate_error",
    "pairs_from_track",
    "pseudo_inverse",
    "saturate",
    "target_motion",
]


class Inputs(enum.StrEnum):
    """Which robot inputs the law drives."""

    OMEGA = "omega"  # turn only, u = 0 (paper eq. 11): enough for any one-source task
    U_OMEGA = "u-omega"  # forward speed and turn rate (paper eqs. 12 and 16)

    @property
    def columns(self) -> list[int]:
        """Columns of the (u, omega) Jacobian this mode uses."""
        return [1] if self is Inputs.OMEGA else [0, 1]


class WhichL(enum.StrEnum):
    """Where the interaction matrix is evaluated.

    CURRENT (the default) is what the paper does: L at the measured tau with l_hat (eqs. 9-11), which
    keeps the global stability of the one-source law. GOAL is ViSP's default (L at tau*, constant
    near the goal); MEAN is (L + L*) / 2.
    """

    CURRENT = "current"
    GOAL = "goal"
    MEAN = "mean"


class Gain(Protocol):
    """A gain lambda (1/s) as a function of x = ||e||_inf (s)."""

    def __call__(self, x: float) -> float: ...


@dataclass(frozen=True, slots=True)
class AdaptiveGain:
    """ViSP's adaptive gain lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) + linf.

    Attributes:
        at_zero: l0 = lambda(0) (1/s), > 0.
        at_infinity: linf = lambda(x -> inf) (1/s), >= 0.
        slope_at_zero: l0' = -dlambda/dx at 0 (1/s per s of error), ViSP's sign: > 0 for a gain that
            falls from l0 to linf. It must have the sign of l0 - linf (0 when they are equal), or the
            gain would diverge.
    """

    at_zero: float
    at_infinity: float
    slope_at_zero: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.at_zero, self.at_infinity, self.slope_at_zero)):
            raise ValueError(f"AdaptiveGain needs finite numbers, got {self}")
        if self.at_zero <= 0.0 or self.at_infinity < 0.0:
            raise ValueError(f"AdaptiveGain needs at_zero > 0 and at_infinity >= 0, got {self}")
        span = self.at_zero - self.at_infinity
        if self.slope_at_zero * span < 0.0 or (span == 0.0 and self.slope_at_zero != 0.0):
            raise ValueError(f"AdaptiveGain: slope_at_zero needs the sign of at_zero - at_infinity: {self}")

    @classmethod
    def constant(cls, value: float) -> AdaptiveGain:
        """A constant gain lambda(x) = value (1/s)."""
        return cls(value, value, 0.0)

    def __call__(self, x: float) -> float:
        span = self.at_zero - self.at_infinity
        if span == 0.0:
            return self.at_infinity
        return span * math.exp(-self.slope_at_zero / span * _nonnegative(x)) + self.at_infinity


@dataclass(frozen=True, slots=True)
class PaperGain:
    """The paper's gain (Fig. 4): lambda(x) = scale exp(-rate x), x = ||e||_inf (s).

    Attributes:
        scale: lambda(0) (1/s); the paper's 5.
        rate: decay per second of error (1/s); the paper's 4000, so lambda(A) = 5 exp(-3.6) = 0.13.
    """

    scale: float = 5.0
    rate: float = 4000.0

    def __post_init__(self) -> None:
        if not (0.0 < self.scale < math.inf and 0.0 <= self.rate < math.inf):
            raise ValueError(f"PaperGain needs scale > 0 and rate >= 0, got {self}")

    def __call__(self, x: float) -> float:
        return self.scale * math.exp(-self.rate * _nonnegative(x))

    def as_adaptive(self) -> AdaptiveGain:
        """The same function as an AdaptiveGain (at_zero 5, at_infinity 0, slope_at_zero 20000)."""
        return AdaptiveGain(self.scale, 0.0, self.scale * self.rate)


def _nonnegative(x: float) -> float:
    if not x >= 0.0:  # also rejects NaN
        raise ValueError(f"a gain is evaluated at a norm >= 0, got {x!r}")
    return float(x)


def saturate(command: Sequence[float] | np.ndarray, limits: Limits) -> tuple[tuple[float, float], bool]:
    """Scale (u, omega) by one factor so that both bounds hold; the direction is kept.

    Clipping each component alone would change the ratio u / omega, that is the path's curvature,
    and with it the direction the law chose. Returns the command and whether it was scaled. The
    scaling is the robot's own (`soundservo.robot.base.clamp`), so the law and the driver agree.
    """
    u, omega = (float(c) for c in command)
    if not (math.isfinite(u) and math.isfinite(omega)):
        raise ValueError(f"cannot saturate a non-finite command ({u}, {omega})")
    clamped = clamp(u, omega, limits)
    return clamped, clamped != (u, omega)


def pseudo_inverse(J: np.ndarray, *, rcond: float = 1e-6, atol: float = 1e-12) -> tuple[np.ndarray, int]:
    """Moore-Penrose pseudo-inverse of J (k x m) and the numerical rank of J.

    Full row rank (k <= m): J^+ = J^T (J J^T)^-1 (not the printed eqs. 13-14). Full column rank (k > m):
    (J^T J)^-1 J^T. Otherwise the SVD truncated at singular values <= max(rcond * s_max, atol), so a
    zero J gives a zero J^+ rather than a division by zero. `atol` is in the units of J (s per unit
    input): TDOA Jacobians are of order A = 1e-3 s, so 1e-12 only catches exact singularities.
    """
    J = np.asarray(J, dtype=np.float64)
    k, m = J.shape
    s = np.linalg.svd(J, compute_uv=False)
    s_max = float(s[0]) if s.size else 0.0
    rank = int(np.count_nonzero(s > max(rcond * s_max, atol)))
    if rank == k <= m:
        return J.T @ np.linalg.inv(J @ J.T), rank
    if rank == m < k:
        return np.linalg.inv(J.T @ J) @ J.T, rank
    return _truncated_pinv(J, rank), rank


def _truncated_pinv(J: np.ndarray, rank: int) -> np.ndarray:
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    return (Vt[:rank].T / s[:rank]) @ U[:, :rank].T


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class ServoStep:
    """One evaluation of the law: what went in and the command that came out.

    Attributes:
        error: e = tau - tau* (s), shape (k,).
        L: interaction matrix used (k x 3; rows in s per (m/s, m/s, rad/s)).
        lam: the gain lambda(||e||_inf) (1/s).
        rank: numerical rank of J.
        J: the Jacobian used, k x 1 (omega only) or k x 2 (u, omega).
        command: (u m/s, omega rad/s) after saturation; what to send to the robot.
        raw_command: (u, omega) before saturation.
        saturated: True when the command was scaled down to the limits.
        singular: True when a feature was regularised (source on the axis, l_hat too small; see Task).
        inputs: the mode.
        integral: the integral of the error (s s) used in this step, shape (k,); zeros when off.
        feedforward: de/dt_hat (s/s) used in this step, shape (k,); zeros when off.
    """

    error: np.ndarray
    L: np.ndarray
    lam: float
    rank: int
    J: np.ndarray
    command: tuple[float, float]
    raw_command: tuple[float, float]
    saturated: bool
    singular: bool = False
    inputs: Inputs = Inputs.U_OMEGA
    integral: np.ndarray = field(default_factory=lambda: _frozen(np.zeros(0)))
    feedforward: np.ndarray = field(default_factory=lambda: _frozen(np.zeros(0)))


def target_motion(
    rate: np.ndarray,
    sigma: np.ndarray,
    predicted: np.ndarray,
    *,
    limit: float | np.ndarray,
    sigma_ref: float,
    hold: float,
    error: np.ndarray | None = None,
    ahead: float = math.inf,
    shrink: bool = False,
    gain: float = 1.0,
    significance: float = 0.0,
) -> np.ndarray:
    """de/dt_hat (s/s) for the moving-target term: the tracker's own-rate estimate, faded and bounded.

    Each source's rate r_i is weighted by w_i = w_sigma * w_pred, then clipped to |.| <= limit:
    w_sigma = clip(2 - sigma_i / sigma_ref, 0, 1) (whole up to sigma_ref, none from 2 sigma_ref; NaN =
    not known, whole), w_pred = clip(1 - predicted_i / hold, 0, 1): a track only predicted for
    `hold` seconds or more gets no feedforward at all (its rate is then the model's, not the source's).
    With `error` given, w_ahead = clip(1 - |e_i| / ahead, 0, 1) where e_i and r_i have opposite signs
    (the robot is ahead of the source in its direction of motion: the source slowed down or stopped
    and the rate estimate, a filter's, still says it moves): the term lets go before it overshoots.
    With `shrink`, also w_snr = r_i^2 / (r_i^2 + sigma_i^2) (the least-squares scaling of a noisy
    estimate): a rate within its noise (a still source) is not fed forward as jitter of the command.
    With `significance` z > 0, also w_z = clip(|r_i| / sigma_i / z - 1, 0, 1): none below z sigma,
    whole from 2 z sigma (a dead zone in units of the estimate's own spread).
    Last, the weighted rate is multiplied by `gain` k <= 1: when the track holds a peak that turns with
    the robot (the fan at tau = 0, or the rate that absorbs the robot's lag behind its command), the
    filter reads r = -J qdot and the term would command qdot again, a loop of gain 1; k < 1 makes it decay.

    Args:
        rate: r_i (s/s), shape (k,).
        sigma: standard deviation of each r_i (s/s); inf = not estimated (weight 0), NaN = unknown.
        predicted: how long each track has been predicted only (s); 0 = measured in this window.
        limit: bound on |de/dt_hat_i| (s/s), one for all or one per source.
        sigma_ref: the rate uncertainty at which the fade starts (s/s), > 0.
        hold: the prediction time at which the feedforward is gone (s), > 0.
        error: e = tau - tau* (s), (k,); None = no w_ahead.
        ahead: the error ahead of the source at which the term is gone (s); inf = never.
        shrink: apply w_snr (where sigma_i is finite).
        gain: k, the share of the (weighted) rate fed forward, in [0, 1].
        significance: z of w_z (in sigmas); 0 = off. A sigma that is NaN or 0 leaves w_z at 1.
    """
    r = np.asarray(rate, dtype=np.float64)
    s = np.asarray(sigma, dtype=np.float64)
    known = np.where(np.isfinite(s), s, 0.0)
    w_sigma = np.where(np.isnan(s), 1.0, np.where(np.isinf(s), 0.0, np.clip(2.0 - known / sigma_ref, 0.0, 1.0)))
    w_pred = np.clip(1.0 - np.asarray(predicted, dtype=np.float64) / hold, 0.0, 1.0)
    w = w_sigma * w_pred
    if shrink:
        power = r * r + known * known
        w = w * np.where(power > 0.0, r * r / np.where(power > 0.0, power, 1.0), 1.0)
    if significance > 0:
        z = np.abs(r) / np.where(known > 0, known * significance, np.inf)
        w = w * np.where(known > 0, np.clip(z - 1.0, 0.0, 1.0), 1.0)
    if error is not None:
        e = np.asarray(error, dtype=np.float64)
        w = w * np.where(e * r < 0.0, np.clip(1.0 - np.abs(e) / ahead, 0.0, 1.0), 1.0)
    return np.clip(np.nan_to_num(gain * w * r), -limit, limit)


def control_law(
    L: np.ndarray,
    e: np.ndarray,
    sensor_jacobian: np.ndarray,
    gain: Gain,
    *,
    inputs: Inputs = Inputs.U_OMEGA,
    rcond: float = 1e-6,
    limits: Limits | None = None,
    integral: np.ndarray | None = None,
    integral_gain: float = 0.0,
    feedforward: np.ndarray | None = None,
) -> ServoStep:
    """The law qdot = -J^+ (lambda(||e||_inf) e + k_i integral + de/dt_hat), J = L @ sensor_jacobian (eq. 8).

    Args:
        L: stacked interaction matrices (k x 3), s per (m/s, m/s, rad/s) of the microphone frame.
        e: stacked errors (k,), s.
        sensor_jacobian: J_r (3 x 2), from `soundservo.model.robot_jacobian`.
        gain: lambda as a function of ||e||_inf (s), in 1/s.
        inputs: OMEGA (u = 0) or U_OMEGA.
        rcond: relative cut-off of the pseudo-inverse's singular values.
        limits: when given, the command is scaled into them (direction kept).
        integral: the integral of e over time (s s), (k,); only read when integral_gain > 0.
        integral_gain: k_i (1/s^2); 0 (off) by default.
        feedforward: de/dt_hat (s/s), (k,): the source's own motion to cancel (moving-target term);
            None = off (the paper's regulator).
    """
    L, e, J_r = _checked_inputs(L, e, sensor_jacobian)
    J = (L @ J_r)[:, inputs.columns]
    lam = float(gain(float(np.max(np.abs(e)))))
    off = integral is None or integral_gain == 0.0
    integral_used = np.zeros_like(e) if off else _vector(integral, e.size)
    ff = np.zeros_like(e) if feedforward is None else _vector(feedforward, e.size)
    J_pinv, rank = pseudo_inverse(J, rcond=rcond)
    qdot = -J_pinv @ (lam * e + integral_gain * integral_used + ff)
    raw = (0.0, float(qdot[0])) if inputs is Inputs.OMEGA else (float(qdot[0]), float(qdot[1]))
    command, saturated = saturate(raw, limits) if limits is not None else (raw, False)
    return ServoStep(
        _frozen(e),
        _frozen(L),
        lam,
        rank,
        _frozen(J),
        command,
        raw,
        saturated,
        inputs=inputs,
        integral=_frozen(integral_used),
        feedforward=_frozen(ff),
    )


def _checked_inputs(L: np.ndarray, e: np.ndarray, J_r: np.ndarray) -> tuple[np.ndarray, ...]:
    L = np.atleast_2d(np.asarray(L, dtype=np.float64))
    J_r = np.asarray(J_r, dtype=np.float64)
    e = _vector(e, L.shape[0])
    if J_r.shape != (L.shape[1], 2):
        raise ValueError(f"sensor_jacobian must be {L.shape[1]} x 2 for L {L.shape}, got {J_r.shape}")
    if not (np.all(np.isfinite(L)) and np.all(np.isfinite(J_r))):
        raise ValueError("control_law: L and sensor_jacobian must be finite")
    return L, e, J_r


def _vector(v: np.ndarray, size: int) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.size != size or not np.all(np.isfinite(v)):
        raise ValueError(f"expected {size} finite values, got {v!r}")
    return v


def integrate_error(integral: np.ndarray | None, step: ServoStep, dt: float, *, limit: float) -> np.ndarray:
    """Advance the integral of the error (s s) by one period dt (s), with anti-windup.

    Conditional integration: while the command is saturated the integral is frozen (integrating
    there only stores error the robot cannot act on, which then overshoots); it is also clamped to
    |integral_i| <= limit so that a long blocked run cannot charge it without bound.
    """
    previous = np.zeros_like(step.error) if integral is None else _vector(integral, step.error.size)
    if step.saturated or dt <= 0.0:
        return previous.copy()
    return np.clip(previous + step.error * dt, -limit, limit)


Pair = tuple[TdoaFeature, TdoaFeature]


@dataclass(frozen=True, slots=True)
class Task:
    """Drive k TDOAs to their goals: stack (current, goal) pairs and apply `control_law`.

    Attributes:
        pairs: (current, goal) features in label order, k >= 1.
        gain: lambda(||e||_inf); the paper's 5 exp(-4000 x) by default.
        use_l: where L is evaluated; CURRENT by default, as in the paper (see WhichL).
        inputs: OMEGA or U_OMEGA; None picks the paper's: omega only for one source (section II-C,
            experiment a), (u, omega) for two or more (section II-D, experiment b).
        limits: velocity bounds (direction-keeping saturation); None disables them (tests only).
        axis_margin: nu floor as a fraction of A. On the microphone axis (nu = 0, tau = +-A) L is 0
            and the law would not move; the row is evaluated at nu = axis_margin * A instead, on the
            same side. The robot then turns at a bounded rate (the limits' max_omega when saturated,
            which the paper's gain does there) in the direction sign(e): toward the side the source is
            on (tau = +A: source on the left, turn left). That brings it to the front of the pair,
            where the model holds; a rear source reaches the front through this same point.
        factor_min: floor on 1 + D_x nu / (A l_hat). With D_x < 0 (microphones behind the axle) this
            factor vanishes at l_hat = -D_x nu / A (the paper's singular case l_hat <= D_x nu / A, its
            D_x having the other sign); l_hat is raised to -D_x / (1 - factor_min) there. With the
            default D_x = 0.1 m > 0 the factor is always >= 1 and this never acts.
        rcond: relative cut-off of the pseudo-inverse.
        integral_gain: k_i (1/s^2) of the optional integral term; 0 = off (the default).
        integral_limit: anti-windup clamp on each integral (s s).
    """

    pairs: tuple[Pair, ...]
    gain: Gain = field(default_factory=PaperGain)
    use_l: WhichL = WhichL.CURRENT
    inputs: Inputs | None = None
    limits: Limits | None = field(default_factory=Limits)
    axis_margin: float = 0.05
    factor_min: float = 0.1
    rcond: float = 1e-6
    integral_gain: float = 0.0
    integral_limit: float = 1e-3

    def __post_init__(self) -> None:
        pairs = tuple(tuple(p) for p in self.pairs)
        if not pairs:
            raise FeatureError("Task needs at least one (current, goal) pair")
        for i, pair in enumerate(pairs):
            if len(pair) != 2 or not all(isinstance(f, TdoaFeature) for f in pair):
                raise FeatureError(f"Task pair {i} must be (TdoaFeature, TdoaFeature), got {pair!r}")
            if pair[0].a != pair[1].a:
                raise FeatureError(f"Task pair {i}: current and goal differ in A ({pair[0].a}, {pair[1].a})")
        if not (0.0 <= self.axis_margin < 1.0 and 0.0 <= self.factor_min < 1.0):
            raise ValueError("Task: axis_margin and factor_min must be in [0, 1)")
        if self.integral_gain < 0.0 or self.integral_limit < 0.0:
            raise ValueError("Task: integral_gain and integral_limit must be >= 0")
        object.__setattr__(self, "pairs", pairs)

    @property
    def mode(self) -> Inputs:
        """The inputs actually driven (resolves inputs=None to the paper's choice)."""
        if self.inputs is not None:
            return self.inputs
        return Inputs.OMEGA if len(self.pairs) == 1 else Inputs.U_OMEGA

    def error(self) -> np.ndarray:
        """Stacked e = tau - tau* (s), in pair order."""
        return np.concatenate([current.error(goal) for current, goal in self.pairs])

    def interaction(self, d_x: float = 0.0) -> tuple[np.ndarray, bool]:
        """Stacked L (k x 3) as the law uses it, and whether a row was regularised (see attributes)."""
        rows, singular = [], False
        for current, goal in self.pairs:
            nu_min = self.axis_margin * current.a
            l_min = max(0.0, -d_x) / (1.0 - self.factor_min)
            at = {WhichL.CURRENT: (current,), WhichL.GOAL: (goal,), WhichL.MEAN: (current, goal)}[self.use_l]
            singular |= any(f.nu < nu_min or f.l_hat < l_min for f in at)
            rows.append(np.mean([f.interaction(nu_min=nu_min, l_min=l_min) for f in at], axis=0))
        return np.vstack(rows), bool(singular)

    def step(
        self, robot: RobotModel, *, integral: np.ndarray | None = None, feedforward: np.ndarray | None = None
    ) -> ServoStep:
        """Evaluate the law once for the robot carrying the pair (its mounting gives J_r and D_x).

        `integral` is the running integral of the error (see `integrate`), used when integral_gain > 0;
        `feedforward` is de/dt_hat (s/s, one per pair; see `target_motion`), None = off.
        """
        L, singular = self.interaction(robot.d_x)
        step = control_law(
            L,
            self.error(),
            robot.jacobian,
            self.gain,
            inputs=self.mode,
            rcond=self.rcond,
            limits=self.limits,
            integral=integral,
            integral_gain=self.integral_gain,
            feedforward=feedforward,
        )
        return replace(step, singular=singular)

    def integrate(self, integral: np.ndarray | None, step: ServoStep, dt: float) -> np.ndarray:
        """The integral of the error after `step` held for dt (s), with this task's anti-windup."""
        return integrate_error(integral, step, dt, limit=self.integral_limit)


def pairs_from_track(
    track: TdoaTrack, a: float, l_hat: float | Sequence[float] = DEFAULT_MODEL.l_hat
) -> tuple[Pair, ...]:
    """(current, goal) pairs from a `/track` record: tau clipped into [-A, A], tau* checked.

    Args:
        track: the tracker's output; its `desired` must hold a value for every source.
        a: A = d / c (s).
        l_hat: assumed range(s) to the sources (m), one for all or one per source.
    """
    ranges = np.broadcast_to(np.asarray(l_hat, dtype=np.float64), track.tdoa.shape)
    if np.any(np.isnan(track.desired)) or track.desired.shape != track.tdoa.shape:
        raise FeatureError(f"track at {track.stamp} ns has no desired TDOA for every source: {track.desired}")
    return tuple(
        (TdoaFeature.clipped(float(tau), a, float(ell)), TdoaFeature(float(goal), a, float(ell)))
        for tau, goal, ell in zip(track.tdoa, track.desired, ranges, strict=True)
    )
