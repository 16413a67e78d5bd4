"""The tracker's second step: follow each source's TDOA through the GCC-PHAT peaks while the robot moves.

Paper sections III-B and III-C. Each window, the TDOAs are predicted with the model of equation 21,

    tau(k+1) = tau(k) + T_e * J_tau(tau(k)) @ qdot,    qdot = (u m/s, omega rad/s),

where J_tau = `tdoa_jacobian(tau, A, l_hat, D_x)` (SPEC section 1, with the approximated range l_hat) and
qdot is the command applied since the previous window (zero when there is none). Each source then takes
the peak nearest to its prediction inside its gate; a source with no peak there keeps the prediction
and is marked as predicted (measured = False).

Labels (the paper's ordinality argument): the sources are kept in ascending order of TDOA, as the init
gave them, and the peaks are assigned jointly: the assignment with the least cost among those that keep
tau_1 < tau_2 < ... and use each peak at most once. Cost: (distance / gate)^2 for a taken peak (minus
`score_weight` * its score, 0 by default), 1 for a source left predicted, so that any peak inside the
gate is preferred to none. The desired values tau* must be ascending too: label i goes with the i-th
smallest tau*.

Loss: a source predicted for more than `max_lost` consecutive windows is reported lost; after
`widen_after` such windows its gate grows by `widen_rate` samples per further window (up to the whole
range [-A, A]), so a source that comes back is re-acquired; a widened gate never takes the tau = 0
artefact (a tracked source may still pass through tau = 0).

Filters (beyond the paper, off by default): "alpha-beta" and "kalman" keep, per source, the TDOA and a
constant rate of the source's own motion r (s/s); the prediction is equation 21 plus T_e * r, and the
measurement corrects both (alpha-beta: fixed gains; kalman: the gains of a 2-state Kalman filter).

Determinism: the same inputs give bit-identical outputs; `servo` and the offline `TrackStage` share
this code, and both use `window_dt` and the command rule of `TrackStage` (the latest `/cmd_vel` whose
log time is before the window's end).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.stages.features import tdoa_jacobian

__all__ = ["TrackStage", "Tracker", "TrackerConfig", "window_dt"]

FilterMode = Literal["paper", "alpha-beta", "kalman"]


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of the tracker. Widths are in samples at `rate` (seconds = samples / rate).

    Attributes:
        gate: half-width of each source's gate around its prediction (samples).
        rate: the processing rate (Hz) the widths are counted at.
        l_hat: approximated source range l_hat used by the prediction (m).
        d_x: microphone midpoint ahead of the drive axle D_x (m).
        max_lost: consecutive predicted windows after which a source is reported lost.
        widen_after: consecutive predicted windows after which the gate starts to widen.
        widen_rate: gate growth per further predicted window (samples), up to the whole range.
        filter: "paper" (the prediction, then the nearest peak), "alpha-beta" or "kalman".
        alpha, beta: gains of the alpha-beta filter (dimensionless).
        meas_sigma: standard deviation of a measured TDOA, for the Kalman filter (samples).
        source_accel: spectral density of the source's TDOA acceleration, for the Kalman filter,
            as a standard deviation (samples / s^1.5).
        model_sigma: random walk of the TDOA not explained by the model (l_hat error), for the
            Kalman filter (samples / s^0.5).
        score_weight: w in the cost of taking a peak, (distance / gate)^2 - w * score; 0 (the paper)
            takes the nearest peak, w > 0 prefers strong peaks (GCC-PHAT scores are about 0..1).
        zero_width: half-width of the tau = 0 artefact zone (samples): re-acquisition (a widened
            gate) never takes a peak there (see init_cluster for the artefact).
    """

    gate: float = 1.5
    rate: float = 16000.0
    l_hat: float = 1.0
    d_x: float = 0.1
    max_lost: int = 10
    widen_after: int = 3
    widen_rate: float = 2.0
    filter: FilterMode = "paper"
    alpha: float = 0.3
    beta: float = 0.01
    meas_sigma: float = 1.0
    source_accel: float = 2.0
    model_sigma: float = 0.5
    score_weight: float = 0.0
    zero_width: float = 0.25

    def __post_init__(self) -> None:
        if self.filter not in ("paper", "alpha-beta", "kalman"):
            raise BadInput(f"filter must be paper, alpha-beta or kalman, got {self.filter!r}")
        if not (self.gate > 0 and self.rate > 0 and self.l_hat > 0):
            raise BadInput(f"gate, rate, l_hat must be positive, got {self.gate}, {self.rate}, {self.l_hat}")
        if self.max_lost < 0 or self.widen_after < 0 or self.widen_rate < 0:
            raise BadInput("max_lost, widen_after and widen_rate must not be negative")


