"""Harmonic anchoring for the first step: the TDOA of a voiced source from the bins at its pitch harmonics.

Beyond the paper (issue 11). Next to a broadband source (the paper's noise bursts, a fan, a vacuum
cleaner), a talker loses the GCC-PHAT peaks: PHAT gives every bin the same weight, and the broadband
source owns the bins between the speech's harmonics and every bin above them, so in a reverberant room
the speech's direct path is among a window's peaks in under half of the windows, and often not among
the clusters at all. Voiced speech tells its own bins apart: its power sits at the harmonics of its
pitch f0. Over the first step's audio (the robot and the sources still), per 32 ms frame:

    1. the log power spectrum of the two channels, minus its 9-bin (280 Hz) moving average: what stands
       out of the local spectrum, whatever its tilt (a fan's or a pink noise's slope is not a harmonic);
    2. the harmonicity h(f0) = the mean of (1) at k f0 up to 4 kHz, for f0 = 80-320 Hz; the frame's
       h = max over f0, its f0 the argmax;
    3. each bin's onset weight, the share of its power that is new over the 4 frames before (the direct
       sound leads an onset, its reverberation follows, as the TDOA stage's `onset_frames`);
    4. the PHAT cross-spectrum X_right X_left^* / |.|, steered to every lag tau of a 1/4-sample grid over
       +-1 ms: summed over the frame's harmonic bins (k f0 from 300 Hz to 4 kHz) weighted by their onset
       weight, and over all its bins weighted likewise.

At the end, the 30 % most harmonic frames are the voiced ones; the harmonic curve is the h-weighted
mean of their harmonic sums, minus half the mean of every frame's all-bin sum (a broadband source that
leaks into the harmonic bins is there too, and there relatively weaker). Its maximum, parabola-refined,
is the voiced source's TDOA, unless the voicing is under `min_voicing`. The voicing is the share of the
voiced frames whose f0 continues the frame before's (within 6 Hz): a voice's pitch glides, a noise's
best f0 jumps at random (noise of any colour, in a room or arriving as one pure delay: 0.07-0.23; a
talker next to the noise bursts: 0.55-0.95; measured on bench/rooms.py's tuning rooms and on white,
pink and brown noise; the harmonicity itself does not separate them, its maximum over f0 of a noise
periodogram reaches 0.8 when both channels carry the same noise). Every constant here was chosen on
the tuning rooms 0-39 of bench/bench_first_step.py (see the README).

Streaming: `push` takes the audio in blocks of any size (resampled to 16 kHz by the TDOA stage's
polyphase resampler, whose output does not depend on the blocks), frames are analysed as they complete,
and `anchor` may be asked at any time; the result does not depend on how the audio was cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soundservo.errors import BadInput
from soundservo.stages.tdoa import StreamingResampler

__all__ = ["RATE", "HarmonicAnchor", "HarmonicEvidence", "as_float"]

RATE = 16000  # Hz, the analysis rate
FRAME = 512  # samples (32 ms): harmonics 31 Hz apart are resolved for f0 >= 80 Hz
HOP = FRAME // 2
F0 = np.arange(80.0, 320.0, 2.0)  # Hz, the pitch candidates
F_MAX = 4000.0  # Hz, highest harmonic used (voiced speech has little harmonic power above)
F_MIN = 300.0  # Hz, lowest harmonic used for the TDOA (below, the GCC peak is too wide; a fan hums)
SMOOTH = 9  # bins of the moving average the log spectrum is whitened by
ONSET = 4  # frames of the onset weight
VOICED = 0.3  # share of the frames taken as voiced (the most harmonic ones)
CONTRAST = 0.5  # weight of the all-bin curve subtracted from the harmonic one
GLIDE = 6.0  # Hz, the largest f0 change between two frames 16 ms apart that counts as the same voice
MIN_HARMONICITY = 0.3  # the voiced frames' mean harmonicity under which nothing is voiced (silence: 0)
MAX_LAG = 1e-3  # s, the lag grid's half width (any pair up to 0.34 m apart)
_LAGS = np.arange(-round(MAX_LAG * RATE * 4), round(MAX_LAG * RATE * 4) + 1) / (4.0 * RATE)  # s


@dataclass(frozen=True)
class HarmonicAnchor:
    """The voiced source the harmonic evidence found.

    Attributes:
        tdoa: its TDOA (s), or NaN if there was no voice (`voicing` under the threshold) or no audio.
        voicing: share of the voiced frames whose pitch continues the frame before's (0..1; noise
            0.07-0.23, a talker next to noise bursts 0.55 or more).
        frames: how many 32 ms frames the evidence holds.
    """

    tdoa: float
    voicing: float
    frames: int

    @property
    def found(self) -> bool:
        return bool(np.isfinite(self.tdoa))


def as_float(samples: np.ndarray) -> np.ndarray:
    """Two-channel audio (n, 2), int16 or float at full scale 1, as float64 at full scale 1.

    Raises:
        BadInput: not two channels, or a float block with NaN or infinity.
    """
    x = np.asarray(samples)
    if x.ndim != 2 or x.shape[1] != 2:
        raise BadInput(f"/audio for the first step must have 2 channels, got shape {x.shape}")
    if x.dtype != np.int16 and not np.all(np.isfinite(x)):
        raise BadInput("/audio for the first step holds NaN or infinite samples")
    return x / 32768.0 if x.dtype == np.int16 else x.astype(np.float64)


def _harmonic_table(n_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Bin index of each harmonic k f0 <= F_MAX (f0 candidates x harmonics) and which entries are real."""
    k = np.arange(1, int(F_MAX // F0[0]) + 1)
    freq = F0[:, None] * k[None, :]
    valid = freq <= F_MAX
    idx = np.minimum(np.round(freq * FRAME / RATE).astype(int), n_bins - 1)
    return np.where(valid, idx, 0), valid


def _moving_average(p: np.ndarray, width: int) -> np.ndarray:
    """Moving average along the last axis over `width` bins (odd), edges extended (numpy only)."""
    half = width // 2
    padded = np.pad(p, [(0, 0)] * (p.ndim - 1) + [(half + 1, half)], mode="edge")
    c = np.cumsum(padded, axis=-1)
    return (c[..., width:] - c[..., :-width]) / width


class HarmonicEvidence:
    """Accumulates the harmonic evidence of two-channel audio (module docstring); streaming."""

    def __init__(self, rate: int) -> None:
        """`rate`: the audio's sample rate (Hz); it is resampled to 16 kHz."""
        self._resampler = None if rate == RATE else StreamingResampler(rate, RATE)
        self._buffer = np.zeros((0, 2))
        self._window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(FRAME) / FRAME)  # periodic Hann
        freq = np.fft.rfftfreq(FRAME, 1.0 / RATE)
        self._steer = np.exp(2j * np.pi * freq[None, :] * _LAGS[:, None])  # (lags, bins)
        self._table, self._valid = _harmonic_table(freq.size)
        self._usable = freq[self._table] >= F_MIN  # harmonic entries used for the TDOA
        self._recent = np.zeros((0, freq.size))  # power of the last ONSET frames
        self._h: list[np.ndarray] = []  # per batch of frames: harmonicity (F,), best f0 (F,)
        self._f0: list[np.ndarray] = []
        self._harmonic: list[np.ndarray] = []  # onset-weighted harmonic-bin sums (F, lags), their weights (F,)
        self._harmonic_w: list[np.ndarray] = []
        self._all = np.zeros(_LAGS.size)  # onset-weighted all-bin sum over every frame so far, its weight
        self._all_w = 0.0

    @property
    def frames(self) -> int:
        return int(sum(h.size for h in self._h))

    def push(self, samples: np.ndarray) -> None:
        """Add a block of audio (n, 2): int16, or float at full scale 1; channel 0 left, 1 right.

        Raises:
            BadInput: not two channels, or a float block with NaN or infinity.
        """
        x = as_float(samples)
        if self._resampler is not None:
            x = self._resampler.process(x)
        self._buffer = np.concatenate([self._buffer, x])
        n = (self._buffer.shape[0] - FRAME) // HOP + 1
        if n <= 0:
            return
        starts = np.arange(n) * HOP
        frames = self._buffer[starts[:, None] + np.arange(FRAME)[None, :]]  # (F, FRAME, 2)
        self._buffer = self._buffer[n * HOP :]
        self._analyse(np.fft.rfft(frames * self._window[None, :, None], axis=1))

    def _analyse(self, spec: np.ndarray) -> None:
        """Per-frame statistics of the spectra (F, bins, 2) of consecutive frames."""
        left, right = spec[..., 0], spec[..., 1]
        power = np.abs(left) ** 2 + np.abs(right) ** 2
        logp = np.log(power + 1e-20)
        white = logp - _moving_average(logp, SMOOTH)
        hs = (white[:, self._table] * self._valid).sum(axis=-1) / self._valid.sum(axis=-1)  # (F, f0s)
        best = np.argmax(hs, axis=1)
        onset = self._onset(power)
        cross = right * np.conj(left)
        phat = cross / np.maximum(np.abs(cross), 1e-20)
        mask = np.zeros(power.shape)
        rows = np.arange(power.shape[0])[:, None]
        use = self._valid[best] & self._usable[best]
        mask[rows, np.where(use, self._table[best], 0)] = use  # the frame's harmonic bins (bin 0 never used)
        weighted = phat * onset
        self._h.append(hs.max(axis=1))
        self._f0.append(F0[best])
        self._harmonic.append(np.real((weighted * mask) @ self._steer.T))
        self._harmonic_w.append((onset * mask).sum(axis=1))
        self._all += np.real(weighted.sum(axis=0) @ self._steer.T)
        self._all_w += float(onset.sum())

    def _onset(self, power: np.ndarray) -> np.ndarray:
        """Share of each bin's power that is new over the ONSET frames before it (F, bins), in [0, 1]."""
        history = np.concatenate([self._recent, power])
        t = np.arange(self._recent.shape[0], history.shape[0])
        total, count = np.zeros(power.shape), np.zeros(t.size)
        for j in range(1, ONSET + 1):  # the frames before, summed one by one (exact, whatever the range)
            ok = t - j >= 0
            total[ok] += history[t[ok] - j]
            count += ok
        before = total / np.maximum(count, 1)[:, None]
        self._recent = history[-ONSET:]
        return np.clip(1.0 - before / np.maximum(power, 1e-30), 0.0, 1.0)

    def curve(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The harmonic curve (module docstring) on its lag grid: (lags s, values, voicing); NaNs if empty."""
        if not self._h:
            return _LAGS, np.full(_LAGS.size, np.nan), float("nan")
        h, f0 = np.concatenate(self._h), np.concatenate(self._f0)
        voiced = h >= np.quantile(h, 1.0 - VOICED)
        continues = np.r_[False, np.abs(np.diff(f0)) <= GLIDE]
        wh = h[voiced]
        harmonic = (wh[:, None] * np.concatenate(self._harmonic)[voiced]).sum(axis=0)
        harmonic /= max(float((wh * np.concatenate(self._harmonic_w)[voiced]).sum()), 1e-20)
        broadband = self._all / max(self._all_w, 1e-20)
        # digital silence has a flat spectrum: every frame's best f0 the same, "continuous", harmonicity 0
        voicing = float(np.mean(continues[voiced])) if np.mean(wh) >= MIN_HARMONICITY else 0.0
        return _LAGS, harmonic - CONTRAST * broadband, voicing

    def anchor(self, a: float, min_voicing: float, exclude: float = 0.0) -> HarmonicAnchor:
        """The voiced source's TDOA within |tau| <= a + 1 sample (s), |tau| > `exclude` (s; the tau = 0
        artefact zone), or NaN when the voicing is under `min_voicing` or there is no audio."""
        lags, values, voicing = self.curve()
        frames = self.frames
        if not voicing >= min_voicing:  # also NaN
            return HarmonicAnchor(float("nan"), voicing, frames)
        allowed = (np.abs(lags) <= a + 1.0 / RATE) & (np.abs(lags) > exclude)
        if not allowed.any():
            return HarmonicAnchor(float("nan"), voicing, frames)
        v = np.where(allowed, values, -np.inf)
        i = int(np.argmax(v))
        tau = float(lags[i])
        if 0 < i < lags.size - 1 and np.isfinite(v[i - 1]) and np.isfinite(v[i + 1]):
            den = v[i - 1] - 2 * v[i] + v[i + 1]
            if den < 0:  # a parabola through the three, to a fraction of the 1/4-sample grid
                tau += float(0.5 * (v[i - 1] - v[i + 1]) / den) * (lags[1] - lags[0])
        return HarmonicAnchor(tau, voicing, frames)
