"""The direct-path oracle's pooling (bench/bench_edge.py) on correlations built by hand."""

from __future__ import annotations

import numpy as np

from bench.bench_edge import ONE_SAMPLE, _pooled_hits, _shifted


def _bump(lags: np.ndarray, at: float, height: float) -> np.ndarray:
    return height * np.exp(-0.5 * ((lags - at) / (0.3 * ONE_SAMPLE)) ** 2)


def test_shifting_moves_a_peak_by_the_shift() -> None:
    lags = np.arange(-80, 81) * ONE_SAMPLE / 4
    moved = _shifted(_bump(lags, 2 * ONE_SAMPLE, 1.0), lags, -3 * ONE_SAMPLE)
    assert abs(lags[np.argmax(moved)] + ONE_SAMPLE) < 1e-12


def test_aligned_pooling_finds_a_moving_weak_peak_that_plain_pooling_and_one_window_miss() -> None:
    """A source whose TDOA moves half a sample per window, its peak 0.5 high, beside a still
    reflection 0.6 high: every window's best lag is the reflection; the sum of 10 windows aligned on
    the source's motion holds the source at 5 against the smeared reflection; unaligned, the source smears."""
    lags = np.arange(-80, 81) * ONE_SAMPLE / 4
    truth = -8 * ONE_SAMPLE + 0.5 * ONE_SAMPLE * np.arange(30)
    corr = np.stack([_bump(lags, t, 0.5) + _bump(lags, 10 * ONE_SAMPLE, 0.6) for t in truth])
    late = np.arange(30) >= 9

    def exact(w: int, k: int) -> float:
        return truth[w] - truth[k]

    assert _pooled_hits(corr, lags, truth, exact, late, 1) == 0.0
    assert _pooled_hits(corr, lags, truth, exact, late, 10) == 1.0
    assert _pooled_hits(corr, lags, truth, lambda w, k: 0.0, late, 10) == 0.0
