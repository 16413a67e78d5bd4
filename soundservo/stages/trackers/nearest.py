"""The paper's tracker (sections III-B, III-C): the prediction of equation 21, then the nearest peak in the gate.

Each window the TDOAs are predicted with tau(k+1) = tau(k) + T_e J_tau(tau(k)) @ qdot (plus the own rate
of the filters that keep one), and the peaks are assigned jointly: the assignment of least cost among
those that keep tau_1 < tau_2 < ... and use each peak at most once. A source with no peak in its gate
keeps its prediction (measured = False). alpha_beta.py and kalman.py take their peaks the same way and
differ in how a taken peak corrects the state.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from soundservo.log.records import CmdVel, TdoaPeaks, TdoaTrack
from soundservo.settings import Settings, setting
from soundservo.stages.trackers.base import WIDEN_AFTER, ZERO_WIDTH, Init, TrackerBase, ego_rate, widened_gates

if TYPE_CHECKING:
    from soundservo.stages.track import TrackerConfig

__all__ = ["NearestConfig", "NearestPeakTracker", "OwnRateConfig", "OwnRateTracker", "assign", "best_cluster"]

# Added to the cost of taking a peak in the tau = 0 artefact zone (0: a zone peak costs what any
# peak does). Below 1, the cost of taking nothing, a zone peak alone is still taken, but loses to any
# other peak within gate * sqrt(ZERO_PENALTY) of a prediction at 0.
ZERO_PENALTY = 0.0
# Half-width (samples) of a cluster of the motion-consistency test: the remembered peaks of one
# source, carried to now, lie within one sample of each other.
REACQUIRE_WIDTH = 1.0


@dataclass(frozen=True)
class NearestConfig(Settings):
    """The nearest-peak association, shared by the paper's tracker, alpha-beta and kalman.

    It assumes that the source's peak is the one nearest its prediction: true when the front end puts
    the direct path among its peaks in most windows and the prediction is within a gate of it. The
    motion-consistency test (reacquire_*) repairs a track that left its source: a source's peaks, carried
    by the robot's own motion, line up over the windows while spurious ones do not.
    """

    score_weight: float = setting(
        0.0, paper=0.0, ge=0, help="w in a taken peak's cost (distance / gate)^2 - w * score (0: the nearest peak)."
    )
    reacquire_windows: int = setting(
        10, paper=0, unit="windows", ge=0, help="M, windows of strong peaks the motion-consistency test keeps (0: off)."
    )
    reacquire_count: int = setting(
        4, paper=4, unit="windows", ge=1, help="N, of the M windows that must hold a strong peak of one cluster."
    )
    reacquire_score: float = setting(
        0.35, paper=0.4, ge=0, help="GCC-PHAT score from which a peak is strong (motion-consistency test)."
    )


@dataclass(frozen=True)
class OwnRateConfig(Settings):
    """Bounds on the own TDOA rate of the filters that keep one (alpha-beta, kalman)."""

    max_rate: float = setting(
        0.0, paper=0.0, unit="samples/s", ge=0, help="Largest own TDOA rate kept (samples/s; 0: no bound)."
    )
    rate_decay: float = setting(
        0.0,
        paper=0.0,
        unit="s",
        ge=0,
        help="Time constant with which a predicted source's own rate decays to 0 (s; 0: none).",
    )


def assign(
    pred: np.ndarray,
    gates: np.ndarray,
    peaks: np.ndarray,
    *,
    scores: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    barred: np.ndarray | None = None,
    extra: np.ndarray | None = None,
) -> tuple[int, ...]:
    """Joint, order-keeping assignment: peak index per source, -1 = none.

    The cost of source i taking peak j is (|peak_j - pred_i| / gate_i)^2 - weights_i * score_j + extra_j,
    of taking none 1 (any peak inside the gate is preferred to none); barred (k x peaks, bool) marks
    peaks a source may not take. The least total cost among the assignments that keep the values
    ascending and use each peak at most once.
    """
    w = np.zeros(pred.size) if weights is None or scores is None else weights
    s = np.zeros(peaks.size) if scores is None else np.nan_to_num(scores)
    add = np.zeros(peaks.size) if extra is None else extra
    no = np.zeros((pred.size, peaks.size), dtype=bool) if barred is None else barred
    options = []  # per source: (peak index, value, cost), "none" first, then the cheapest first
    for p, g, wi, bar in zip(pred.tolist(), gates.tolist(), w.tolist(), no, strict=True):
        cost = (np.abs(peaks - p) / g) ** 2 - wi * s + add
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


def best_cluster(windows: Sequence[np.ndarray], width: float) -> tuple[float, np.ndarray] | None:
    """The cluster of peaks (one array per window) present in the most windows: (centre s, member
    flag per window), None without peaks.

    Every peak is tried as a centre; its members are, per window, the nearest peak within `width`;
    the centre is then the members' mean. Ties go to the earliest candidate (deterministic).
    """
    candidates = np.concatenate([w for w in windows if w.size]) if any(w.size for w in windows) else np.zeros(0)
    best: tuple[float, np.ndarray] | None = None
    for cand in candidates.tolist():
        near = [(np.abs(w - cand).min() if w.size else np.inf) for w in windows]
        flags = np.array(near) <= width
        if best is None or flags.sum() > best[1].sum():
            chosen = [w[np.argmin(np.abs(w - cand))] for w, f in zip(windows, flags, strict=True) if f]
            best = (float(np.mean(chosen)), flags)
    return best


class NearestPeakTracker(TrackerBase):
    """The paper's tracker (`filter = "paper"`): each source takes the peak nearest its eq. 21 prediction.

    Beyond the paper, each off in its preset: peaks below min_score are never taken, and the
    motion-consistency test (`reacquire`) moves a source onto a cluster of strong peaks it does not follow.
    """

    def __init__(
        self, init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None
    ) -> None:
        super().__init__(init, config, desired=desired, a=a)
        self.nearest: NearestConfig = config.nearest
        # the motion-consistency test's memory: per recent window, its strong peaks (carried to now by
        # the ego-motion model) and which sources took a strong peak in it
        self._recent: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(self.nearest.reacquire_windows, 1))
        self.reacquired = 0

    def predict(self, cmd: CmdVel | None, dt: float, a: float) -> np.ndarray:
        """Equation 21 plus the source's own rate: the TDOAs (s) expected now."""
        return np.clip(self.tau + dt * (ego_rate(self.tau, cmd, a, self.config) + self.rate), -a, a)

    def gates(self, a: float) -> np.ndarray:
        """Half-width of each source's gate (s) for the next window (widened while it is predicted)."""
        return widened_gates(self.config.gate, self.config.rate, self.lost_windows, a)

    def _barred(self, peaks: TdoaPeaks) -> np.ndarray:
        """Peaks below min_score, for every source; and, for a source re-acquiring (gate widened), the
        tau = 0 artefact zone: a tracked source still passes through 0 (the goal of an orientation task),
        only the wide gate is kept from locking onto the artefact that sits there in every window."""
        widened = self.lost_windows > WIDEN_AFTER
        zone = np.abs(peaks.tdoa) <= ZERO_WIDTH / self.config.rate
        weak = np.nan_to_num(peaks.score, nan=0.0) < self.config.min_score
        return (widened[:, None] & zone[None, :]) | weak[None, :]

    def update(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float, a: float) -> TdoaTrack:
        pred = self.predict(cmd, dt, a)
        gates = self.gates(a)
        weights, barred = np.full(self.k, self.nearest.score_weight), self._barred(peaks)
        # a peak in the tau = 0 zone costs ZERO_PENALTY more: the artefact there (a fan on the robot)
        # must not hold a source that sits just beside it, while a source on it is still taken
        zone = np.abs(peaks.tdoa) <= ZERO_WIDTH / self.config.rate
        extra = np.where(zone, ZERO_PENALTY, 0.0)
        combo = np.array(
            assign(pred, gates, peaks.tdoa, scores=peaks.score, weights=weights, barred=barred, extra=extra)
        )
        measured = combo >= 0
        z = pred.copy()
        z[measured] = peaks.tdoa[combo[measured]]
        self._correct(pred, z, measured, dt)
        order = np.argsort(self.tau, kind="stable")
        if np.any(order != np.arange(self.k)):  # keep the label order even if the filter crossed them:
            self._reorder(order)  # each state moves as a whole, so no label keeps another's motion
        self._bound_rate(measured, dt, a)
        self.lost_windows = np.where(measured, 0, self.lost_windows + 1)
        # Long-lost sources forget their own motion: extrapolating it further would only drift.
        self.rate = np.where(self.lost, 0.0, self.rate)
        if self.nearest.reacquire_windows > 0:
            measured = measured | self._reacquire_step(peaks, cmd, dt, a, combo, measured, gates)
        return self._track(peaks, measured)

    def _correct(self, pred: np.ndarray, z: np.ndarray, measured: np.ndarray, dt: float) -> None:
        """The state after the window: the paper's tracker takes the peak (z = pred where none)."""
        self.tau = z

    def _reorder(self, order: np.ndarray) -> None:
        self.tau, self.rate = self.tau[order], self.rate[order]

    def _bound_rate(self, measured: np.ndarray, dt: float, a: float) -> None:
        """The own rate's bounds: none without an own rate."""

    def _restart(self, i: int) -> None:
        """Source i was moved by the motion-consistency test: no own motion, not predicted."""
        self.rate[i], self.lost_windows[i] = 0.0, 0

    # --- the motion-consistency test -------------------------------------------------------------------

    def _reacquire_step(
        self,
        peaks: TdoaPeaks,
        cmd: CmdVel | None,
        dt: float,
        a: float,
        combo: np.ndarray,
        measured: np.ndarray,
        gates: np.ndarray,
    ) -> np.ndarray:
        """Remember this window's strong peaks (after carrying the older ones), then `reacquire`."""
        self._carry(cmd, dt, a)
        strong = self.nearest.reacquire_score
        scores = np.nan_to_num(peaks.score, nan=0.0)
        taken_score = scores[np.maximum(combo, 0)] if scores.size else np.zeros(self.k)  # empty: gated
        strong_taken = measured & (taken_score >= strong)
        self._recent.append((peaks.tdoa[scores >= strong].copy(), strong_taken))
        return self.reacquire(gates)

    def _carry(self, cmd: CmdVel | None, dt: float, a: float) -> None:
        """Move the remembered peaks by the TDOA change the robot's own motion caused (equation 21),
        so that a still source's peaks of the last M windows still line up while the robot turns."""
        if cmd is None or dt == 0 or not self._recent:
            return
        for i, (taus, taken) in enumerate(self._recent):
            if taus.size:
                moved = taus + dt * ego_rate(taus, cmd, a, self.config)
                self._recent[i] = (np.clip(moved, -a, a), taken)

    def reacquire(self, gates: np.ndarray) -> np.ndarray:
        """The motion-consistency test: move a source onto a cluster of strong peaks it does not follow.

        Strong peaks (score >= reacquire_score) of the last M = reacquire_windows windows, carried to
        now by the ego-motion model, are clustered (+-REACQUIRE_WIDTH samples; one peak per window).
        A cluster present in N >= reacquire_count of the windows, outside every source's gate and the
        tau = 0 artefact zone, takes over the source with the fewest strong measurements in those M
        windows if that number is below the cluster's count and the label order is kept (the nearest
        such source). A consistent source is never displaced by a cluster weaker than its own record.

        Returns:
            per source, whether it was moved (it counts as measured in this window).
        """
        rate = self.config.rate
        jumped = np.zeros(self.k, dtype=bool)
        # peaks a source's gate already explains, and the artefact zone, are no candidates
        zero = ZERO_WIDTH / rate
        free = [
            taus[(np.abs(taus) > zero) & np.all(np.abs(taus[:, None] - self.tau[None, :]) > gates, axis=1)]
            for taus, _ in self._recent
        ]
        found = best_cluster(free, REACQUIRE_WIDTH / rate)
        if found is None or int(found[1].sum()) < self.nearest.reacquire_count:
            return jumped
        centre, members = found
        count = int(members.sum())
        support = np.sum([taken for _, taken in self._recent], axis=0)
        order = np.argsort(np.abs(self.tau - centre), kind="stable")
        for i in order:
            trial = self.tau.copy()
            trial[i] = centre
            if support[i] < count and np.all(np.diff(trial) > 0):
                self._jump(int(i), centre, members)
                jumped[i] = True
                break
        return jumped

    def _jump(self, i: int, centre: float, members: np.ndarray) -> None:
        """Restart source i at `centre` with the cluster's record."""
        self.tau[i] = centre
        self._restart(i)
        for w, (taus, taken) in enumerate(self._recent):
            flags = taken.copy()
            flags[i] = bool(members[w])
            # the cluster's peaks are spent: they must not pull another source too
            keep = np.abs(taus - centre) > REACQUIRE_WIDTH / self.config.rate
            self._recent[w] = (taus[keep], flags)
        self.reacquired += 1


