"""Window confidence: the probability that a window's best peak is a direct path, and that a source
is heard at all.

Two logistic models of what the TDOA stage knows about every window, with no look-ahead. The
confidence reads three things:

- the best peak's score s1 (with coherence weighting: the coherence-weighted agreement of the bins'
  phases at its lag, 1 for a pure delay);
- its margin over the second peak, s1 - s2 (a reflection as strong as the best peak makes the choice
  between them a coin toss; a window with one peak has s2 = 0);
- the window's energy over the running noise floor (dB, the smallest window energy of the last
  `GATE_FLOOR_WINDOW` seconds (stages.tdoa), clipped to 0-30 dB): a window of reverberation tail or of noise alone
  is at the floor.

P = 1 / (1 + exp(-(b + w_s s1 + w_m (s1 - s2) + w_e snr / 10))). The confidence (`window_confidence`,
CONFIDENCE_WEIGHTS) is P(best peak within one sample of the truth), fitted on every window of the tune
rooms of bench/bench_perception.py, silent ones included; the tracker gates on it.

The presence (`window_presence`, PRESENCE_WEIGHTS) is P(a source is heard rather than the room's noise
alone): P = 1 / (1 + exp(-(b + w_e snr / 10 + w_u u))), with the same dB over the floor and the window's
spectro-temporal modulation u (dB, `Modulation`): how far each 1 kHz band's level moves across the
21 ms frames of the last MODULATION_MEMORY s. A steady noise (sensor noise, a fan, ventilation) moves
each band only by its estimate's own fluctuation, speech and bursts by several dB; u needs no floor, so
it holds from the stream's first window, where the running floor is whatever is heard then (a talker
who speaks from the first sample is at first his own floor). Fitted on the active windows of the same
rooms against noise-only windows (sensor noise, generated rooms with only a fan and ventilation, the
silent stretches of measured recordings), with equal priors; above PRESENCE_THRESHOLD a window holds
sound. A steady noise counts as no source. Both are fitted with the default front end by
`python -m bench.fit_confidence` (docs/benchmarks.md, "The window confidence and the gate"); with other
front-end settings (`--preset paper`) the scores mean something else: refit before relying on them.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from soundservo.stages import _fft
from soundservo.stages._windows import get_window

__all__ = [
    "CONFIDENCE_WEIGHTS",
    "MODULATION_MEMORY",
    "PRESENCE_THRESHOLD",
    "PRESENCE_WEIGHTS",
    "Modulation",
    "NoiseFloor",
    "confidence_features",
    "presence_features",
    "window_confidence",
    "window_presence",
]

# (bias, best score, margin over the second peak, dB over the noise floor / 10): python -m bench.fit_confidence
CONFIDENCE_WEIGHTS = (-3.849, 5.109, 16.029, 0.583)
# (bias, dB over the noise floor / 10, modulation in dB): python -m bench.fit_confidence
PRESENCE_WEIGHTS = (-16.444, 3.459, 13.656)
# The presence above which a window holds sound: the lowest that keeps 95 % of every kind of the tune
# noise-only windows below it (python -m bench.fit_confidence).
PRESENCE_THRESHOLD = 0.35
SNR_CLIP_DB = 30.0
# The modulation's frames: 21 ms (340 samples at 16 kHz, the front end's analysis frames), half
# overlapping, Hann-tapered, inside each window; their power summed over bands of 1 kHz (a band's level
# over about 40 spectral values fluctuates by under 1 dB in steady noise).
MODULATION_FRAME = 340 / 16000
MODULATION_BAND_HZ = 1000.0
# The modulation spans the last 0.25 s: a syllable or two, shorter than a talker's word gaps (0.3-0.5 s),
# so it falls soon after the sound stops.
MODULATION_MEMORY = 0.25
# Band powers below this (full scale 1, summed over a frame) count as this: digital silence stays finite.
_POWER_FLOOR = 1e-20
# Up to this many windows at once, the running floor is a loop over them (below, arrays cost more).
_LOOP_WINDOWS = 8


def _zero_nan(x: np.ndarray) -> np.ndarray:
    """x with NaN as 0 (np.nan_to_num(x, nan=0.0) for finite or NaN values, at a fraction of its cost
    per call: the features are computed for every chunk of a stream)."""
    return np.where(np.isnan(x), 0.0, x)


def _clipped_snr(snr_db: np.ndarray) -> np.ndarray:
    """clip(snr_db, 0, SNR_CLIP_DB) / 10 with NaN as 0 (an infinity clips to its end)."""
    return np.clip(_zero_nan(np.asarray(snr_db, dtype=np.float64)), 0.0, SNR_CLIP_DB) / 10.0


def confidence_features(score: np.ndarray, snr_db: np.ndarray) -> np.ndarray:
    """Features (W, 4) of windows: 1, s1, s1 - s2, clip(snr_db, 0, 30) / 10.

    Args:
        score: (W, p) peak scores, best first, NaN where a window has fewer peaks.
        snr_db: (W,) window energy over the running noise floor (dB).
    """
    s = _zero_nan(np.asarray(score, dtype=np.float64))
    s1 = s[:, 0] if s.shape[1] else np.zeros(s.shape[0])
    s2 = s[:, 1] if s.shape[1] > 1 else np.zeros(s.shape[0])
    snr = _clipped_snr(snr_db)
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


def presence_features(snr_db: np.ndarray, modulation_db: np.ndarray) -> np.ndarray:
    """Features (W, 3) of windows: 1, clip(snr_db, 0, 30) / 10, modulation_db (NaN as 0).

    Args:
        snr_db: (W,) window energy over the running noise floor (dB, NoiseFloor.snr_db).
        modulation_db: (W,) the windows' spectro-temporal modulation (dB, Modulation.of_windows).
    """
    snr = _clipped_snr(snr_db)
    u = _zero_nan(np.asarray(modulation_db, dtype=np.float64))
    return np.column_stack([np.ones(snr.shape[0]), snr, u])


def window_presence(
    score: np.ndarray, snr_db: np.ndarray, modulation_db: np.ndarray, weights: tuple[float, ...] = PRESENCE_WEIGHTS
) -> np.ndarray:
    """P(a source is heard rather than the room's noise alone) of each window (W,), in (0, 1), equal
    priors; 0 without peaks.

    Args:
        score: (W, p) peak scores, best first, NaN where a window has fewer peaks (only whether a
            window has a peak counts).
        snr_db: (W,) window energy over the running noise floor (dB, NoiseFloor.snr_db).
        modulation_db: (W,) the windows' spectro-temporal modulation (dB, Modulation.of_windows).
        weights: the logistic model's (bias, snr / 10, modulation).
    """
    f = presence_features(snr_db, modulation_db)
    b, we, wu = (float(w) for w in weights)
    z = b + we * f[:, 1] + wu * f[:, 2]  # term by term: the same value whatever the batch
    p = 0.5 * (1.0 + np.tanh(0.5 * z))
    has_peak = np.isfinite(np.asarray(score, dtype=np.float64)[:, :1]).any(axis=1)
    return np.where(has_peak, p, 0.0)


class Modulation:
    """The spectro-temporal modulation of a stream of windows (dB): the median over 1 kHz bands of the
    standard deviation of the band's level (dB) across the frames of the last `memory` windows.

    Each window's frames (MODULATION_FRAME, half overlapping, Hann) lie inside the window; a window
    early in the stream uses the windows so far. Steady noise keeps u near the fluctuation of a band's
    estimate (about 0.9 dB); speech and bursts, whose bands rise and fall from syllable to syllable,
    several dB. Sequential sums in a fixed order: one window at a time gives the bits of a batch.

    Args:
        rate: sample rate (Hz).
        window: samples per window.
        memory: windows spanned, the current one included (>= 1).
    """

    def __init__(self, rate: int, window: int, memory: int) -> None:
        self.frame = max(1, min(round(MODULATION_FRAME * rate), window))
        self.step = max(1, self.frame // 2)
        self.frames = (window - self.frame) // self.step + 1
        self.nfft = 1 << max(0, (self.frame - 1).bit_length())
        self.width = max(1, round(MODULATION_BAND_HZ * self.nfft / rate))
        self.bands = max(1, (self.nfft // 2 + 1) // self.width)
        self.taper = get_window("hann", self.frame)  # periodic Hann: the front end's, to the bit
        self.memory = max(1, memory)
        self._past = np.zeros((self.memory - 1, 2, self.bands))  # the latest windows' sums (of_windows)
        self._seen = 0  # windows so far

    def levels(self, own: np.ndarray) -> np.ndarray:
        """Band levels (W, frames, bands) in dB of the frames of each window's samples own (W, 2, window).

        Single precision up to the band sums (a level to 0.001 dB is far finer than the fluctuation it
        measures): half the transforms' time."""
        frames = sliding_window_view(np.asarray(own), self.frame, axis=-1)
        frames = frames[..., :: self.step, :][..., : self.frames, :]  # (W, 2, frames, frame)
        padded = np.zeros((*frames.shape[:-1], self.nfft), dtype=np.float32)
        np.multiply(frames, self.taper, out=padded[..., : self.frame], casting="same_kind")
        spec = _fft.rfft(padded)
        lr, li = spec.real, spec.imag
        power = np.multiply(lr, lr)
        power += np.multiply(li, li)
        return self.band_levels(power[:, 0] + power[:, 1])

    def band_levels(self, power: np.ndarray) -> np.ndarray:
        """Band levels (W, frames, bands) in dB from the frames' power |X_L|^2 + |X_R|^2 (W, frames,
        nfft // 2 + 1) in single precision: the TDOA stage passes its own frames' when they are these."""
        power = np.ascontiguousarray(power[..., : self.bands * self.width])
        band = power.reshape(*power.shape[:-1], self.bands, self.width).sum(axis=-1).astype(np.float64)
        return 10.0 * np.log10(np.maximum(band, _POWER_FLOOR))

    def of_windows(self, own: np.ndarray) -> np.ndarray:
        """The modulation (W,) in dB of the next windows, own (W, 2, window) their samples, in stream order."""
        return self.of_levels(self.levels(own) if len(own) else np.zeros((0, self.frames, self.bands)))

    def of_levels(self, level: np.ndarray) -> np.ndarray:
        """The modulation (W,) in dB of the next windows from their band levels (W, frames, bands)."""
        count = len(level)
        if count == 0:
            return np.zeros(0)
        # each window's sums over its frames of the levels and their squares: a reduction over an outer
        # axis adds the frames one after the other, in order, whatever the batch
        sums = np.stack([level.sum(axis=1), np.square(level).sum(axis=1)], axis=1)
        m = self.memory
        history = np.concatenate([self._past, sums])  # the m - 1 windows before (zeros before the stream)
        span = np.zeros((count, 2, self.bands))
        for k in range(m):  # a window's span, oldest first: the same order whatever the batch
            span += history[k : k + count]
        n = (np.minimum(self._seen + np.arange(count), m - 1) + 1.0) * self.frames  # frames in each span
        mean = span[:, 0] / n[:, None]
        variance = np.maximum(span[:, 1] / n[:, None] - mean**2, 0.0)  # dB levels: no cancellation to fear
        self._past = history[count:]
        self._seen += count
        return _row_median(np.sqrt(variance))


def _row_median(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=1) of a (W, n) array, n >= 1, without NaN: the middle of each sorted row, or
    the mean of the two middle values (their sum halved, as np.median computes it)."""
    n = x.shape[1]
    s = np.sort(x, axis=1)
    if n % 2:
        return s[:, n // 2].copy()
    return (s[:, n // 2 - 1] + s[:, n // 2]) / 2.0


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