def window_dt(previous_stamp: int | None, stamp: int) -> float:
    """T_e (s) between two windows' stamps (ns); 0 for the first window."""
    return 0.0 if previous_stamp is None else (stamp - previous_stamp) * 1e-9


def _desired_array(desired: object, k: int) -> np.ndarray:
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


def _check_in_range(values: np.ndarray, a: float, what: str) -> None:
    bad = np.abs(values) > a * (1 + 1e-9)
    if np.any(bad):
        us = ", ".join(f"{v * 1e6:+.1f}" for v in values[bad])
        raise BadInput(f"{what} {us} us outside [-A, A] = [-{a * 1e6:.1f}, +{a * 1e6:.1f}] us")


def _assign(
    pred: np.ndarray,
    gates: np.ndarray,
    peaks: np.ndarray,
    *,
    scores: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    barred: np.ndarray | None = None,
) -> tuple[int, ...]:
    """Joint, order-keeping assignment: peak index per source, -1 = none (see the module docstring).

    The cost of source i taking peak j is (|peak_j - pred_i| / gate_i)^2 - weights_i * score_j;
    barred (k x peaks, bool) marks peaks a source may not take.
    """
    w = np.zeros(pred.size) if weights is None or scores is None else weights
    s = np.zeros(peaks.size) if scores is None else np.nan_to_num(scores)
    no = np.zeros((pred.size, peaks.size), dtype=bool) if barred is None else barred
    options = []  # per source: (peak index, value, cost), "none" first, then the cheapest first
    for p, g, wi, bar in zip(pred.tolist(), gates.tolist(), w.tolist(), no, strict=True):
        cost = (np.abs(peaks - p) / g) ** 2 - wi * s
        near = np.flatnonzero((np.abs(peaks - p) <= g) & ~bar)
        near = near[np.argsort(cost[near], kind="stable")]
        options.append([(-1, p, 1.0), *((int(j), float(peaks[j]), float(cost[j])) for j in near)])
    if len(options) == 1:  # one source: the cheapest peak inside the gate, if any
        return (options[0][1][0] if len(options[0]) > 1 else -1,)
    best, best_cost = (-1,) * pred.size, float(pred.size)
    for combo in itertools.product(*options):
        values = [v for _, v, _ in combo]
        taken = [j for j, _, _ in combo if j >= 0]
        if len(set(taken)) != len(taken) or any(b <= a for a, b in itertools.pairwise(values)):
            continue
        cost = sum(c for _, _, c in combo)
        if cost < best_cost:
            best, best_cost = tuple(j for j, _, _ in combo), cost
    return best


