"""The voiced anchor: the TDOA of a voiced source from the bins at its pitch harmonics.

Next to a broadband source (noise bursts, a fan) a talker loses the GCC-PHAT peaks: PHAT weighs every
bin alike and the broadband source owns the bins between the harmonics. Voiced speech marks its own
bins: its power sits at k f0. Per 32 ms frame: the whitened log spectrum, the harmonicity of each
pitch candidate, each bin's onset weight, and the PHAT cross-spectrum of the frame's harmonic bins
(and of all its bins) steered to every lag of a 1/4-sample grid over A = d / c plus a margin. The most
harmonic frames' curve, minus half the all-bin curve, peaks at the voice's TDOA when the pitch glides
as a voice's does (a noise's best f0 jumps). Blocks of any size give the same frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soundservo.errors import BadInput
from soundservo.stages.init_cluster.constants import (
    ANCHOR_REACH,
    CONTRAST,
    F0,
    F_MAX,
    F_MIN,
    GLIDE,
    LAG_MARGIN,
    LAG_STEP,
    MIN_HARMONICITY,
    MIN_VOICING,
    RATE,
    SMOOTH,
    VOICE_FRAME,
    VOICE_HOP,
    VOICE_ONSET,
    VOICED,
)
from soundservo.stages.tdoa import StreamingResampler

__all__ = ["HarmonicAnchor", "HarmonicEvidence", "as_float", "lag_grid"]


def lag_grid(a: float) -> np.ndarray:
    """The harmonic curve's lags (s): a 1/4-sample grid over |tau| <= A + LAG_MARGIN samples, A = d / c (s)."""
    half = math.ceil((a * RATE + LAG_MARGIN) * LAG_STEP)
    return np.arange(-half, half + 1) / (LAG_STEP * RATE)


