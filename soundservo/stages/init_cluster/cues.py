"""What tells two still sources apart in their clusters' evidence: co-activity, directness, energy.

The evidence series of a centre is, per window, the GCC-PHAT score of the peak within the threshold of
it (0 where none). A source's direct path and its reflections rise and fall with its activity alike,
two sources do not: their series' rank correlation (`coactivity`) is near 0. Of one source's family the
direct path is the sharpest (`directness`: the mean score of its peaks, 1 = a pure delay). The louder
source drives the windows' energy while a second source's peaks give way to it, so their series
correlate with the energy apart (`energy_contrast`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from soundservo.stages.init_cluster.clusters import Window, members, peaks_of

__all__ = ["coactivity", "directness", "energy_contrast", "evidence"]


def evidence(peaks: Sequence[Window], centres: np.ndarray, threshold_s: float) -> np.ndarray:
    """Evidence series (centres, windows): the GCC-PHAT score of the peak nearest each centre (s) within
    `threshold_s` in each window, 0 where there is none (a gated window has none)."""
    tau, _, win, gcc = peaks_of(peaks)
    out = np.zeros((centres.size, len(peaks)))
    if tau.size:
        idx = members(centres, tau, win, threshold_s)
        out[:, : idx.shape[1]] = np.where(idx >= 0, gcc[np.maximum(idx, 0)], 0.0)
    return out


def directness(series: np.ndarray) -> np.ndarray:
    """Directness of each cluster (rows of `evidence`): the mean score of its member peaks, the windows
    without one left out (1 = a pure delay)."""
    return series.sum(axis=1) / np.maximum((series > 0).sum(axis=1), 1)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of each row (0-based), ties given their average rank (as scipy.stats.rankdata)."""
    order = np.argsort(x, axis=1, kind="stable")
    out = np.empty_like(x, dtype=np.float64)
    for r, (row, o) in enumerate(zip(x, order, strict=True)):
        sorted_row = row[o]
        starts = np.flatnonzero(np.r_[True, sorted_row[1:] != sorted_row[:-1]])
        ends = np.r_[starts[1:], row.size]
        avg = np.repeat((starts + ends - 1) / 2.0, ends - starts)
        out[r, o] = avg
    return out


def coactivity(series: np.ndarray) -> np.ndarray:
    """Spearman correlation matrix of the evidence series (rows); a constant series correlates 0."""
    ranks = _ranks(series)
    ranks -= ranks.mean(axis=1, keepdims=True)
    norm = np.sqrt((ranks**2).sum(axis=1))
    ok = norm > 0
    rho = np.zeros((series.shape[0], series.shape[0]))
    rho[np.ix_(ok, ok)] = (ranks[ok] @ ranks[ok].T) / np.outer(norm[ok], norm[ok])
    np.fill_diagonal(rho, 1.0)
    return rho


def energy_contrast(peaks: Sequence[Window], series: np.ndarray, weight: float) -> np.ndarray:
    """1 + w |eta_i - eta_j| for every pair of rows of `series`, eta_i the rank correlation of row i with
    the windows' energy; ones when w = 0."""
    contrast = np.ones((series.shape[0], series.shape[0]))
    if weight > 0:
        energy = np.array([p.energy for p in peaks], dtype=np.float64)
        eta = coactivity(np.vstack([series, energy]))[-1, :-1]  # each cluster's rank correlation with the energy
        contrast += weight * np.abs(eta[:, None] - eta[None, :])
    return contrast