class Tracker:
    """Step-by-step tracker of K TDOAs, called by `servo` each window and by `TrackStage` offline.

    Example:
        tracker = Tracker(init, TrackerConfig(), desired=[0.0])
        for peaks in windows:
            track = tracker.step(peaks, last_cmd, dt)   # dt = window_dt(previous stamp, peaks.stamp)
    """

    def __init__(
        self,
        init: TdoaInit | Sequence[float] | np.ndarray,
        config: TrackerConfig | None = None,
        *,
        desired: TdoaInit | Sequence[float] | np.ndarray | None = None,
        a: float | None = None,
    ) -> None:
        self.config = config or TrackerConfig()
        tau0 = np.asarray(init.tdoa if isinstance(init, TdoaInit) else init, dtype=np.float64).reshape(-1)
        if tau0.size < 1:
            raise BadInput("the init holds no TDOA: K must be at least 1")
        if np.any(np.diff(tau0) <= 0):
            raise BadInput("the init TDOAs must be strictly ascending (the label order)")
        self.k = tau0.size
        self.desired = _desired_array(desired, self.k)
        self._a = a
        if a is not None:
            self._validate(a)
        self.tau = tau0.copy()
        self.rate = np.zeros(self.k)  # the source's own TDOA rate (s/s), filters only
        c = self.config
        # Initial uncertainty: the gate for the TDOA, one second of source acceleration for its rate.
        self._cov = np.tile(np.diag([(c.gate / c.rate) ** 2, (c.source_accel / c.rate) ** 2]), (self.k, 1, 1))
        self.lost_windows = np.zeros(self.k, dtype=int)

    @property
    def lost(self) -> np.ndarray:
        """Per source: predicted for more than `max_lost` consecutive windows."""
        return self.lost_windows > self.config.max_lost

    def _validate(self, a: float) -> None:
        _check_in_range(self.desired[np.isfinite(self.desired)], a, "desired TDOA")

    def gates(self, a: float) -> np.ndarray:
        """Half-width of each source's gate (s) for the next window."""
        c = self.config
        extra = c.widen_rate * np.maximum(self.lost_windows - c.widen_after, 0)
        return np.minimum((c.gate + extra) / c.rate, 2.0 * a)

    def _barred(self, peaks: TdoaPeaks) -> np.ndarray:
        """A source re-acquiring (gate widened) may not take a peak of the tau = 0 artefact zone.

        A tracked source still passes through tau = 0 (the goal of an orientation task); only the
        wide gate is kept from locking onto the artefact that sits there in every window.
        """
        widened = self.lost_windows > self.config.widen_after
        zone = np.abs(peaks.tdoa) <= self.config.zero_width / self.config.rate
        return widened[:, None] & zone[None, :]

    def predict(self, cmd: CmdVel | None, dt: float, a: float) -> np.ndarray:
        """Equation 21 (plus the source's own rate in the filter modes): the TDOAs (s) expected now."""
        qdot = np.zeros(2) if cmd is None else np.array([cmd.u, cmd.omega], dtype=np.float64)
        j = tdoa_jacobian(self.tau, a, self.config.l_hat, self.config.d_x)
        return np.clip(self.tau + dt * (j @ qdot + self.rate), -a, a)

    def step(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float) -> TdoaTrack:
        """One window: predict with `cmd` applied for `dt` (s), take the peaks, update, return the track."""
        a = float(peaks.a)
        if self._a is None:
            self._a = a
            self._validate(a)
        pred = self.predict(cmd, dt, a)
        weights, barred = np.full(self.k, self.config.score_weight), self._barred(peaks)
        combo = _assign(pred, self.gates(a), peaks.tdoa, scores=peaks.score, weights=weights, barred=barred)
        measured = np.array(combo) >= 0
        z = pred.copy()
        z[measured] = peaks.tdoa[np.array(combo)[measured]]
        self._update(pred, z, measured, dt)
        self.lost_windows = np.where(measured, 0, self.lost_windows + 1)
        # Long-lost sources forget their own motion: extrapolating it further would only drift.
        self.rate = np.where(self.lost, 0.0, self.rate)
        return TdoaTrack(stamp=peaks.stamp, tdoa=self.tau.copy(), measured=measured, desired=self.desired)

    def _update(self, pred: np.ndarray, z: np.ndarray, measured: np.ndarray, dt: float) -> None:
        mode = self.config.filter
        if mode == "paper":
            self.tau = z
        elif mode == "alpha-beta":
            resid = np.where(measured, z - pred, 0.0)
            self.tau = pred + self.config.alpha * resid
            if dt > 0:
                self.rate = self.rate + self.config.beta * resid / dt
        else:
            self._kalman(pred, z, measured, dt)
        order = np.argsort(self.tau, kind="stable")
        if np.any(order != np.arange(self.k)):  # keep the label order even if the filter crossed them
            self.tau = np.sort(self.tau)

    def _kalman(self, pred: np.ndarray, z: np.ndarray, measured: np.ndarray, dt: float) -> None:
        c = self.config
        f = np.array([[1.0, dt], [0.0, 1.0]])
        qa = (c.source_accel / c.rate) ** 2
        q = qa * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        q[0, 0] += (c.model_sigma / c.rate) ** 2 * dt
        r = (c.meas_sigma / c.rate) ** 2
        cov = f @ self._cov @ f.T + q  # (k, 2, 2)
        tau, rate = pred.copy(), self.rate.copy()
        for i in np.flatnonzero(measured):
            gain = cov[i, :, 0] / (cov[i, 0, 0] + r)
            resid = z[i] - pred[i]
            tau[i] += gain[0] * resid
            rate[i] += gain[1] * resid
            cov[i] = cov[i] - np.outer(gain, cov[i, 0, :])
        self.tau, self.rate, self._cov = tau, rate, cov