@dataclass(frozen=True)
class HarmonicAnchor:
    """The voiced source the harmonic evidence found.

    Attributes:
        tdoa: its TDOA (s), or NaN if there was no voice (`voicing` under the threshold) or no audio.
        voicing: share of the voiced frames whose pitch continues the frame before's (0..1; a voice's
            glides, a noise's jumps).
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
    idx = np.minimum(np.round(freq * VOICE_FRAME / RATE).astype(int), n_bins - 1)
    return np.where(valid, idx, 0), valid


def _moving_average(p: np.ndarray, width: int) -> np.ndarray:
    """Moving average along the last axis over `width` bins (odd), edges extended (numpy only)."""
    half = width // 2
    # the edges repeated by hand: np.pad's mode="edge" gives the same array at several times the cost
    head, tail = np.repeat(p[..., :1], half + 1, axis=-1), np.repeat(p[..., -1:], half, axis=-1)
    padded = np.concatenate([head, p, tail], axis=-1)
    c = np.cumsum(padded, axis=-1)
    return (c[..., width:] - c[..., :-width]) / width


# Complex entries of one steering product block: OpenBLAS runs a matrix-vector product (zgemv) on its
# thread pool from m n >= 1024 x GEMM_MULTITHREAD_THRESHOLD (4 by default) entries, and waking the pool
# costs milliseconds on a loaded machine against the block's microseconds; under it, the calling thread.
_STEER_BLOCK = 4096


def _blocks(steer: np.ndarray) -> list[np.ndarray]:
    """`steer` (lags, bins) cut into blocks of whole lags, each under _STEER_BLOCK entries and of at least
    two lags (one lag would be a dot product, not the matrix-vector product's kernel)."""
    lags, bins = steer.shape
    rows = max(2, (_STEER_BLOCK - 1) // bins)  # lags per block at most
    return np.array_split(steer, max(1, min(lags // 2, -(-lags // rows))))


class HarmonicEvidence:
    """Accumulates the harmonic evidence of two-channel audio (module docstring); streaming."""

    def __init__(self, rate: int, a: float) -> None:
        """`rate`: the audio's sample rate (Hz; resampled to 16 kHz); `a` = d / c (s) of the pair."""
        self._resampler = None if rate == RATE else StreamingResampler(rate, RATE)
        self._buffer = np.zeros((0, 2))
        self._window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(VOICE_FRAME) / VOICE_FRAME)  # periodic Hann
        freq = np.fft.rfftfreq(VOICE_FRAME, 1.0 / RATE)
        self.a = a  # s, the A the lag grid was built for
        self.lags = lag_grid(a)  # s
        self._steer = np.exp(2j * np.pi * freq[None, :] * self.lags[:, None])  # (lags, bins)
        self._steer_blocks = _blocks(self._steer)
        self._table, self._valid = _harmonic_table(freq.size)
        self._harmonics = self._valid.sum(axis=-1)  # per f0: how many harmonics are <= F_MAX
        use = self._valid & (freq[self._table] >= F_MIN)  # per f0: the harmonic entries used for the TDOA
        self._use, self._use_bins = use, np.where(use, self._table, 0)  # (bin 0 never used)
        self._recent = np.zeros((0, freq.size))  # power of the last VOICE_ONSET frames
        self._h: list[np.ndarray] = []  # per batch of frames: harmonicity (F,), best f0 (F,)
        self._f0: list[np.ndarray] = []
        self._harmonic: list[np.ndarray] = []  # onset-weighted harmonic-bin sums (F, lags), their weights (F,)
        self._harmonic_w: list[np.ndarray] = []
        self._all = np.zeros(self.lags.size)  # onset-weighted all-bin sum over every frame so far, its weight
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
        n = (self._buffer.shape[0] - VOICE_FRAME) // VOICE_HOP + 1
        if n <= 0:
            return
        starts = np.arange(n) * VOICE_HOP
        frames = self._buffer[starts[:, None] + np.arange(VOICE_FRAME)[None, :]]  # (F, VOICE_FRAME, 2)
        self._buffer = self._buffer[n * VOICE_HOP :]
        self._analyse(np.fft.rfft(frames * self._window[None, :, None], axis=1))

    def _analyse(self, spec: np.ndarray) -> None:
        """Per-frame statistics of the spectra (F, bins, 2) of consecutive frames."""
        left, right = spec[..., 0], spec[..., 1]
        power = np.abs(left) ** 2 + np.abs(right) ** 2
        logp = np.log(power + 1e-20)
        white = logp - _moving_average(logp, SMOOTH)
        hs = (white[:, self._table] * self._valid).sum(axis=-1) / self._harmonics  # (F, f0s)
        best = np.argmax(hs, axis=1)
        onset = self._onset(power)
        cross = right * np.conj(left)
        phat = cross / np.maximum(np.abs(cross), 1e-20)
        mask = np.zeros(power.shape)
        mask[np.arange(power.shape[0])[:, None], self._use_bins[best]] = self._use[best]  # the harmonic bins
        weighted = phat * onset
        self._h.append(hs.max(axis=1))
        self._f0.append(F0[best])
        self._harmonic.append(self._steered(weighted * mask))
        self._harmonic_w.append((onset * mask).sum(axis=1))
        self._all += self._steered(weighted.sum(axis=0)[None, :])[0]
        self._all_w += float(onset.sum())

    def _steered(self, x: np.ndarray) -> np.ndarray:
        """Re(x @ steer.T) (F, lags) of cross-spectra x (F, bins): each lag's sum over the bins.

        One frame (the live path's case) goes block by block through matrix-vector products on this
        thread; each lag's value is the same as the whole product's (the same kernel, lag by lag:
        tests/stages/test_harmonic.py checks it). Several frames take the one matrix product."""
        if x.shape[0] != 1:
            return np.real(x @ self._steer.T)
        return np.real(np.concatenate([block @ x[0] for block in self._steer_blocks]))[None, :]

    def _onset(self, power: np.ndarray) -> np.ndarray:
        """Share of each bin's power that is new over the VOICE_ONSET frames before it (F, bins), in [0, 1]."""
        history = np.concatenate([self._recent, power])
        start, n = self._recent.shape[0], power.shape[0]
        total, count = np.zeros(power.shape), np.zeros(n)
        for j in range(1, VOICE_ONSET + 1):  # the frames before, summed one by one (exact, whatever the range)
            first = min(max(j - start, 0), n)  # the first frame that has a frame j before it
            total[first:] += history[start + first - j : start + n - j]
            count[first:] += 1.0
        before = total / np.maximum(count, 1)[:, None]
        self._recent = history[-VOICE_ONSET:]
        return np.clip(1.0 - before / np.maximum(power, 1e-30), 0.0, 1.0)

    def curve(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The harmonic curve (module docstring) on its lag grid: (lags s, values, voicing); NaNs if empty."""
        if not self._h:
            return self.lags, np.full(self.lags.size, np.nan), float("nan")
        h, f0 = np.concatenate(self._h), np.concatenate(self._f0)
        voiced = h >= np.quantile(h, 1.0 - VOICED)
        continues = np.r_[False, np.abs(np.diff(f0)) <= GLIDE]
        wh = h[voiced]
        harmonic = (wh[:, None] * np.concatenate(self._harmonic)[voiced]).sum(axis=0)
        harmonic /= max(float((wh * np.concatenate(self._harmonic_w)[voiced]).sum()), 1e-20)
        broadband = self._all / max(self._all_w, 1e-20)
        # digital silence has a flat spectrum: every frame's best f0 the same, "continuous", harmonicity 0
        voicing = float(np.mean(continues[voiced])) if np.mean(wh) >= MIN_HARMONICITY else 0.0
        return self.lags, harmonic - CONTRAST * broadband, voicing

    def anchor(self, a: float, min_voicing: float = MIN_VOICING, exclude: float = 0.0) -> HarmonicAnchor:
        """The voiced source's TDOA within |tau| <= a + ANCHOR_REACH samples (s), |tau| > `exclude` (s; the
        tau = 0 artefact zone), or NaN when the voicing is under `min_voicing` or there is no audio.

        Raises:
            BadInput: `a` (the peaks' d / c) reaches beyond the lag grid this evidence was built for.
        """
        reach = a + ANCHOR_REACH / RATE
        if reach > self.lags[-1]:
            raise BadInput(
                f"the peaks' A = {a * 1e6:.1f} us is beyond the A = {self.a * 1e6:.1f} us (d / c of [model]) the "
                "voice was listened for: set [model] d and c as the tdoa stage had them"
            )
        lags, values, voicing = self.curve()
        frames = self.frames
        if not voicing >= min_voicing:  # also NaN
            return HarmonicAnchor(float("nan"), voicing, frames)
        allowed = (np.abs(lags) <= reach) & (np.abs(lags) > exclude)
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
