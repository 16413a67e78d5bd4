"""GCC-PHAT kernels of the TDOA stage (paper section III-A, equations 17-19), vectorised over windows.

Every function takes a whole batch of analysis windows and treats each window independently with
operations whose result for one window does not depend on how many windows share the call (pocketfft
transforms row by row, elementwise arithmetic, exact reductions such as max/argmax, sequential sums).
So the stream (one window per call) and the file (all windows in one call) give bit-identical peaks.

Sign: the cross-spectrum is X_right(f) X_left*(f), so the correlation peaks at
tau = t_right - t_left (SPEC section 1); the paper's (17) writes X_1 X_2^*, the opposite order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.fft
from numpy.lib.stride_tricks import sliding_window_view

from soundservo.errors import BadInput

__all__ = ["GccPlan", "count_windows", "gcc_windows", "pick_peaks"]

Pooling = Literal["max", "sum"]


@dataclass(frozen=True, eq=False)
class GccPlan:
    """Integer sizes and weights of the kernel at the processing rate (built from a `TdoaConfig`).

    Attributes:
        rate: processing rate (Hz).
        frame: samples per frame; frames: frames per window (N of eq. 18-19); hop: samples between
            window starts.
        nfft: FFT size of one frame (>= frame + largest searched lag, so no circular wrap-around).
        padding: interpolation factor of the correlation (zero-padding of the spectrum).
        max_lag: largest searched lag, in correlation grid steps (1 / (rate * padding) s each).
        min_sep: minimum distance between two reported peaks, in grid steps.
        peaks: p, the number of peaks kept.
        pooling: "max" (eq. 19) or "sum" (eq. 18).
        phat_eps: PHAT guard, relative to the largest cross-spectrum magnitude of the window.
        phat_beta: exponent of the PHAT weight |phi|^-beta (1 = the paper's PHAT).
        bin_weight: per-bin weight (nfft // 2 + 1,): 1 everywhere, or 0 outside a frequency band.
        taper: analysis window applied to each frame before its FFT (frame,), or None (rectangular).
        onset_frames: 0 = off (the paper); L >= 1: onset weighting, each frame's cross-spectrum is
            weighted before pooling by the fraction of its power that is new, max(0, 1 - P_ref / P_n),
            with P_ref the mean power of the L frames before it (see `_onset_weights`). The windows
            then need the L frames before them: `lead` samples ahead of each window's start.
        onset_band: bins per band over which the onset weights' powers are summed (about 1 kHz).
        a: A = d / c (s); reported TDOAs are clipped into [-A, A].
        workers: threads for scipy.fft.
    """

    rate: int
    frame: int
    frames: int
    hop: int
    nfft: int
    padding: int
    max_lag: int
    min_sep: float
    peaks: int
    pooling: Pooling
    phat_eps: float
    phat_beta: float
    bin_weight: np.ndarray
    taper: np.ndarray | None
    a: float
    workers: int = 1
    onset_frames: int = 0
    onset_band: int = 1

    @property
    def lead(self) -> int:
        """Samples before a window's start that its onset weights need (0 when onset weighting is off)."""
        return self.onset_frames * self.frame

    @property
    def window(self) -> int:
        """Samples per analysis window (frames * frame)."""
        return self.frames * self.frame

    @property
    def grid_step(self) -> float:
        """Spacing of the correlation grid (s)."""
        return 1.0 / (self.rate * self.padding)


def count_windows(n: int, plan: GccPlan) -> int:
    """Number of whole windows in n samples: windows start at lead, lead + hop, ... (lead = the samples
    the onset weights need before each window; 0 when they are off)."""
    n -= plan.lead
    return 0 if n < plan.window else (n - plan.window) // plan.hop + 1


def check_finite(x: np.ndarray, what: str = "audio") -> None:
    """Raise BadInput when x holds NaN or infinity (int16 cannot; float input from a file can)."""
    if not np.isfinite(x).all():
        raise BadInput(f"{what} contains NaN or infinite samples")


def _framed(x: np.ndarray, plan: GccPlan) -> np.ndarray:
    """View of the windows of x (n, 2), each with its lead, as (2, W, lead + window): channel, window, sample."""
    w = count_windows(x.shape[0], plan)
    span = plan.lead + plan.window
    win = sliding_window_view(x[: (w - 1) * plan.hop + span].T, span, axis=-1)
    return win[:, :: plan.hop]


def _padded_frames(windows: np.ndarray, plan: GccPlan) -> np.ndarray:
    """Tapered frames zero-padded to nfft, (2, W, L + N, nfft), written once (no copy inside the FFT)."""
    n_frames = plan.onset_frames + plan.frames
    out = np.zeros((2, windows.shape[1], n_frames, plan.nfft))
    frames = windows.reshape(2, windows.shape[1], n_frames, plan.frame)
    if plan.taper is None:
        out[..., : plan.frame] = frames
    else:
        np.multiply(frames, plan.taper, out=out[..., : plan.frame])
    return out


def _onset_weights(spec: np.ndarray, plan: GccPlan) -> np.ndarray:
    """Onset weight of each frame and bin (W, N, B) from the frame spectra (2, W, L + N, B).

    P_n = |X_L|^2 + |X_R|^2 of frame n summed over a band of plan.onset_band bins (one bin's power in a
    5 ms frame is too noisy to tell an onset from a fluctuation), P_ref its mean over the L frames
    before n (the first L frames of `spec` are the window's lead), and the weight
    max(0, 1 - P_ref / P_n) in [0, 1]: the fraction of the band's power that was not there before.
    The reverberation of earlier sound is what P_ref measures, so the frames where a source starts,
    led by its direct sound, take the window. A band with P_n = 0 weighs 0.
    """
    lead, width = plan.onset_frames, plan.onset_band
    power = spec[0].real ** 2 + spec[0].imag ** 2 + spec[1].real ** 2 + spec[1].imag ** 2
    bins = power.shape[-1]
    bands = -(-bins // width)
    padded = np.zeros((*power.shape[:-1], bands * width))
    padded[..., :bins] = power
    # Row sums over contiguous rows of fixed length: the same rounding for one window or many.
    power = padded.reshape((*power.shape[:-1], bands, width)).sum(axis=-1)
    n = power.shape[1] - lead
    # An explicit running sum over the lead: the same order for one window or many.
    ref = power[:, :n].copy()
    for k in range(1, lead):
        ref += power[:, k : k + n]
    ref /= lead
    now = power[:, lead:]
    rise = np.maximum(now - ref, 0.0)
    weight = np.divide(rise, now, out=np.zeros_like(now), where=now > 0)
    return np.repeat(weight, width, axis=-1)[..., :bins]


def _pooled_cross_spectrum(spec: np.ndarray, pooling: Pooling, weight: np.ndarray | None = None) -> np.ndarray:
    """phi(f) of each window (W, B) from the frame spectra (2, W, N, B).

    "sum" (eq. 18): the mean over frames of X_R X_L^*.
    "max" (eq. 19): per window and frequency, the cross-spectrum X_R X_L^* of the ONE frame where its
    magnitude |X_R| |X_L| is largest; a max of complex numbers only means something by magnitude, and
    keeping that frame's phase is what lets a source active in a few frames dominate the window.
    weight: (W, N, B) or None; each frame's cross-spectrum is multiplied by it before pooling (onsets).
    """
    left, right = spec[0], spec[1]
    if pooling == "sum":
        # An explicit running sum: its order does not depend on how many windows share the call.
        total = right[:, 0] * left[:, 0].conj()
        if weight is not None:
            total *= weight[:, 0]
        for n in range(1, spec.shape[2]):
            term = right[:, n] * left[:, n].conj()
            total += term if weight is None else term * weight[:, n]
        return total / spec.shape[2]
    mag = np.abs(spec)  # |X_R X_L^*| = |X_R| |X_L|: the product of magnitudes ranks the frames
    rank = mag[0] * mag[1] if weight is None else mag[0] * mag[1] * weight
    best = rank.argmax(axis=1)[:, None, :]
    phi = (np.take_along_axis(right, best, 1) * np.take_along_axis(left, best, 1).conj())[:, 0]
    return phi if weight is None else phi * np.take_along_axis(weight, best, 1)[:, 0]


def _phat(phi: np.ndarray, plan: GccPlan) -> np.ndarray:
    """PHAT weighting phi / |phi|^beta, with |phi| floored at phat_eps * max|phi| of the window.

    The floor keeps bins that are numerically empty (filter stopbands, digital silence) from being
    blown up to unit weight; an all-zero window stays all zero and yields no peak.
    """
    mag = np.abs(phi)
    floor = plan.phat_eps * mag.max(axis=-1, keepdims=True) + np.finfo(np.float64).tiny
    denom = np.maximum(mag, floor)
    return phi / (denom if plan.phat_beta == 1.0 else denom**plan.phat_beta)


def _correlation(weighted: np.ndarray, plan: GccPlan) -> np.ndarray:
    """GCC R(tau) on the grid tau = k / (rate * padding), |k| <= max_lag, normalised (W, 2 max_lag + 1).

    The spectrum is zero-padded to nfft * padding (band-limited interpolation of the nfft-point
    correlation; the Nyquist bin is halved because it becomes an interior bin). The value is scaled so
    that a perfectly coherent delay under PHAT scores 1.
    """
    g = weighted * plan.bin_weight
    g[..., -1] *= 0.5
    n = plan.nfft * plan.padding
    r = scipy.fft.irfft(g, n=n, axis=-1, workers=plan.workers)
    norm = n / float(np.sum(plan.bin_weight[1:-1]) * 2 + plan.bin_weight[0] + plan.bin_weight[-1])
    k = plan.max_lag
    return np.concatenate([r[:, n - k :], r[:, : k + 1]], axis=1) * norm


def gcc_windows(x: np.ndarray, plan: GccPlan) -> tuple[np.ndarray, np.ndarray]:
    """Energy and GCC-PHAT correlation of every whole window of x.

    Args:
        x: (n, 2) float64 samples at plan.rate, full scale 1; column 0 left, column 1 right. With onset
            weighting the first plan.lead samples are the lead of the first window (zeros at the start
            of a stream), not part of it.
        plan: kernel sizes.

    Returns:
        energy: (W,) mean square over both channels of each window (full scale 1, lead excluded).
        corr: (W, 2 max_lag + 1) normalised correlation on the lag grid, lag -max_lag first.
    """
    if count_windows(x.shape[0], plan) == 0:
        return np.zeros(0), np.zeros((0, 2 * plan.max_lag + 1))
    windows = _framed(x, plan)
    # Row dot products over contiguous rows (one per channel and window): the same summation order
    # for one window or many (einsum picks its loop from the strides, so the copy is not optional).
    rows = np.ascontiguousarray(windows[..., plan.lead :]).reshape(-1, plan.window)
    sq = np.einsum("ij,ij->i", rows, rows).reshape(2, -1)
    energy = (sq[0] + sq[1]) / (2 * plan.window)
    spec = scipy.fft.rfft(_padded_frames(windows, plan), axis=-1, workers=plan.workers)
    if plan.onset_frames:
        weight = _onset_weights(spec, plan)
        phi = _pooled_cross_spectrum(spec[:, :, plan.onset_frames :], plan.pooling, weight)
    else:
        phi = _pooled_cross_spectrum(spec, plan.pooling)
    return energy, _correlation(_phat(phi, plan), plan)


def pick_peaks(corr: np.ndarray, plan: GccPlan) -> tuple[np.ndarray, np.ndarray]:
    """The p best local maxima of each correlation row, at least min_sep apart, refined by a parabola.

    A local maximum is strictly above its left neighbour and not below its right one (so a plateau
    counts once); the grid ends are never peaks (a margin beyond A is searched for that reason). Peaks
    are taken greedily, best first, each suppressing its neighbours closer than min_sep.

    Returns:
        tdoa: (W, p) TDOAs (s) best first, clipped into [-A, A]; NaN where fewer peaks exist.
        score: (W, p) refined correlation value at each peak; NaN likewise.
    """
    w, m = corr.shape
    rows = np.arange(w)
    cand = np.full_like(corr, -np.inf)
    inner = corr[:, 1:-1]
    is_max = (inner > corr[:, :-2]) & (inner >= corr[:, 2:])
    cand[:, 1:-1] = np.where(is_max, inner, -np.inf)
    lags = np.arange(m)
    picked = np.empty((w, plan.peaks), dtype=np.intp)
    found = np.empty((w, plan.peaks), dtype=bool)
    for j in range(plan.peaks):
        k = cand.argmax(axis=1)
        picked[:, j] = k
        found[:, j] = np.isfinite(cand[rows, k])
        cand[np.abs(lags[None, :] - k[:, None]) < plan.min_sep] = -np.inf
    return _refine(corr, picked, found, plan)


def _refine(corr: np.ndarray, picked: np.ndarray, found: np.ndarray, plan: GccPlan) -> tuple[np.ndarray, np.ndarray]:
    """Parabolic refinement through the three grid values around each picked local maximum."""
    k = np.clip(picked, 1, corr.shape[1] - 2)
    y0 = np.take_along_axis(corr, k - 1, 1)
    y1 = np.take_along_axis(corr, k, 1)
    y2 = np.take_along_axis(corr, k + 1, 1)
    # y1 > y0 and y1 >= y2 at a local maximum, so the curvature is strictly negative there.
    curv = np.where(found, y0 - 2.0 * y1 + y2, -1.0)
    delta = 0.5 * (y0 - y2) / curv
    score = y1 - 0.25 * (y0 - y2) * delta
    tdoa = np.clip((k - plan.max_lag + delta) * plan.grid_step, -plan.a, plan.a)
    # Best first by the refined score (the greedy order used the grid values).
    score = np.where(found, score, -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")
    tdoa = np.take_along_axis(np.where(found, tdoa, np.nan), order, 1)
    score = np.take_along_axis(score, order, 1)
    return tdoa, np.where(np.isfinite(score), score, np.nan)
