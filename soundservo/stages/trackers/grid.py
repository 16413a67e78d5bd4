"""The grid tracker: a histogram Bayes filter per source over (TDOA, own rate) that weighs every peak and takes none."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from soundservo.log.records import CmdVel, TdoaPeaks, TdoaTrack
from soundservo.settings import Settings, setting
from soundservo.stages.trackers.base import ZERO_WIDTH, ConfidenceGate, Init, TrackerBase, ego_rate

if TYPE_CHECKING:
    from soundservo.stages.track import TrackerConfig

__all__ = ["GridConfig", "GridTracker"]

# Spread (samples/s) of the own rate at the init, before any peak: one second of a 2 samples/s^1.5
# acceleration, a person walking slowly across the pair's axis.
RATE_PRIOR = 2.0


@dataclass(frozen=True)
class GridConfig(Settings):
    """The grid filter (`filter = "grid"`).

    It assumes nothing about which peak is the source's: every peak is evidence, weighted by its score,
    and any may be clutter. The source's peaks pile up over the windows where it is, while clutter, spread
    over [-A, A], only bends the posterior a little; so a few wrong peaks in a row do not move the track,
    as they move a filter that takes the peak its gate holds.
    """

    step: float = setting(0.25, paper=0.25, unit="samples", gt=0, help="TDOA cell of the grid (samples).")
    max_rate: float = setting(
        8.0, paper=8.0, unit="samples/s", gt=0, help="Largest own TDOA rate of the grid, +-max_rate (samples/s)."
    )
    rate_step: float = setting(1.0, paper=1.0, unit="samples/s", gt=0, help="Own-rate cell of the grid (samples/s).")
    diffusion: float = setting(
        0.65, paper=0.65, unit="samples/s^0.5", ge=0, help="Random walk of the TDOA (samples/s^0.5)."
    )
    rate_diffusion: float = setting(
        2.2, paper=2.2, unit="samples/s^1.5", ge=0, help="Random walk of the own rate (samples/s^1.5)."
    )
    rate_jump: float = setting(
        0.0, paper=0.0, unit="1/s", ge=0, help="Jumps of the own rate to any value per s (a walker starts; 0: none)."
    )
    sigma: float = setting(0.7, paper=0.7, unit="samples", gt=0, help="Width of one peak's likelihood (samples).")
    contrast: float = setting(
        5.0, paper=5.0, ge=0, help="c in a peak's likelihood 1 + c score^2 exp(-d^2 / 2 sigma^2) (1: maybe clutter)."
    )
    zero_weight: float = setting(
        0.3, paper=0.3, ge=0, le=1, help="Factor on the likelihood of a peak in the tau = 0 artefact zone (1: as any)."
    )
    gate_confidence: float | None = setting(
        0.44,
        paper=None,
        unit="probability",
        ge=0,
        lt=1,
        help="Windows whose confidence (stages.confidence) is below this are predicted over (off: none).",
    )
    gate_per_source: bool = setting(
        False, paper=False, help="With K >= 2, gate each source on the peaks outside the others' gates."
    )
    gate_presence: float | None = setting(
        None,
        paper=None,
        unit="probability",
        ge=0,
        lt=1,
        help="Windows whose presence (P a source is heard, stages.confidence) is below this are predicted over.",
    )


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
    """The posterior of one source over (TDOA, own rate).

    Cells of `step` samples over [-A, A] times `rate_step` samples/s over [-max_rate, max_rate].
    Prediction: each rate row is shifted by (ego-motion of equation 21 + rate) * T_e (linear
    interpolation), then blurred by the random walks. Update: the posterior is multiplied by the
    likelihood of all the window's peaks, 1 + contrast * sum_j score_j^2 N(tau - peak_j; sigma) (1: every
    peak may be clutter and the source may be silent).
    """

    def __init__(self, tau0: float, a: float, c: GridConfig, rate: float) -> None:
        self.c, self.hz = c, rate
        self.step = c.step / rate
        n = int(np.ceil(a / self.step))
        self.t = np.arange(-n, n + 1) * self.step
        m = int(np.floor(c.max_rate / c.rate_step))
        self.v = np.arange(-m, m + 1) * (c.rate_step / rate)
        # the init is as certain as one peak (sigma); the gate's width made it too loose (measured)
        prior_t = np.exp(-0.5 * ((self.t - tau0) / (c.sigma / rate)) ** 2)
        prior_v = np.exp(-0.5 * (self.v / (RATE_PRIOR / rate)) ** 2)
        self.p = prior_v[:, None] * prior_t[None, :]
        self.p /= self.p.sum()
        self.half = max(1, round(1.0 / c.step))  # the estimate: mean over +-1 sample of the mode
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
            sig_t = c.diffusion * np.sqrt(dt) / c.step
            sig_v = c.rate_diffusion * np.sqrt(dt) / c.rate_step
            bt = _gauss_matrix(self.t.size, sig_t).T
            bv = _gauss_matrix(self.v.size, sig_v)
            bv /= bv.sum(axis=0, keepdims=True)  # columns sum to 1: no rate mass is lost
            if c.rate_jump > 0:
                jump = -np.expm1(-c.rate_jump * dt)  # P(at least one jump in dt), a Poisson process
                bv = (1.0 - jump) * bv + jump / self.v.size  # a jump lands on any rate alike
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
        sigma = c.sigma / self.hz
        d = (self.t[None, :] - peaks[:, None]) / sigma
        weight = scores**2 * np.where(np.abs(peaks) <= ZERO_WIDTH / self.hz, c.zero_weight, 1.0)
        like = 1.0 + c.contrast * np.sum(weight[:, None] * np.exp(-0.5 * d * d), axis=0)
        p = self.p * like[None, :]
        self.p = p / p.sum()


class GridTracker(TrackerBase):
    """One `_Grid` posterior per source, made at the first window (it needs A).

    Peaks below min_score are no evidence; for source i the peaks within the gate of another source's
    prediction are that source's, so two labels do not merge on the stronger source. A source is measured
    when an evidence peak lies within its gate of the new estimate. The motion-consistency test is not used.
    """

    def __init__(
        self, init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None
    ) -> None:
        super().__init__(init, config, desired=desired, a=a)
        self.grid: GridConfig = config.grid
        self._grids: list[_Grid] | None = None
        g = self.grid
        self._confidence = None
        if g.gate_confidence is not None:
            self._confidence = ConfidenceGate(g.gate_confidence, g.gate_per_source, self.k)

    def rate_sigma(self) -> np.ndarray:
        """The posterior's spread of each own rate (inf before the first window)."""
        if self._grids is None:
            return np.full(self.k, np.inf)
        return np.array([g.rate_std() for g in self._grids])

    def _heard(self, peaks: TdoaPeaks) -> bool:
        """Whether a source is heard in the window: its presence reaches gate_presence (off, or a record
        without the field, NaN: yes). Between words and in a talker's pauses the confidence gate still
        passes many windows, on the fan's or the ventilation's steady peaks."""
        g = self.grid
        return g.gate_presence is None or not math.isfinite(peaks.presence) or peaks.presence >= g.gate_presence

    def update(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float, a: float) -> TdoaTrack:
        c = self.config
        if self._grids is None:
            self._grids = [_Grid(float(t), a, self.grid, c.rate) for t in self.tau]
        for g in self._grids:
            g.predict(dt * ego_rate(g.t, cmd, a, c), dt)
        pred = np.array([g.mode()[0] for g in self._grids])
        scores = np.nan_to_num(peaks.score, nan=0.0)
        evidence = scores >= c.min_score
        gate = c.gate / c.rate
        confident = np.ones(self.k, dtype=bool)
        if self._confidence is not None:
            confident = self._confidence.confident(peaks, pred, gate)  # an unreliable source: predict only
        if not self._heard(peaks):  # the peaks are the room's noise (a fan, a vent, the tail), not a source
            confident = np.zeros(self.k, dtype=bool)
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
        return self._track(peaks, measured)