class TrackStage:
    """Stage: consume `/tdoa/peaks` and `/cmd_vel`, emit one `/track` per window.

    The command used for a window is the latest `/cmd_vel` whose log time is before the window's end
    (a command stamped at a window's end was computed from that window and applies to the next one).

    `start` (ns): windows stamped before it are not tracked (no `/track`), only their stamps are kept
    for dt. Replaying a servo log whose init was clustered from its own first windows needs
    start = init.stamp: servo begins tracking at the window that completed the init.

    Attributes:
        lost_events: how many times a source became lost (the CLI warns when it is not 0).
        lost_windows: windows in which at least one source was lost.
    """

    name = "track"
    topics = frozenset({"/tdoa/peaks", "/cmd_vel"})

    def __init__(
        self,
        init: TdoaInit,
        desired: TdoaInit | Sequence[float] | np.ndarray | None = None,
        config: TrackerConfig | None = None,
        *,
        start: int | None = None,
    ) -> None:
        self.init = init
        self.start = start
        self.tracker = Tracker(init, config, desired=desired)
        self.config = self.tracker.config
        self._cmd: CmdVel | None = None
        self._pending: list[tuple[int, CmdVel]] = []
        self._previous: int | None = None
        self._max_peaks = 0
        self.windows = 0
        self.lost_events = 0
        self.lost_windows = 0

    @property
    def lost(self) -> np.ndarray:
        """Per source: lost now."""
        return self.tracker.lost

    def process(self, msg: Message) -> list[Message]:
        rec = msg.record
        if isinstance(rec, CmdVel):
            self._pending.append((msg.log_time, rec))
            return []
        if not isinstance(rec, TdoaPeaks):
            return []
        self._apply_commands_before(msg.log_time)
        self._max_peaks = max(self._max_peaks, rec.tdoa.size)
        if self.start is not None and rec.stamp < self.start:
            self._previous = rec.stamp
            return []
        was_lost = self.tracker.lost
        track = self.tracker.step(rec, self._cmd, window_dt(self._previous, rec.stamp))
        self._previous = rec.stamp
        self.windows += 1
        self.lost_events += int(np.sum(self.tracker.lost & ~was_lost))
        self.lost_windows += int(np.any(self.tracker.lost))
        return [Message("/track", msg.log_time, track)]

    def _apply_commands_before(self, t: int) -> None:
        while self._pending and self._pending[0][0] < t:
            self._cmd = self._pending.pop(0)[1]

    def finish(self) -> list[Message]:
        if self.windows == 0:
            raise BadInput("no /tdoa/peaks messages in the input")
        if 0 < self._max_peaks < self.tracker.k:  # all windows gated says nothing about p
            raise BadInput(f"{self.tracker.k} sources but at most {self._max_peaks} peaks per window (K > p)")
        return []

    def parameters(self) -> dict[str, Any]:
        return {
            **asdict(self.config),
            "init": self.init.tdoa.tolist(),
            "start": self.start,
            "desired": [None if np.isnan(v) else float(v) for v in self.tracker.desired],
        }
