"""Window confidence: the probability that a window's best peak is a direct path, and that a source
is heard at all.

Two logistic models of the same three things the TDOA stage knows about every window, with no look-ahead:

- the best peak's score s1 (with coherence weighting: the coherence-weighted agreement of the bins'
  phases at its lag, 1 for a pure delay);
- its margin over the second peak, s1 - s2 (a reflection as strong as the best peak makes the choice
  between them a coin toss; a window with one peak has s2 = 0);
- the window's energy over the running noise floor (dB, the smallest window energy of the last
  `GATE_FLOOR_WINDOW` seconds (stages.tdoa), clipped to 0-30 dB): a window of reverberation tail or of noise alone
  is at the floor.

P = 1 / (1 + exp(-(b + w_s s1 + w_m (s1 - s2) + w_e snr / 10))). The confidence (`window_confidence`,
CONFIDENCE_WEIGHTS) is P(best peak within one sample of the truth), fitted on every window of the tune
rooms of bench/bench_perception.py, silent ones included; the tracker gates on it. The presence
(`window_presence`, PRESENCE_WEIGHTS) is P(a source is heard rather than the room's noise alone), fitted
on the active windows of the same rooms against noise-only windows (sensor noise, generated rooms with
only a fan and ventilation, the silent stretches of measured recordings), with equal priors; above
PRESENCE_THRESHOLD a window holds sound. A steady noise is part of the floor once it has been heard for
GATE_FLOOR_WINDOW, so it counts as no source. Both are fitted with the default front end by
`python -m bench.fit_confidence` (docs/benchmarks.md, "The window confidence and the gate"); with other
front-end settings (`--preset paper`) the scores mean something else: refit before relying on them.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = [
    "CONFIDENCE_WEIGHTS",
    "PRESENCE_THRESHOLD",
    "PRESENCE_WEIGHTS",
    "NoiseFloor",
    "confidence_features",
    "window_confidence",
    "window_presence",
]

# (bias, best score, margin over the second peak, dB over the noise floor / 10): python -m bench.fit_confidence
CONFIDENCE_WEIGHTS = (-3.849, 5.109, 16.029, 0.583)
PRESENCE_WEIGHTS = (-2.974, -1.583, 6.163, 5.45)
# The presence above which a window holds sound: the lowest that keeps 95 % of every kind of the tune
# noise-only windows below it (python -m bench.fit_confidence).
PRESENCE_THRESHOLD = 0.69
SNR_CLIP_DB = 30.0
# Up to this many windows at once, the running floor is a loop over them (below, arrays cost more).
_LOOP_WINDOWS = 8


def confidence_features(score: np.ndarray, snr_db: np.ndarray) -> np.ndarray:
    """Features (W, 4) of windows: 1, s1, s1 - s2, clip(snr_db, 0, 30) / 10.

    Args:
        score: (W, p) peak scores, best first, NaN where a window has fewer peaks.
        snr_db: (W,) window energy over the running noise floor (dB).
    """
    s = np.nan_to_num(np.asarray(score, dtype=np.float64), nan=0.0)
    s1 = s[:, 0] if s.shape[1] else np.zeros(s.shape[0])
    s2 = s[:, 1] if s.shape[1] > 1 else np.zeros(s.shape[0])
    snr = np.clip(np.nan_to_num(np.asarray(snr_db, dtype=np.float64), nan=0.0), 0.0, SNR_CLIP_DB) / 10.0
    return np.column_stack([np.ones(s.shape[0]), s1, s1 - s2, snr])


def window_confidence(
    score: np.ndarray, snr_db: np.ndarray, weights: tuple[float, ...] = CONFIDENCE_WEIGHTS
) -> np.ndarray:
    """P(best peak within one sample of a direct path) of each window (W,), in (0, 1); 0 without peaks.

    Args:
        score: (W, p) peak scores, best first, NaN where a window has fewer peaks.
        snr_db: (W,) window energy over the running noise floor (dB, NoiseFloor.snr_db).
        weights: the logistic model's (bias, s1, s1 - s2, snr / 10).
    """
    f = confidence_features(score, snr_db)
    b, ws, wm, we = (float(w) for w in weights)
    # term by term, not a matrix product: each window's value is then the same whatever the batch
    z = b + ws * f[:, 1] + wm * f[:, 2] + we * f[:, 3]
    p = 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function, without overflow for large |z|
    has_peak = np.isfinite(np.asarray(score, dtype=np.float64)[:, :1]).any(axis=1)
    return np.where(has_peak, p, 0.0)


def window_presence(score: np.ndarray, snr_db: np.ndarray) -> np.ndarray:
    """P(a source is heard rather than the room's noise alone) of each window (W,), in (0, 1), equal
    priors; 0 without peaks. Arguments as `window_confidence`."""
    return window_confidence(score, snr_db, PRESENCE_WEIGHTS)


class NoiseFloor:
    """The running noise floor of a stream of window energies: the smallest of the last `memory`
    windows, the current one included (the TDOA stage's relative gate and the confidence use it)."""

    def __init__(self, memory: int) -> None:
        self._history: deque[float] = deque(maxlen=max(1, memory))

    def floors(self, energy: np.ndarray) -> np.ndarray:
        """The floor (W,) of each of the next windows' energies (W,), in stream order: the same window
        by window and in batch (a minimum is exact whatever the grouping)."""
        e = np.ravel(np.asarray(energy, dtype=np.float64))
        if e.size <= _LOOP_WINDOWS:  # a live stream's window or two: a loop costs less than the arrays
            out = np.empty(e.size)
            for i, v in enumerate(e.tolist()):
                self._history.append(v)
                out[i] = min(self._history)
            return out
        memory = self._history.maxlen or 1
        past = np.full(memory - 1, np.inf)  # inf where fewer windows came before
        kept = np.array(self._history)[-(memory - 1) :] if memory > 1 else past
        past[past.size - kept.size :] = kept
        self._history.extend(e.tolist())
        return sliding_window_view(np.concatenate([past, e]), memory).min(axis=1)

    @staticmethod
    def snr_db(energy: np.ndarray, floor: np.ndarray) -> np.ndarray:
        """dB of each energy over its floor: 0 for silence at a silent floor, SNR_CLIP_DB over a zero one."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.nan_to_num(10.0 * np.log10(np.asarray(energy) / floor), nan=0.0, posinf=SNR_CLIP_DB)
