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

Beyond the paper (the `default` preset turns them on; `--preset paper` turns them off):

- `min_score`: a peak whose GCC-PHAT score is below it is never taken (with p = 5 peaks over [-A, A]
  a +-1.5-sample gate nearly always holds a random peak, and random peaks score low).
- The motion-consistency test (`reacquire_windows` > 0, see `Tracker.reacquire`): the strong peaks of
  the last M windows, each carried to the current window by the robot's own motion (equation 21), are
  clustered; a cluster that no gate explains and that holds more of those windows than a source's own
  strong measurements takes that source over (label order kept, the tau = 0 zone excluded). It brings
  back a source that outran its gate or a track that settled on a spurious peak or a reflection.

Filters (beyond the paper): "alpha-beta" and "kalman" keep, per source, the TDOA and a constant rate of
the source's own motion r (s/s); the prediction is equation 21 plus T_e * r, and the taken peak corrects
both (alpha-beta: fixed gains; kalman: the gains of a 2-state Kalman filter). `max_rate` and
`rate_decay` bound that rate (off: measured no gain). "grid" (the default) takes no peak at all: a
histogram Bayes filter per source over (TDOA, r), predicted the same way, updated with the likelihood of
every peak weighted by its score (see `_Grid`). Measured (bench/bench_track.py, a source on an arc
around the still robot, RT60 0.58 s, 40 report rooms): within one sample in 82 % of windows against
55 % for kalman with min_score and the motion-consistency test; kalman fails by association (it follows
the clutter its gate holds once a few wrong peaks moved it), not by its dynamics. `source_rate()` gives
r (the part of each TDOA's rate the robot's own motion does not explain), `predicted()` which sources
were not measured in the last window.