class OwnRateTracker(NearestPeakTracker):
    """A nearest-peak tracker that also keeps each source's own TDOA rate r (s/s): the prediction is
    equation 21 plus T_e r, and the taken peak corrects both (`_correct`, per subclass)."""

    own: OwnRateConfig

    def _bound_rate(self, measured: np.ndarray, dt: float, a: float) -> None:
        """Keep the own rates plausible: decay a predicted source's rate (rate_decay), bound every rate
        (max_rate), and stop a track held at +-A from pushing on (its rate says nothing there)."""
        c, rate = self.own, self.config.rate
        if c.rate_decay > 0 and dt > 0:
            phi = np.where(measured, 1.0, np.exp(-dt / c.rate_decay))
            self.rate = self.rate * phi
            self._decay_rate_spread(phi)
        if c.max_rate > 0:
            self.rate = np.clip(self.rate, -c.max_rate / rate, c.max_rate / rate)
            edge = np.abs(self.tau) >= a
            self.tau = np.clip(self.tau, -a, a)
            self.rate = np.where(edge & (np.sign(self.rate) == np.sign(self.tau)), 0.0, self.rate)

    def _decay_rate_spread(self, phi: np.ndarray) -> None:
        """The rate was multiplied by phi (K,): a filter that knows its spread scales it alike."""
