"""One TDOA from a stretch of two-channel audio, precise to a fraction of a sample (for the rig's checks).

The servo's front end (`soundservo.stages.tdoa`) is tuned for a moving robot and several sources; a
calibration wants one source, the finest lag it can get and a score that says whether a source was
heard at all. Here: Hann frames, their cross-spectra
summed ("sum" pooling, the paper's equation 18), PHAT on the sum weighted by the frames'
magnitude-squared coherence in a wide band, the correlation interpolated 8x by zero-padding and refined by a
parabola. Convention: tau = t_right - t_left (s), a source on the left gives tau > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.fft import irfft, rfft

__all__ = ["AGREE", "PairTdoa", "agreement", "densest", "frames_of", "pair_correlation", "pair_tdoa", "refine_peak"]

FRAME = 1024  # samples (21 ms at 48 kHz): short enough for a clap, long enough for the band's low end
BAND = (200.0, 20000.0)  # Hz: below, room modes and fans; the coherence weighting drops empty bins
UPSAMPLE = 8  # correlation interpolation (zero-padded spectrum); the parabola then refines it
_EPS = 1e-12
AGREE = 2.0 / 48000  # s: two windows hearing one still source agree within this (2 samples at 48 kHz)


@dataclass(frozen=True)
class PairTdoa:
    """The best lag of a stretch: tau (s) and its score (the PHAT correlation at the peak, 0..1)."""

    tau: float
    score: float


def frames_of(x: np.ndarray, frame: int = FRAME) -> np.ndarray:
    """(n, 2) samples cut into (k, frame, 2) frames with 50 % overlap (the tail shorter than a frame dropped)."""
    hop = frame // 2
    k = max(0, (len(x) - frame) // hop + 1)
    idx = np.arange(frame)[None, :] + hop * np.arange(k)[:, None]
    return np.asarray(x, dtype=np.float64)[idx]


def pair_correlation(frames: np.ndarray, rate: int, max_tau: float) -> np.ndarray:
    """GCC-PHAT over `frames` (k, n, 2), their cross-spectra summed, at the lags -reach..reach of
    1 / (rate UPSAMPLE) s each (reach = ceil(max_tau rate UPSAMPLE)); 1.0 at a pure delay, zeros for
    no frames or silence."""
    reach = int(np.ceil(max_tau * rate * UPSAMPLE))
    if len(frames) == 0:
        return np.zeros(2 * reach + 1)
    n = frames.shape[1]
    w = np.hanning(n)[None, :, None]
    spec = rfft(frames * w, axis=1)  # (k, bins, 2)
    cross = np.sum(spec[:, :, 1] * np.conj(spec[:, :, 0]), axis=0)  # right x conj(left): peak at +delay
    f = np.fft.rfftfreq(n, 1.0 / rate)
    band = (f >= BAND[0]) & (f <= BAND[1])
    mag = np.abs(cross)
    if not np.any(mag[band] > _EPS):
        return np.zeros(2 * reach + 1)
    # PHAT weighted by the frames' coherence: bins where the pair hears one sound count, bins of
    # independent noise (a speech recording's empty top octave) do not
    power = np.sum(np.abs(spec) ** 2, axis=0)
    coherence = mag**2 / np.maximum(power[:, 0] * power[:, 1], _EPS**2)
    weight = np.where(band, coherence, 0.0) if len(frames) > 1 else band.astype(np.float64)
    phat = weight * cross / np.maximum(mag, _EPS)
    m = n * UPSAMPLE
    corr = irfft(phat, m) * m / max(_EPS, 2.0 * float(weight.sum()))  # irfft counts each bin twice
    reach = min(m // 2 - 1, reach)
    return np.asarray(corr[np.arange(-reach, reach + 1) % m])


def refine_peak(values: np.ndarray, i: int) -> float:
    """Index of the peak at `i` refined by a parabola through it and its neighbours (i at an edge: i)."""
    if 0 < i < len(values) - 1:
        y0, y1, y2 = values[i - 1], values[i], values[i + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            return i + 0.5 * float(y0 - y2) / float(den)
    return float(i)


def pair_tdoa(frames: np.ndarray, rate: int, max_tau: float) -> PairTdoa:
    """The best lag of `pair_correlation` within +-max_tau s, and its score (0 for no frames or silence)."""
    values = pair_correlation(frames, rate, max_tau)
    reach = len(values) // 2
    i = int(np.argmax(values))
    if values[i] <= 0:
        return PairTdoa(0.0, 0.0)
    return PairTdoa(float((refine_peak(values, i) - reach) / (rate * UPSAMPLE)), float(values[i]))


def agreement(taus: np.ndarray) -> tuple[float, float]:
    """(median tau s, share of `taus` within AGREE of it): a still source gives the same TDOA window
    after window; independent noise (no source, a dead microphone) scatters over the whole lag range.
    A single window's score cannot tell them apart in a reverberant room."""
    t = np.asarray(taus, dtype=np.float64)
    if t.size == 0:
        return 0.0, 0.0
    med = float(np.median(t))
    return med, float(np.mean(np.abs(t - med) <= AGREE))


def densest(taus: np.ndarray) -> tuple[float, float]:
    """(median tau s of the largest group of `taus` within AGREE of one of them, that group's share):
    as `agreement`, but a few reflections' TDOAs do not pull the centre off the source's."""
    t = np.asarray(taus, dtype=np.float64)
    if t.size == 0:
        return 0.0, 0.0
    near = np.abs(t[:, None] - t[None, :]) <= AGREE
    best = near[int(np.argmax(near.sum(axis=1)))]
    return float(np.median(t[best])), float(np.mean(best))
