"""What every tracker shares: the `Tracker` protocol, equation 21, the robot's response, loss, the confidence gate.

A tracker follows K TDOAs (s, ascending: label i is the i-th smallest, the paper's ordinality) window by
window. Each filter is one class behind `Tracker` (nearest.py, alpha_beta.py, kalman.py, grid.py);
`soundservo.stages.trackers.TRACKERS` maps the `[track] filter` name to it. docs/design.md ("Trackers")
says why each filter works.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.model import Accel, UnicycleModel, tdoa_jacobian
from soundservo.stages.confidence import NoiseFloor, window_confidence
from soundservo.stages.features import check_tdoa_range
from soundservo.stages.init_cluster.constants import ZERO_WIDTH
from soundservo.stages.tdoa import GATE_FLOOR_WINDOW

if TYPE_CHECKING:
    from soundservo.stages.track import TrackerConfig

__all__ = [
    "MAX_LOST",
    "WIDEN_AFTER",
    "WIDEN_RATE",
    "ZERO_WIDTH",
    "ConfidenceGate",
    "EgoMotion",
    "Init",
    "Tracker",
    "TrackerBase",
    "TrackerFactory",
    "ego_rate",
    "noise_floor_windows",
    "widened_gates",
]

Init = TdoaInit | Sequence[float] | np.ndarray

# A source predicted (no peak taken) for more than this many consecutive windows is reported lost:
# 10 windows of 53 ms, half a second without a peak.
MAX_LOST = 10
# After this many predicted windows a source's gate widens by WIDEN_RATE samples per further window (up
# to the whole range [-A, A]), so that a source that comes back elsewhere is re-acquired.
WIDEN_AFTER = 3
WIDEN_RATE = 2.0
# ZERO_WIDTH (the tau = 0 artefact zone, the first step's): re-acquisition never takes a peak there.


@runtime_checkable
class Tracker(Protocol):
    """A step-by-step tracker of K TDOAs: what `TrackStage` and the servo stage use.

    Example:
        tracker = make_tracker(init, TrackerConfig(), desired=[0.0])
        for peaks in windows:
            track = tracker.step(peaks, last_cmd, dt)   # dt = window_dt(previous stamp, peaks.stamp)
    """

    k: int
    desired: np.ndarray

    @property
    def lost(self) -> np.ndarray:
        """Per source (K,): lost now (predicted for more than MAX_LOST windows)."""
        ...

    def step(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float) -> TdoaTrack:
        """One window: predict with `cmd` applied for `dt` (s), take the peaks' evidence, return the track."""
        ...

    def source_motion(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per source: own TDOA rate (s/s), its standard deviation (s/s), windows only predicted (0 = measured)."""
        ...


class TrackerFactory(Protocol):
    """A tracker class as the registry holds it: built from the init and the [track] config."""

    def __call__(
        self, init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None
    ) -> Tracker: ...


def ego_rate(tau: np.ndarray, cmd: CmdVel | None, a: float, config: TrackerConfig) -> np.ndarray:
    """Equation 21's rate J_tau(tau) @ qdot (s/s) of each TDOA `tau` (s), qdot = (u, omega) of `cmd` (0 if none)."""
    qdot = np.zeros(2) if cmd is None else np.array([cmd.u, cmd.omega], dtype=np.float64)
    return tdoa_jacobian(tau, a, config.l_hat, config.d_x) @ qdot


def noise_floor_windows(period: float) -> int:
    """Windows in the confidence gate's noise floor at a window period of `period` s (> 0): the TDOA
    stage's GATE_FLOOR_WINDOW seconds, counted as the stage counts them, so both gates weigh a window alike."""
    return max(1, round(GATE_FLOOR_WINDOW / period))


def widened_gates(gate: float, rate: float, lost_windows: np.ndarray, a: float) -> np.ndarray:
    """Half-width (s) of each source's gate: `gate` samples at `rate` Hz, widened after WIDEN_AFTER
    predicted windows by WIDEN_RATE samples per further window, at most the whole range 2A."""
    extra = WIDEN_RATE * np.maximum(lost_windows - WIDEN_AFTER, 0)
    return np.minimum((gate + extra) / rate, 2.0 * a)


class EgoMotion:
    """The robot's response to its commands, equation 21's input: a unicycle with the robot's latency and
    acceleration limits receives every command; the velocity over a window is its displacement over dt.

    A robot still turning up to (or down from) its command moves less (more) than the command says; read
    as the command, that difference would look like the source's own motion (and, fed forward by the
    law, command the same turn again).
    """

    def __init__(self, latency: float, accel_u: float | None, accel_omega: float | None) -> None:
        accel = Accel(accel_u or math.inf, accel_omega or math.inf)
        # no velocity limits: the commands it gets were clamped by the law and the robot already
        self._model = UnicycleModel((0.0, 0.0, 0.0), accel, latency)

    @classmethod
    def of(cls, config: TrackerConfig) -> EgoMotion | None:
        """The model the config asks for; None at the paper's values (the command is the velocity)."""
        c = config
        if c.ego_latency > 0 or c.ego_accel_u is not None or c.ego_accel_omega is not None:
            return cls(c.ego_latency, c.ego_accel_u, c.ego_accel_omega)
        return None

    def velocity(self, cmd: CmdVel | None, dt: float) -> CmdVel:
        """The robot's mean (u m/s, omega rad/s) over the dt (s > 0) after `cmd` was given."""
        ego = self._model
        x0, y0, th0 = ego.x, ego.y, ego.theta
        ego.advance_to(ego.time)  # a command due now takes effect before the new one is queued
        ego.schedule(0.0 if cmd is None else cmd.u, 0.0 if cmd is None else cmd.omega)
        ego.step(dt)
        forward = (ego.x - x0) * math.cos(th0) + (ego.y - y0) * math.sin(th0)
        return CmdVel(forward / dt, (ego.theta - th0) / dt)


class ConfidenceGate:
    """Which sources may take a window's peaks: those whose confidence (stages.confidence: the best
    score, its margin over the second peak's, the energy over the noise floor) reaches `threshold`.

    With one source the confidence is the window's own, as the TDOA stage wrote it (TdoaPeaks.confidence);
    only a record without it (NaN: a log written before the field) has it computed here from the peaks and
    this gate's own noise floor. With K >= 2 a window's second peak is often the other source, so its margin
    means nothing: `per_source` weighs each source on the peaks outside the other sources' gates (computed
    here); without it no source is gated.
    """

    def __init__(self, threshold: float, per_source: bool, k: int) -> None:
        self.threshold = threshold
        self.active = k == 1 or per_source
        self._floor: NoiseFloor | None = None  # its length needs the window period: made at the second window
        self._first: tuple[int, list[float]] | None = None  # until then: the first stamp (ns), the energies

    def confident(self, peaks: TdoaPeaks, pred: np.ndarray, gate: float) -> np.ndarray:
        """Per source (K,): whether it may take this window's peaks; `pred` (s) the predictions, `gate` (s)."""
        if not self.active:
            return np.ones(pred.size, dtype=bool)
        energy = np.array([float(peaks.energy)])
        snr = NoiseFloor.snr_db(energy, self._floors(peaks.stamp, energy))  # every window: the floor of a recompute
        if pred.size == 1 and math.isfinite(peaks.confidence):
            return np.array([peaks.confidence >= self.threshold])
        tdoa, score = np.asarray(peaks.tdoa, dtype=np.float64), np.asarray(peaks.score, dtype=np.float64)
        out = np.ones(pred.size, dtype=bool)
        for i in range(pred.size):
            others = np.delete(pred, i)
            mine = np.all(np.abs(tdoa[:, None] - others[None, :]) > gate, axis=1)
            best_first = -np.sort(-score[mine])[None, :]
            out[i] = bool(window_confidence(best_first, snr)[0] >= self.threshold)
        return out

    def _floors(self, stamp: int, energy: np.ndarray) -> np.ndarray:
        """The noise floor (1,) of this window's energy (1,); the window period is the stamps' first step."""
        if self._floor is None and self._first is not None and stamp > self._first[0]:
            self._floor = NoiseFloor(noise_floor_windows((stamp - self._first[0]) * 1e-9))
            self._floor.floors(np.array(self._first[1]))  # the windows before, as if it had been there
        if self._floor is not None:
            return self._floor.floors(energy)
        if self._first is None:
            self._first = (stamp, [])
        self._first[1].append(float(energy[0]))
        return np.array([min(self._first[1])])


def _desired_array(desired: Init | None, k: int) -> np.ndarray:
    if desired is None:
        return np.full(k, np.nan)
    values = desired.tdoa if isinstance(desired, TdoaInit) else desired
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.size != k:
        raise BadInput(f"{arr.size} desired TDOAs for {k} sources: init and desired values differ in K")
    finite = arr[np.isfinite(arr)]
    if np.any(np.diff(finite) <= 0):
        raise BadInput("desired TDOAs must be ascending: label i goes with the i-th smallest (ordinality)")
    return arr


class TrackerBase:
    """The state every filter keeps: the TDOAs `tau` (s), their own rates `rate` (s/s), the windows each
    was only predicted `lost_windows`, the desired values, and the robot's response model.

    Subclasses implement `update` (one window, after the ego-motion model turned the command into the
    robot's velocity) and, if they estimate the own rate, `rate_sigma`.
    """

    def __init__(
        self, init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None
    ) -> None:
        self.config = config
        tau0 = np.asarray(init.tdoa if isinstance(init, TdoaInit) else init, dtype=np.float64).reshape(-1)
        if tau0.size < 1:
            raise BadInput("the init holds no TDOA: K must be at least 1")
        if np.any(np.diff(tau0) <= 0):
            raise BadInput("the init TDOAs must be strictly ascending (the label order)")
        self.k = tau0.size
        self.desired = _desired_array(desired, self.k)
        self._a = a
        if a is not None:
            self._check_desired(a)
        self.tau = tau0.copy()
        self.rate = np.zeros(self.k)  # the source's own TDOA rate (s/s), what eq. 21 does not explain
        self.lost_windows = np.zeros(self.k, dtype=int)
        self._ego = EgoMotion.of(config)

    @property
    def lost(self) -> np.ndarray:
        """Per source: predicted for more than MAX_LOST consecutive windows."""
        return self.lost_windows > MAX_LOST

    def predicted(self) -> np.ndarray:
        """Per source: not measured in the last window (the track is the prediction)."""
        return self.lost_windows > 0

    def source_rate(self) -> np.ndarray:
        """Per source, the part of its TDOA rate that the robot's own motion does not explain (s/s); 0 for
        a lost source and for a filter without an own rate. A copy."""
        return np.where(self.lost, 0.0, self.rate).copy()

    def rate_sigma(self) -> np.ndarray:
        """Standard deviation (s/s) of each own rate: inf where the filter does not know it."""
        return np.full(self.k, np.inf)

    def source_motion(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per source, read-only: the own rate (s/s), its standard deviation (s/s, `rate_sigma`) and the
        consecutive windows it was only predicted (0 = measured now): what the moving-target term reads."""
        return self.rate.copy(), np.array(self.rate_sigma(), dtype=np.float64), self.lost_windows.copy()

    def _check_desired(self, a: float) -> None:
        check_tdoa_range(self.desired[np.isfinite(self.desired)], a)

    def ego_velocity(self, cmd: CmdVel | None, dt: float) -> CmdVel | None:
        """Equation 21's input over the dt (s) after `cmd`: the command itself without a model of the
        robot (ego_* at the paper's values), else the modelled robot's mean velocity (`EgoMotion`)."""
        if self._ego is None or dt <= 0:
            return cmd
        return self._ego.velocity(cmd, dt)

    def step(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float) -> TdoaTrack:
        """One window: predict with `cmd` applied for `dt` (s), take the peaks' evidence, return the track."""
        cmd = self.ego_velocity(cmd, dt)
        a = float(peaks.a)
        if self._a is None:
            self._a = a
            self._check_desired(a)
        return self.update(peaks, cmd, dt, a)

    def update(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float, a: float) -> TdoaTrack:
        """One window of the filter: `cmd` is the robot's velocity over `dt` (s), `a` = A (s)."""
        raise NotImplementedError

    def _track(self, peaks: TdoaPeaks, measured: np.ndarray) -> TdoaTrack:
        return TdoaTrack(stamp=peaks.stamp, tdoa=self.tau.copy(), measured=measured, desired=self.desired)
