"""Clustering the first step's peaks (paper section III-B): deterministic 1-D greedy mode seeking.

1. every remaining peak is a candidate centre c; its members are, in each window, the peak nearest c
   within the threshold; 2. the best-scored candidate wins, and moves to its members' mean until they
   stay (mean shift); 3. every remaining peak within the threshold of it is removed; repeat. A cluster's
   score is frequency / (1 + RANK_WEIGHT mean rank) (the paper), or its members' summed GCC-PHAT scores
   over N (`weighting = "score"`); it is consistent when its frequency reaches `min_frequency`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from soundservo.log.records import TdoaPeaks
from soundservo.stages.init_cluster.config import InitClusterConfig, Weighting, ZeroPolicy
from soundservo.stages.init_cluster.constants import RANK_WEIGHT, REFINE
from soundservo.stages.init_cluster.turn import TurnedPeaks

__all__ = ["Cluster", "Heard", "Window", "cluster_peaks", "heard_at", "members", "peaks_of", "turn_of"]

Window = TdoaPeaks | TurnedPeaks  # one window's peaks, still or taken to the reference heading


@dataclass(frozen=True)
class Heard:
    """A TDOA with how often and how high it was heard (a chosen source of `TdoaInit`).

    Attributes:
        tdoa: s.
        frequency: share of the windows with a peak within the threshold of it (0..1).
        mean_rank: mean rank of those peaks (0 = a window's best).
    """

    tdoa: float
    frequency: float
    mean_rank: float


@dataclass(frozen=True)
class Cluster(Heard):
    """One cluster of peaks (a row of the table the command prints).

    Attributes:
        tdoa, frequency, mean_rank: its centre (the members' mean, s) and its members' (`Heard`).
        score: frequency / (1 + RANK_WEIGHT mean_rank), or the members' summed GCC-PHAT scores / N.
        consistent: frequency >= min_frequency.
        artefact: centred in the tau = 0 zone (excluded unless zero = "keep").
    """

    score: float
    consistent: bool
    artefact: bool

    @property
    def eligible(self) -> bool:
        """Can be chosen as a source (under the policy the cluster was made with)."""
        return self.consistent and not self.artefact


def turn_of(window: Window) -> float:
    """A window's turn from the first step's start heading (rad); 0 for a still window."""
    return getattr(window, "delta", 0.0)


def peaks_of(peaks: Sequence[Window]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All peaks as (tau s, rank, window index, GCC-PHAT score), grouped by window in input order."""
    tau = [p.tdoa for p in peaks]
    # a turned window holds each peak under both front/back hypotheses, side by side (turn.py)
    rank = [np.arange(p.tdoa.size, dtype=np.float64) // getattr(p, "hypotheses", 1) for p in peaks]
    win = [np.full(p.tdoa.size, i) for i, p in enumerate(peaks)]
    score = [np.nan_to_num(np.broadcast_to(p.score, p.tdoa.shape), nan=0.0) for p in peaks]
    if not tau:
        return np.empty(0), np.empty(0), np.empty(0, dtype=int), np.empty(0)
    t, r, w, s = np.concatenate(tau), np.concatenate(rank), np.concatenate(win), np.concatenate(score)
    ok = np.isfinite(t)  # NaN marks a missing peak; it keeps its place in the ranks
    return t[ok], r[ok], w[ok], s[ok]


def _origins(peaks: Sequence[Window]) -> np.ndarray:
    """For each peak of `peaks_of`, the index of the peak it was heard as: a turned window's two
    front/back copies of one peak share it (turn.py)."""
    out, start = [], 0
    for p in peaks:
        copies = getattr(p, "hypotheses", 1)
        out.append(start + np.arange(p.tdoa.size) // copies)
        start += -(-p.tdoa.size // copies)
    if not out:
        return np.empty(0, dtype=int)
    ok = np.isfinite(np.concatenate([p.tdoa for p in peaks]))
    return np.concatenate(out)[ok]


def members(centres: np.ndarray, tau: np.ndarray, win: np.ndarray, thr: float) -> np.ndarray:
    """Index of the peak nearest each centre, within thr, in each window: (centres, windows), -1 = none.

    Peaks are grouped by window with ranks ascending, so on a tie in distance the better rank wins.
    """
    dist = np.abs(tau[None, :] - centres[:, None])
    dist[dist > thr] = np.inf
    out = np.full((centres.size, int(win.max()) + 1), -1)
    starts = np.flatnonzero(np.r_[True, win[1:] != win[:-1]])
    for s, e in zip(starts, np.r_[starts[1:], win.size], strict=True):
        j = s + np.argmin(dist[:, s:e], axis=1)
        hit = np.isfinite(dist[np.arange(centres.size), j])
        out[hit, win[s]] = j[hit]
    return out


def _score(
    idx: np.ndarray, rank: np.ndarray, gcc: np.ndarray, n_windows: int, weighting: Weighting
) -> tuple[np.ndarray, ...]:
    """Frequency, mean rank and score of candidate member sets `idx` (candidates x windows)."""
    hit = idx >= 0
    count = hit.sum(axis=1)
    ranks = np.where(hit, rank[np.maximum(idx, 0)], 0.0).sum(axis=1)
    mean_rank = ranks / np.maximum(count, 1)
    freq = count / n_windows
    if weighting == Weighting.SCORE:
        return freq, mean_rank, np.where(hit, gcc[np.maximum(idx, 0)], 0.0).sum(axis=1) / n_windows
    return freq, mean_rank, freq / (1.0 + RANK_WEIGHT * mean_rank)


def cluster_peaks(peaks: Sequence[Window], config: InitClusterConfig) -> list[Cluster]:
    """Cluster the peaks of `peaks` (all of them; empty windows count), best score first."""
    tau, rank, win, gcc = peaks_of(peaks)
    origin = _origins(peaks)
    n = len(peaks)
    thr = config.threshold_s
    left = np.ones(tau.size, dtype=bool)
    clusters: list[Cluster] = []
    while left.any():
        t, r, w, g = tau[left], rank[left], win[left], gcc[left]
        idx = members(t, t, w, thr)
        best = int(np.argmax(_score(idx, r, g, n, config.weighting)[2]))
        idx, centre = idx[best : best + 1], float(t[best])
        for _ in range(REFINE):  # mean shift: move to the members' mean until the members stay
            new = float(np.mean(t[idx[0][idx[0] >= 0]]))
            if new == centre:
                break
            centre, idx = new, members(np.array([new]), t, w, thr)
        freq, mean_rank, score = (float(v[0]) for v in _score(idx, r, g, n, config.weighting))
        artefact = config.zero == ZeroPolicy.EXCLUDE and abs(centre) <= config.zero_width_s
        clusters.append(Cluster(centre, freq, mean_rank, score, freq >= config.min_frequency, artefact))
        # Never empty: some member lies within the threshold of the members' mean, so the loop ends.
        # A peak it takes is taken under both front/back hypotheses of a turn: the other copy would
        # make a mirror cluster as strong as this one (its scores are the same peaks').
        taken = np.flatnonzero(left)[np.abs(t - centre) <= thr]
        left[np.isin(origin, origin[taken])] = False
    return sorted(clusters, key=lambda c: -c.score)


def heard_at(peaks: Sequence[Window], tau: float, threshold: float) -> Heard:
    """`tau` (s) with the frequency and mean rank of the peaks within `threshold` (s) of it, one per window."""
    t, rank, win, _ = peaks_of(peaks)
    if not t.size:
        return Heard(tau, 0.0, 0.0)
    idx = members(np.array([tau]), t, win, threshold)[0]
    hit = idx[idx >= 0]
    return Heard(tau, hit.size / len(peaks), float(rank[hit].mean()) if hit.size else 0.0)