Determinism: the same inputs give bit-identical outputs; `servo` and the offline `TrackStage` share
this code, and both use `window_dt` and the command rule of `TrackStage` (the latest `/cmd_vel` whose
log time is before the window's end).
"""

from __future__ import annotations

import enum
import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from soundservo.errors import BadInput
from soundservo.log import topics
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.model import DEFAULT_MODEL, Accel, UnicycleModel
from soundservo.settings import Settings, derived, setting
from soundservo.stages.confidence import NoiseFloor, window_confidence
from soundservo.stages.features import check_tdoa_range, tdoa_jacobian

__all__ = ["TrackStage", "Tracker", "TrackerConfig", "window_dt"]


class FilterMode(enum.StrEnum):
    """How a source's TDOA is estimated from the window's peaks."""

    PAPER = "paper"  # the prediction (eq. 21), then the nearest peak
    ALPHA_BETA = "alpha-beta"
    KALMAN = "kalman"  # eq. 21 as input, a constant-velocity model of the source's own rate
    GRID = "grid"  # a histogram Bayes filter over (TDOA, own rate): every peak weighed, none taken


@dataclass(frozen=True)
class TrackerConfig(Settings):
    """Parameters of the tracker. Widths are in samples at `rate` (seconds = samples / rate).

    Attributes:
        gate: half-width of each source's gate around its prediction (samples).
        rate: the processing rate (Hz) the widths are counted at.
        l_hat: approximated source range l_hat used by the prediction (m); from [model].
        d_x: microphone midpoint ahead of the drive axle D_x (m); from [model].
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
            gate, or the motion-consistency test) never takes a peak there (see init_cluster).
        min_score: peaks scoring below this are never taken (0, the paper: every peak is a candidate).
            GCC-PHAT scores of peaks on a source are mostly above 0.3, of spurious ones mostly below.
        gate_confidence: the grid filter takes no peak of a window whose confidence
            (stages.confidence: its best score, that score's margin over the second peak's, its energy
            over the noise floor) is below this: the window is predicted over, as if empty (None = off,
            the paper). Unlike the TDOA stage's gate the peaks stay in /tdoa/peaks for the first step.
            One source only (K = 1) unless gate_per_source: with two, a window's second peak is often
            the other source, and the margin it weighs means nothing.
            0.44 (the default): on the tune rooms of bench_perception it keeps 66 % of the speech windows
            at a precision of 0.80 (0.3: 80 % at 0.72, under issue 11's 0.75), and it holds the closed
            loop (bench_sim tune seeds 0-19: paper-a and hard-behind 100 %, as with 0.3) and the
            tracking of a moving source (README, "Following a walking speaker").
        confidence_memory: windows of the noise floor's memory (the smallest window energy; 56 ~ 3 s).
        gate_per_source: with K >= 2 sources, gate each source on its own confidence: that of the peaks
            outside the other sources' gates (its best one's margin over the other peaks there, not over
            the other source); a source below gate_confidence is predicted over, the others still take
            their peaks (False: no confidence gate with K >= 2). With K = 1 the same as without.
            Off by default: no gain measured (bench_track arc+bursts, tune seeds: 57.6 % of windows
            within one sample without it, 56.9-57.6 % with it; paper-b tune seeds 0-19: 100 % without,
            95 % with it at 0.44).
        zero_penalty: added to the cost of taking a peak in the tau = 0 zone (0, the paper). Below 1
            (the cost of taking nothing) a zone peak is still taken when alone, but loses to any other
            peak within gate * sqrt(zero_penalty) of a prediction at 0: a source just beside the
            artefact (a fan on the robot) is no longer held by it.
        reacquire_windows: M, the windows of strong peaks remembered for the motion-consistency test
            (0, the paper: off). See `Tracker.reacquire`.
        reacquire_count: N, how many of the M windows must hold a strong peak of one cluster.
        reacquire_score: a peak is strong when its score is at least this.
        reacquire_width: cluster half-width of the test (samples).
        max_rate: largest source rate the filters keep (samples/s; 0, the paper: no bound). A peak
            taken at the edge of the gate moves a Kalman rate by about 1.5-2 samples/s; a few wrong
            takes in a row reach 10-18 samples/s (measured in reverberant rooms), and with the track
            then predicted for many windows (min_score refuses most peaks) it coasts to +-A. A person
            walking at 1 m/s 1.5 m away changes the TDOA by at most about A v / l, 10 samples/s. With
            a bound, a track held at +-A also stops its rate.
        rate_decay: time constant (s) with which a predicted source's own rate decays to 0 (0, the
            paper: no decay, the rate is held). A stale rate is extrapolated less the longer no peak
            confirms it; with the Kalman filter the rate's variance decays with it.
        grid_step: TDOA cell of the "grid" filter (samples).
        grid_rate: largest source rate of the grid filter (samples/s); grid_rate_step its cell.
        grid_diffusion: random walk of the TDOA per source (samples / s^0.5), grid filter.
        grid_rate_diffusion: random walk of the source rate (samples/s / s^0.5), grid filter.
        grid_sigma: width of one peak's likelihood (samples), grid filter.
        grid_contrast: c in a peak's likelihood 1 + c * score^2 * exp(-d^2 / 2 sigma^2) (1: the peak is
            clutter or the source is silent), grid filter.
        grid_zero_weight: factor on the likelihood of a peak in the tau = 0 artefact zone (zero_width),
            grid filter: 1 counts it like any peak; below 1 the artefact (a fan on the robot, in every
            window) pulls less on a source that passes beside it, and a source on it is followed less.
        ego_latency: delay (s) between a command and the robot acting on it, in the model of the
            robot that turns each command into the velocity equation 21 is driven with (0 with both
            accelerations inf, the paper: the command is the velocity). See `Tracker.ego_velocity`.
        ego_accel_u, ego_accel_omega: the model's acceleration limits (m/s^2, rad/s^2; None = none).
    """

    gate: float = setting(
        2.5, paper=1.5, unit="samples", help="Half-width of each source's gate around its prediction (samples)."
    )
    rate: float = derived(16000.0, source="tdoa", help="The processing rate (Hz) the widths are counted at.")
    l_hat: float = derived(
        DEFAULT_MODEL.l_hat, source="model", help="Approximated source range l_hat used by the prediction (m)."
    )
    d_x: float = derived(DEFAULT_MODEL.d_x, source="model", help="Microphone midpoint ahead of the drive axle D_x (m).")
    max_lost: int = setting(
        10, paper=10, unit="windows", help="Consecutive predicted windows after which a source is reported lost."
    )
    widen_after: int = setting(
        3, paper=3, unit="windows", help="Consecutive predicted windows after which the gate starts to widen."
    )
    widen_rate: float = setting(
        2.0,
        paper=2.0,
        unit="samples/window",
        help="Gate growth per further predicted window (samples), up to the whole range.",
    )
    filter: FilterMode = setting(
        FilterMode.GRID,
        paper="paper",
        help="'paper' (the prediction, then the nearest peak), 'alpha-beta' or 'kalman'.",
    )
    alpha: float = setting(0.3, paper=0.3, help="Gains of the alpha-beta filter (dimensionless).")
    beta: float = setting(0.01, paper=0.01, help="Gains of the alpha-beta filter (dimensionless).")
    meas_sigma: float = setting(
        1.0, paper=1.0, unit="samples", help="Standard deviation of a measured TDOA, for the Kalman filter (samples)."
    )
    source_accel: float = setting(
        2.0,
        paper=2.0,
        unit="samples/s^1.5",
        help="Spectral density of the source's TDOA acceleration, for the Kalman filter, as a standard deviation (samples / s^1.5).",
    )
    model_sigma: float = setting(
        0.5,
        paper=0.5,
        unit="samples/s^0.5",
        help="Random walk of the TDOA not explained by the model (l_hat error), for the Kalman filter (samples / s^0.5).",
    )
    score_weight: float = setting(
        0.0, paper=0.0, help="W in the cost of taking a peak, (distance / gate)^2 - w * score."
    )
    zero_width: float = setting(
        0.25,
        paper=0.25,
        unit="samples",
        help="Half-width of the tau = 0 artefact zone (samples): re-acquisition (a widened gate, or the motion-consistency test) never takes a peak there (see init_cluster).",
    )
    min_score: float = setting(
        0.35, paper=0.0, help="Peaks scoring below this are never taken (0, the paper: every peak is a candidate)."
    )
    gate_confidence: float | None = setting(
        0.44,
        paper=None,
        unit="probability",
        help="The grid filter takes no peak of a window whose confidence (stages.confidence: its best score, that score's margin over the second peak's, its energy over the noise floor) is below this: the window is predicted over, as if empty (None = off, the paper).",
    )
    confidence_memory: int = setting(
        56, paper=56, unit="windows", help="Windows of the noise floor's memory (the smallest window energy."
    )
    gate_per_source: bool = setting(
        False,
        paper=False,
        help="With K >= 2 sources, gate each source on its own confidence: that of the peaks outside the other sources' gates (its best one's margin over the other peaks there, not over the other source).",
    )
    zero_penalty: float = setting(
        0.0, paper=0.0, help="Added to the cost of taking a peak in the tau = 0 zone (0, the paper)."
    )
    reacquire_windows: int = setting(
        10,
        paper=0,
        unit="windows",
        help="M, the windows of strong peaks remembered for the motion-consistency test (0, the paper: off).",
    )
    reacquire_count: int = setting(
        4, paper=4, unit="windows", help="N, how many of the M windows must hold a strong peak of one cluster."
    )
    reacquire_score: float = setting(0.35, paper=0.4, help="A peak is strong when its score is at least this.")
    reacquire_width: float = setting(1.0, paper=1.0, unit="samples", help="Cluster half-width of the test (samples).")
    max_rate: float = setting(0.0, paper=0.0, unit="samples/s", help="Largest source rate the filters keep (samples/s.")
    rate_decay: float = setting(
        0.0, paper=0.0, unit="s", help="Time constant (s) with which a predicted source's own rate decays to 0 (0, the."
    )
    grid_step: float = setting(0.25, paper=0.25, unit="samples", help="TDOA cell of the 'grid' filter (samples).")
    grid_rate: float = setting(
        8.0, paper=8.0, unit="samples/s", help="Largest source rate of the grid filter (samples/s)."
    )
    grid_rate_step: float = setting(1.0, paper=1.0, unit="samples/s", help="TODO.")
    grid_diffusion: float = setting(
        0.65,
        paper=0.65,
        unit="samples/s^0.5",
        help="Random walk of the TDOA per source (samples / s^0.5), grid filter.",
    )
    grid_rate_diffusion: float = setting(
        2.2, paper=2.2, unit="samples/s^1.5", help="Random walk of the source rate (samples/s / s^0.5), grid filter."
    )
    grid_sigma: float = setting(
        0.7, paper=0.7, unit="samples", help="Width of one peak's likelihood (samples), grid filter."
    )
    grid_contrast: float = setting(
        5.0,
        paper=5.0,
        help="C in a peak's likelihood 1 + c * score^2 * exp(-d^2 / 2 sigma^2) (1: the peak is clutter or the source is silent), grid filter.",
    )
    grid_zero_weight: float = setting(
        0.3, paper=0.3, help="Factor on the likelihood of a peak in the tau = 0 artefact zone (zero_width),."
    )
    # the P3-DX firmware's TransAccel / RotAccel and the scenarios' 50 ms (issue 12, measured)
    ego_latency: float = setting(
        0.05,
        paper=0.0,
        unit="s",
        help="Delay (s) between a command and the robot acting on it, in the model of the robot that turns each command into the velocity equation 21 is driven with (0 with both.",
    )
    ego_accel_u: float | None = setting(
        0.3, paper=None, unit="m/s^2", help="The model's acceleration limits (m/s^2, rad/s^2."
    )
    ego_accel_omega: float | None = setting(
        math.radians(100), paper=None, unit="rad/s^2", help="The model's acceleration limits (m/s^2, rad/s^2."
    )

    def validate(self) -> None:
        try:
            object.__setattr__(self, "filter", FilterMode(self.filter))
        except ValueError:
            raise BadInput(f"filter must be paper, alpha-beta, kalman or grid, got {self.filter!r}") from None
        grid = (self.grid_step, self.grid_rate, self.grid_rate_step, self.grid_sigma)
        if not all(v > 0 for v in grid) or self.grid_diffusion < 0 or self.grid_rate_diffusion < 0:
            raise BadInput("grid_step, grid_rate, grid_rate_step, grid_sigma must be > 0, the diffusions >= 0")
        if self.grid_contrast < 0 or not (0 <= self.grid_zero_weight <= 1):
            raise BadInput(
                f"grid_contrast must be >= 0 and grid_zero_weight in [0, 1], got {self.grid_contrast}, "
                f"{self.grid_zero_weight}"
            )
        if not (self.gate > 0 and self.rate > 0 and self.l_hat > 0):
            raise BadInput(f"gate, rate, l_hat must be positive, got {self.gate}, {self.rate}, {self.l_hat}")
        if self.max_lost < 0 or self.widen_after < 0 or self.widen_rate < 0:
            raise BadInput("max_lost, widen_after and widen_rate must not be negative")
        if self.reacquire_windows < 0 or not (self.reacquire_count >= 1) or self.reacquire_width <= 0:
            raise BadInput("reacquire_windows must be >= 0, reacquire_count >= 1, reacquire_width > 0")
        accels = [v for v in (self.ego_accel_u, self.ego_accel_omega) if v is not None]
        if not (self.ego_latency >= 0 and math.isfinite(self.ego_latency)) or not all(v > 0 for v in accels):
            raise BadInput("ego_latency must be finite and >= 0 s, ego_accel_u and ego_accel_omega > 0 or none")
        if not (self.max_rate >= 0) or not (self.rate_decay >= 0):
            raise BadInput(f"max_rate and rate_decay must be >= 0, got {self.max_rate}, {self.rate_decay}")
        if not (self.gate_confidence is None or 0 <= self.gate_confidence < 1) or self.confidence_memory < 1:
            raise BadInput(
                f"gate_confidence must be in [0, 1) or none and confidence_memory >= 1 window, got "
                f"{self.gate_confidence}, {self.confidence_memory}"
            )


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


def _best_cluster(windows: Sequence[np.ndarray], width: float) -> tuple[float, np.ndarray] | None:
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


def _assign(
    pred: np.ndarray,
    gates: np.ndarray,
    peaks: np.ndarray,
    *,
    scores: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    barred: np.ndarray | None = None,
    extra: np.ndarray | None = None,
) -> tuple[int, ...]:
    """Joint, order-keeping assignment: peak index per source, -1 = none (see the module docstring).

    The cost of source i taking peak j is (|peak_j - pred_i| / gate_i)^2 - weights_i * score_j
    + extra_j; barred (k x peaks, bool) marks peaks a source may not take.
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


