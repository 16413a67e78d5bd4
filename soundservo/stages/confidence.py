"""Window confidence: the probability that a window's best peak is a direct path.

A logistic model of three things the TDOA stage knows about every window, with no look-ahead:

- the best peak's score s1 (with coherence weighting: the coherence-weighted agreement of the bins'
  phases at its lag, 1 for a pure delay);
- its margin over the second peak, s1 - s2 (a reflection as strong as the best peak makes the choice
  between them a coin toss; a window with one peak has s2 = 0);
- the window's energy over the running noise floor (dB, the smallest window energy of the last
  `GATE_FLOOR_WINDOW` seconds (stages.tdoa), clipped to 0-30 dB): a window of reverberation tail or of noise alone
  is at the floor.

P = 1 / (1 + exp(-(b + w_s s1 + w_m (s1 - s2) + w_e snr / 10))). The weights were fitted by maximum
likelihood on the tune rooms of bench/bench_perception.py (seeds 0-39, speech and noise bursts, every
window, silent ones included) with the default front end, by `python -m bench.fit_confidence`, which
also reports the gate on the report rooms (1000-1099). With other front-end settings (`--preset paper`)
the scores mean something else: refit before gating on them.
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["CONFIDENCE_WEIGHTS", "NoiseFloor", "confidence_features", "window_confidence"]

# (bias, best score, margin over the second peak, dB over the noise floor / 10): python -m bench.fit_confidence
CONFIDENCE_WEIGHTS = (-3.849, 5.109, 16.029, 0.583)
SNR_CLIP_DB = 30.0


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
    """P(best peak within one sample of a direct path) of each window (W,), in (0, 1); 0 without peaks."""
    z = confidence_features(score, snr_db) @ np.asarray(weights, dtype=np.float64)
    p = 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function, without overflow for large |z|
    has_peak = np.isfinite(np.asarray(score, dtype=np.float64)[:, :1]).any(axis=1)
    return np.where(has_peak, p, 0.0)


class NoiseFloor:
    """The running noise floor of a stream of window energies: the smallest of the last `memory`
    windows, the current one included (the TDOA stage's relative gate and the confidence use it)."""

    def __init__(self, memory: int) -> None:
        self._history: deque[float] = deque(maxlen=max(1, memory))

    def floors(self, energy: np.ndarray) -> np.ndarray:
        """The floor (W,) of each of the next windows' energies (W,), in stream order."""
        out = np.empty(np.size(energy))
        # Sequential on purpose: the running floor must be the same window by window and in batch.
        for i, e in enumerate(np.ravel(energy).tolist()):
            self._history.append(e)
            out[i] = min(self._history)
        return out

    @staticmethod
    def snr_db(energy: np.ndarray, floor: np.ndarray) -> np.ndarray:
        """dB of each energy over its floor: 0 for silence at a silent floor, SNR_CLIP_DB over a zero one."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.nan_to_num(10.0 * np.log10(np.asarray(energy) / floor), nan=0.0, posinf=SNR_CLIP_DB)