def _gauss_matrix(n: int, sigma: float) -> np.ndarray:
    """(n, n) matrix M with M[i, j] = Gaussian weight of moving from cell j to cell i (3 sigma, sums 1
    over i away from the edges); the identity for sigma = 0."""
    if sigma <= 0:
        return np.eye(n)
    r = int(max(1.0, 3.0 * sigma))
    d = np.arange(n)[:, None] - np.arange(n)[None, :]
    k = np.exp(-0.5 * (d / sigma) ** 2) * (np.abs(d) <= r)
    return k / np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2).sum()


class _Grid:
    """The "grid" filter of one source: a histogram Bayes filter over (TDOA, source rate).

    The posterior lives on cells of grid_step samples over [-A, A] times grid_rate_step samples/s over
    [-grid_rate, grid_rate]. Prediction: each rate row is shifted by (ego-motion of equation 21 + rate)
    * T_e (linear interpolation), then blurred by the random walks. Update: the posterior is multiplied
    by the likelihood of all the window's peaks, 1 + contrast * sum_j score_j^2 N(tau - peak_j; sigma)
    (1: every peak may be clutter and the source may be silent). So no single peak is ever "taken":
    a spurious peak near the track only bends the posterior a little, while the peaks of the source
    pile up over the windows; the Kalman filter instead follows whatever peak its gate holds.
    """

    def __init__(self, tau0: float, a: float, c: TrackerConfig) -> None:
        self.c = c
        self.step = c.grid_step / c.rate
        n = int(np.ceil(a / self.step))
        self.t = np.arange(-n, n + 1) * self.step
        m = int(np.floor(c.grid_rate / c.grid_rate_step))
        self.v = np.arange(-m, m + 1) * (c.grid_rate_step / c.rate)
        # the init is as certain as one peak (grid_sigma); the gate's width made it too loose (measured)
        prior_t = np.exp(-0.5 * ((self.t - tau0) / (c.grid_sigma / c.rate)) ** 2)
        prior_v = np.exp(-0.5 * (self.v / (c.source_accel / c.rate)) ** 2)
        self.p = prior_v[:, None] * prior_t[None, :]
        self.p /= self.p.sum()
        self.half = max(1, round(1.0 / c.grid_step))  # the estimate: mean over +-1 sample of the mode
        self._blur_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def predict(self, ego: np.ndarray, dt: float) -> None:
        """Move the posterior by ego (s per cell, the robot's own motion over dt) plus rate * dt."""
        if dt <= 0:
            return
        src = (self.t[None, :] - ego[None, :] - self.v[:, None] * dt - self.t[0]) / self.step
        i0 = np.floor(src).astype(int)
        w = src - i0
        size = self.t.size
        rows = np.arange(self.v.size)[:, None]

        def at(i: np.ndarray) -> np.ndarray:
            ok = (i >= 0) & (i < size)
            return np.where(ok, self.p[rows, np.clip(i, 0, size - 1)], 0.0)

        p = (1.0 - w) * at(i0) + w * at(i0 + 1)
        blur_v, blur_t = self._blurs(dt)
        p = blur_v @ p @ blur_t
        total = p.sum()
        self.p = p / total if total > 0 else np.full_like(p, 1.0 / p.size)

    def _blurs(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The random walks over dt as matrices (rate rows: v x v; TDOA: t x t), cached per dt.

        Gaussian kernels truncated at 3 sigma; the TDOA's mass leaving [-A, A] is lost (and the
        posterior renormalised), the rate's is folded back at the edges (the bound is a limit).
        """
        if dt not in self._blur_cache:
            c = self.c
            sig_t = c.grid_diffusion * np.sqrt(dt) / c.grid_step
            sig_v = c.grid_rate_diffusion * np.sqrt(dt) / c.grid_rate_step
            bt = _gauss_matrix(self.t.size, sig_t).T
            bv = _gauss_matrix(self.v.size, sig_v)
            bv /= bv.sum(axis=0, keepdims=True)  # columns sum to 1: no rate mass is lost
            self._blur_cache = {dt: (bv, bt)}  # one dt in practice (fixed windows); keep one
        return self._blur_cache[dt]

    def mode(self) -> tuple[float, float]:
        """(TDOA s, own rate s/s): the mean of the +-1 sample around the marginal's highest cell."""
        m = self.p.sum(axis=0)
        j = int(np.argmax(m))
        lo, hi = max(0, j - self.half), min(m.size, j + self.half + 1)
        part = self.p[:, lo:hi]
        mass = float(part.sum())
        tau = float(np.sum(self.t[lo:hi] * m[lo:hi]) / mass)
        rate = float(np.sum(self.v * part.sum(axis=1)) / mass)
        return tau, rate

    def rate_std(self) -> float:
        """Standard deviation (s/s) of the own rate around the mode (the same +-1 sample as `mode`)."""
        m = self.p.sum(axis=0)
        j = int(np.argmax(m))
        part = self.p[:, max(0, j - self.half) : min(m.size, j + self.half + 1)].sum(axis=1)
        w = part / part.sum()
        mean = float(np.sum(self.v * w))
        return float(np.sqrt(np.sum(w * (self.v - mean) ** 2)))

    def update(self, peaks: np.ndarray, scores: np.ndarray) -> None:
        """Multiply by the likelihood of the peaks (s) with their scores."""
        c = self.c
        if peaks.size == 0:
            return
        sigma = c.grid_sigma / c.rate
        d = (self.t[None, :] - peaks[:, None]) / sigma
        weight = scores**2 * np.where(np.abs(peaks) <= c.zero_width / c.rate, c.grid_zero_weight, 1.0)
        like = 1.0 + c.grid_contrast * np.sum(weight[:, None] * np.exp(-0.5 * d * d), axis=0)
        p = self.p * like[None, :]
        self.p = p / p.sum()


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
        # the motion-consistency test's memory: per recent window, its strong peaks (carried to now by
        # the ego-motion model) and which sources took a strong peak in it
        self._recent: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(self.config.reacquire_windows, 1))
        self.reacquired = 0
        self._grids: list[_Grid] | None = None  # the grid filter's posteriors, made at the first window
        self._floor = NoiseFloor(c.confidence_memory)  # for the confidence gate
        self._ego: UnicycleModel | None = None  # the robot's response to the commands (ego_*), None = the command
        if c.ego_latency > 0 or c.ego_accel_u is not None or c.ego_accel_omega is not None:
            accel = Accel(c.ego_accel_u or math.inf, c.ego_accel_omega or math.inf)
            # no velocity limits: the commands it gets were clamped by the law and the robot already
            self._ego = UnicycleModel((0.0, 0.0, 0.0), accel, c.ego_latency)

    @property
    def lost(self) -> np.ndarray:
        """Per source: predicted for more than `max_lost` consecutive windows."""
        return self.lost_windows > self.config.max_lost

    def source_motion(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per source, read-only: the own TDOA rate r that eq. 21 does not explain (s/s; 0 without a
        filter), its standard deviation (s/s; the Kalman filter's, NaN for alpha-beta, inf for the
        paper's tracker; the grid's posterior spread), and the consecutive windows it was only predicted
        (0 = measured now)."""
        known = {"kalman": np.sqrt(self._cov[:, 1, 1]), "alpha-beta": np.full(self.k, np.nan)}
        if self._grids is not None:
            known["grid"] = np.array([g.rate_std() for g in self._grids])
        sigma = known.get(self.config.filter, np.full(self.k, np.inf))
        return self.rate.copy(), np.array(sigma, dtype=np.float64), self.lost_windows.copy()

    def _validate(self, a: float) -> None:
        check_tdoa_range(self.desired[np.isfinite(self.desired)], a)

    def gates(self, a: float) -> np.ndarray:
        """Half-width of each source's gate (s) for the next window."""
        c = self.config
        extra = c.widen_rate * np.maximum(self.lost_windows - c.widen_after, 0)
        return np.minimum((c.gate + extra) / c.rate, 2.0 * a)

    def _barred(self, peaks: TdoaPeaks) -> np.ndarray:
        """A source re-acquiring (gate widened) may not take a peak of the tau = 0 artefact zone.

        A tracked source still passes through tau = 0 (the goal of an orientation task); only the
        wide gate is kept from locking onto the artefact that sits there in every window. Peaks
        scoring below `min_score` are barred for every source.
        """
        widened = self.lost_windows > self.config.widen_after
        zone = np.abs(peaks.tdoa) <= self.config.zero_width / self.config.rate
        weak = np.nan_to_num(peaks.score, nan=0.0) < self.config.min_score
        return (widened[:, None] & zone[None, :]) | weak[None, :]

    def predict(self, cmd: CmdVel | None, dt: float, a: float) -> np.ndarray:
        """Equation 21 (plus the source's own rate in the filter modes): the TDOAs (s) expected now."""
        qdot = np.zeros(2) if cmd is None else np.array([cmd.u, cmd.omega], dtype=np.float64)
        j = tdoa_jacobian(self.tau, a, self.config.l_hat, self.config.d_x)
        return np.clip(self.tau + dt * (j @ qdot + self.rate), -a, a)

    def ego_velocity(self, cmd: CmdVel | None, dt: float) -> CmdVel | None:
        """The robot's mean (u m/s, omega rad/s) over the dt (s) after `cmd` was given: equation 21's input.

        Without a model (ego_* at the paper's values) it is the command itself. With one, a unicycle
        with the robot's latency and acceleration limits receives every command, and the velocity over
        the window is its displacement over dt: a robot that is still turning up to (or down from) its
        command moves less (more) than the command says, and that difference would otherwise be read
        as the source's own motion (issue 12: fed forward, it commands the same turn again).
        """
        if self._ego is None or dt <= 0:
            return cmd
        ego = self._ego
        x0, y0, th0 = ego.x, ego.y, ego.theta
        ego.advance_to(ego.time)  # a command due now takes effect before the new one is queued
        ego.schedule(0.0 if cmd is None else cmd.u, 0.0 if cmd is None else cmd.omega)
        ego.step(dt)
        forward = (ego.x - x0) * math.cos(th0) + (ego.y - y0) * math.sin(th0)
        return CmdVel(forward / dt, (ego.theta - th0) / dt)

    def step(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float) -> TdoaTrack:
        """One window: predict with `cmd` applied for `dt` (s), take the peaks, update, return the track."""
        cmd = self.ego_velocity(cmd, dt)
        a = float(peaks.a)
        if self._a is None:
            self._a = a
            self._validate(a)
        if self.config.filter == "grid":
            return self._grid_step(peaks, cmd, dt, a)
        pred = self.predict(cmd, dt, a)
        gates = self.gates(a)
        weights, barred = np.full(self.k, self.config.score_weight), self._barred(peaks)
        # a peak in the tau = 0 zone costs zero_penalty more: the artefact there (a fan on the robot)
        # must not hold a source that sits just beside it, while a source on it is still taken
        zone = np.abs(peaks.tdoa) <= self.config.zero_width / self.config.rate
        extra = np.where(zone, self.config.zero_penalty, 0.0)
        combo = np.array(
            _assign(pred, gates, peaks.tdoa, scores=peaks.score, weights=weights, barred=barred, extra=extra)
        )
        measured = combo >= 0
        z = pred.copy()
        z[measured] = peaks.tdoa[combo[measured]]
        self._update(pred, z, measured, dt)
        self._bound_rate(measured, dt, a)
        self.lost_windows = np.where(measured, 0, self.lost_windows + 1)
        # Long-lost sources forget their own motion: extrapolating it further would only drift.
        self.rate = np.where(self.lost, 0.0, self.rate)
        if self.config.reacquire_windows > 0:
            self._carry(cmd, dt, a)
            scores = np.nan_to_num(peaks.score, nan=0.0)
            taken_score = scores[np.maximum(combo, 0)] if scores.size else np.zeros(self.k)  # empty: gated
            strong_taken = measured & (taken_score >= self.config.reacquire_score)
            self._recent.append((peaks.tdoa[scores >= self.config.reacquire_score].copy(), strong_taken))
            jumped = self.reacquire(gates)
            measured = measured | jumped
        return TdoaTrack(stamp=peaks.stamp, tdoa=self.tau.copy(), measured=measured, desired=self.desired)

    def _confident(self, peaks: TdoaPeaks, pred: np.ndarray) -> np.ndarray:
        """Per source (K,): whether its confidence (stages.confidence) reaches gate_confidence. A source's
        confidence is that of the window's peaks outside the other sources' gates around their
        predictions `pred` (s; with K = 1: every peak, the window's own confidence); the noise floor is
        the smallest window energy of the last confidence_memory windows, this one included."""
        energy = np.array([float(peaks.energy)])
        snr = NoiseFloor.snr_db(energy, self._floor.floors(energy))
        tdoa, score = np.asarray(peaks.tdoa, dtype=np.float64), np.asarray(peaks.score, dtype=np.float64)
        gate = self.config.gate / self.config.rate
        out = np.ones(self.k, dtype=bool)
        for i in range(self.k):
            others = np.delete(pred, i)
            mine = np.all(np.abs(tdoa[:, None] - others[None, :]) > gate, axis=1)
            best_first = -np.sort(-score[mine])[None, :]
            out[i] = bool(window_confidence(best_first, snr)[0] >= self.config.gate_confidence)
        return out

    def _grid_step(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float, a: float) -> TdoaTrack:
        """One window of the grid filter (see `_Grid`); the motion-consistency test is not used.

        Peaks below min_score are no evidence; for source i the peaks within the gate of another
        source's prediction are that source's, so two labels do not merge on the stronger source.
        A source is measured when an evidence peak lies within its gate of the new estimate.
        """
        c = self.config
        if self._grids is None:
            self._grids = [_Grid(float(t), a, c) for t in self.tau]
        qdot = np.zeros(2) if cmd is None else np.array([cmd.u, cmd.omega], dtype=np.float64)
        for g in self._grids:
            g.predict(dt * (tdoa_jacobian(g.t, a, c.l_hat, c.d_x) @ qdot), dt)
        pred = np.array([g.mode()[0] for g in self._grids])
        scores = np.nan_to_num(peaks.score, nan=0.0)
        evidence = scores >= c.min_score
        # One source, or each source on its own peaks (gate_per_source): the confidence weighs the best
        # peak's margin over the second, which with two sources is often the other source (paper-b: 98 %
        # -> 92 % with the window's confidence gating both).
        confident = np.ones(self.k, dtype=bool)
        if c.gate_confidence is not None and (self.k == 1 or c.gate_per_source):
            confident = self._confident(peaks, pred)  # an unreliable source: predict only
        gate = c.gate / c.rate
        measured = np.zeros(self.k, dtype=bool)
        for i, g in enumerate(self._grids):
            others = np.delete(pred, i)
            own = evidence & confident[i] & np.all(np.abs(peaks.tdoa[:, None] - others[None, :]) > gate, axis=1)
            g.update(peaks.tdoa[own], scores[own])
            self.tau[i], self.rate[i] = g.mode()
            measured[i] = bool(np.any(np.abs(peaks.tdoa[own] - self.tau[i]) <= gate))
        self.tau = np.clip(self.tau, -a, a)
        order = np.argsort(self.tau, kind="stable")
        if np.any(order != np.arange(self.k)):  # the label order is kept: the posteriors move as a whole
            self.tau, self.rate = self.tau[order], self.rate[order]
            self._grids = [self._grids[j] for j in order]
        self.lost_windows = np.where(measured, 0, self.lost_windows + 1)
        return TdoaTrack(stamp=peaks.stamp, tdoa=self.tau.copy(), measured=measured, desired=self.desired)

    def _bound_rate(self, measured: np.ndarray, dt: float, a: float) -> None:
        """Keep the source rates plausible: decay a predicted source's rate (rate_decay), bound every
        rate (max_rate), and stop a track held at +-A from pushing on (its rate says nothing there)."""
        c = self.config
        if c.filter == "paper":
            return
        if c.rate_decay > 0 and dt > 0:
            phi = np.where(measured, 1.0, np.exp(-dt / c.rate_decay))
            self.rate = self.rate * phi
            self._cov[:, 1, :] *= phi[:, None]
            self._cov[:, :, 1] *= phi[:, None]
        if c.max_rate > 0:
            self.rate = np.clip(self.rate, -c.max_rate / c.rate, c.max_rate / c.rate)
            edge = np.abs(self.tau) >= a
            self.tau = np.clip(self.tau, -a, a)
            self.rate = np.where(edge & (np.sign(self.rate) == np.sign(self.tau)), 0.0, self.rate)

    def source_rate(self) -> np.ndarray:
        """Per source, the part of its TDOA rate that the robot's own motion does not explain (s/s).

        The filters' estimate of the source's own motion (0 for the paper's tracker, which has none,
        and for a lost source). Read-only: a copy. `predicted()` says which sources were not measured
        in the last window, `lost` which have been predicted for more than max_lost windows.
        """
        return np.where(self.lost, 0.0, self.rate).copy()

    def predicted(self) -> np.ndarray:
        """Per source: not measured in the last window (the track is the prediction)."""
        return self.lost_windows > 0

    def _carry(self, cmd: CmdVel | None, dt: float, a: float) -> None:
        """Move the remembered peaks by the TDOA change the robot's own motion caused (equation 21),
        so that a still source's peaks of the last M windows still line up while the robot turns."""
        if cmd is None or dt == 0 or not self._recent:
            return
        qdot = np.array([cmd.u, cmd.omega], dtype=np.float64)
        c = self.config
        for i, (taus, taken) in enumerate(self._recent):
            if taus.size:
                moved = taus + dt * (tdoa_jacobian(taus, a, c.l_hat, c.d_x) @ qdot)
                self._recent[i] = (np.clip(moved, -a, a), taken)

    def reacquire(self, gates: np.ndarray) -> np.ndarray:
        """The motion-consistency test: move a source onto a cluster of strong peaks it does not follow.

        Strong peaks (score >= reacquire_score) of the last M = reacquire_windows windows, carried to
        now by the ego-motion model, are clustered (+-reacquire_width samples; one peak per window).
        A cluster present in N >= reacquire_count of the windows, outside every source's gate and the
        tau = 0 artefact zone, takes over the source with the fewest strong measurements in those M
        windows if that number is below the cluster's count and the label order is kept (the nearest
        such source). This catches a source that outran its gate or a track that settled on a weak,
        spurious peak; a consistent source is never displaced by a cluster weaker than its own record.

        Returns:
            per source, whether it was moved (it counts as measured in this window).
        """
        c = self.config
        jumped = np.zeros(self.k, dtype=bool)
        # peaks a source's gate already explains, and the artefact zone, are no candidates
        zero = c.zero_width / c.rate
        free = [
            taus[(np.abs(taus) > zero) & np.all(np.abs(taus[:, None] - self.tau[None, :]) > gates, axis=1)]
            for taus, _ in self._recent
        ]
        found = _best_cluster(free, c.reacquire_width / c.rate)
        if found is None or int(found[1].sum()) < c.reacquire_count:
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
        """Restart source i at `centre`: no own motion, the initial uncertainty, the cluster's record."""
        c = self.config
        self.tau[i], self.rate[i], self.lost_windows[i] = centre, 0.0, 0
        self._cov[i] = np.diag([(c.gate / c.rate) ** 2, (c.source_accel / c.rate) ** 2])
        for w, (taus, taken) in enumerate(self._recent):
            flags = taken.copy()
            flags[i] = bool(members[w])
            # the cluster's peaks are spent: they must not pull another source too
            keep = np.abs(taus - centre) > c.reacquire_width / c.rate
            self._recent[w] = (taus[keep], flags)
        self.reacquired += 1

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
        if np.any(order != np.arange(self.k)):  # keep the label order even if the filter crossed them:
            # each state (TDOA, rate, covariance) moves as a whole, so no label keeps another's motion
            self.tau, self.rate, self._cov = self.tau[order], self.rate[order], self._cov[order]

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
    writes = frozenset({topics.TRACK})  # before `topics` names the class attribute below
    topics = frozenset({topics.PEAKS, topics.CMD_VEL})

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
        return [Message(topics.TRACK, msg.log_time, track)]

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
