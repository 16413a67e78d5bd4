"""GCC-PHAT kernels of the TDOA stage (paper section III-A, equations 17-19), vectorised over windows.

Every function takes a whole batch of analysis windows and treats each window independently with
operations whose result for one window does not depend on how many windows share the call (pocketfft
transforms row by row, elementwise arithmetic, exact reductions such as max/argmax, sequential sums).
So the stream (one window per call) and the file (all windows in one call) give bit-identical peaks.

Sign: the cross-spectrum is X_right(f) X_left*(f), so the correlation peaks at
tau = t_right - t_left (docs/design.md, "Conventions"); the paper's (17) writes X_1 X_2^*, the opposite order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from soundservo.errors import BadInput
from soundservo.stages import _fft  # scipy.fft's pocketfft without importing scipy.fft (~0.25 s)

# Precision of the spectra, cross-spectra and correlations: single precision keeps 7 significant digits,
# far finer than anything a peak is read to (a TDOA to 1e-6 sample, a score to 1e-6), and halves both the
# transforms' time and the memory every per-bin statistic streams through (the kernel ran 1.45x faster).
SPECTRAL = np.float32

__all__ = ["GccPlan", "count_windows", "gcc_windows", "pick_peaks"]

Pooling = Literal["max", "sum"]
Weighting = Literal["phat", "msc", "cdr"]


@dataclass(frozen=True, eq=False)
class GccPlan:
    """Integer sizes and weights of the kernel at the processing rate (built from a `TdoaConfig`).

    Frames and windows live on one grid of the stream (sample 0 = its first sample at the processing
    rate): window k covers [k hop, k hop + window); analysis frame j covers [window + j step - frame,
    window + j step), so frame 0 ends with window 0. Window k pools the `frames` latest frames that end
    inside it or before it (the last one is j_k = floor(k hop / step)): with overlapping frames and
    `frames` larger than one window's worth, its statistics reach back over earlier windows (never
    forward), so the stream stays causal and its latency is that of one window.

    Attributes:
        rate: processing rate (Hz).
        frame: samples per analysis frame; step: samples between frame starts; frames: frames pooled
            per window (N of eq. 18-19; the paper: step = frame, frames * frame = window).
        window: samples per window (the output's period when hop = window); hop: samples between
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
            with P_ref the mean power of the L frames before it on the grid (see `_onset_weights`).
        onset_band: bins per band over which the onset weights' powers are summed (about 1 kHz).
        weighting: "phat" (the paper); "msc": the PHAT cross-spectrum times the magnitude-squared
            coherence of the window's frames, |S_RL|^2 / (S_LL S_RR), raised to `coherence_power`;
            "cdr": times the direct share CDR / (1 + CDR) of the coherent-to-diffuse ratio (Schwarz and
            Kellermann 2015, the DOA-independent estimator) with the diffuse coherence `diffuse`.
        coherence_power: exponent of the coherence weight.
        pool_frames: frames whose cross-spectra are pooled into phi, the latest ones (<= frames); the
            coherence statistics always use all `frames`.
        diffuse: coherence of a diffuse field at each bin, sinc(2 pi f d / c) ("cdr" only).
        context_decay: weight of a frame in the sums (sum pooling, coherence statistics) per window
            of age: 1 = all frames alike; < 1 favours the latest window (less lag behind a moving
            source). Max pooling ignores it.
        a: A = d / c (s); reported TDOAs are clipped into [-A, A].
        workers: threads for the FFTs (scipy.fft's pocketfft).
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
    step: int = 0  # 0: = frame (the paper's contiguous frames)
    window: int = 0  # 0: = frames * frame
    weighting: Weighting = "phat"
    coherence_power: float = 1.0
    pool_frames: int = 0  # 0: = frames
    diffuse: np.ndarray | None = None
    context_decay: float = 1.0

    def __post_init__(self) -> None:
        if self.step <= 0:
            object.__setattr__(self, "step", self.frame)
        if self.window <= 0:
            object.__setattr__(self, "window", self.frames * self.frame)
        if not 0 < self.pool_frames <= self.frames:
            object.__setattr__(self, "pool_frames", self.frames)

    @property
    def span(self) -> int:
        """Frames computed per window: the pooled ones and the onset weights' reference frames."""
        return self.frames + self.onset_frames

    @property
    def lead(self) -> int:
        """Samples before a window's start that its frames may need (the stream starts with that many
        zeros): the reach of its earliest frame, plus step - 1 when windows and frames are out of phase."""
        phase = 0 if self.hop % self.step == 0 else self.step - 1
        return max(0, self.frame + (self.span - 1) * self.step - self.window + phase)

    @property
    def grid_step(self) -> float:
        """Spacing of the correlation grid (s)."""
        return 1.0 / (self.rate * self.padding)

    def frame_decay(self, n: int) -> np.ndarray:
        """Weight of each of n frames (oldest first) in the sums: context_decay ** (age in windows),
        the age of a frame counted in whole windows before the latest one."""
        per_window = max(1, self.window // self.step)
        age = (n - 1 - np.arange(n)) // per_window
        return self.context_decay ** age.astype(np.float64)

    def last_frame(self, k: np.ndarray) -> np.ndarray:
        """Index j of the latest frame that window k pools (frame j ends at window + j step)."""
        return (np.asarray(k, dtype=np.int64) * self.hop) // self.step


def count_windows(n: int, plan: GccPlan) -> int:
    """Number of whole windows in n samples that start `plan.lead` samples before the first window."""
    n -= plan.lead
    return 0 if n < plan.window else (n - plan.window) // plan.hop + 1


def check_finite(x: np.ndarray, what: str = "audio") -> None:
    """Raise BadInput when x holds NaN or infinity (int16 cannot; float input from a file can)."""
    if not np.isfinite(x).all():
        raise BadInput(f"{what} contains NaN or infinite samples")


def _frame_spectra(x: np.ndarray, first: int, count: int, plan: GccPlan) -> tuple[np.ndarray, np.ndarray]:
    """Spectra of the frames windows first .. first + count - 1 need, and each window's frame rows.

    x[0] is the stream's sample first * hop - lead. Returns spec (2, J, B), each frame once, and
    rows (count, span): the row in spec of each window's frames, oldest first (the onset weights'
    reference frames, then the pooled ones).
    """
    last = plan.last_frame(first + np.arange(count))
    j0 = int(last[0]) - (plan.span - 1)
    n_frames = int(last[-1]) - j0 + 1
    offset = plan.window + j0 * plan.step - plan.frame - (first * plan.hop - plan.lead)
    frames = sliding_window_view(x.T, plan.frame, axis=-1)[:, offset :: plan.step][:, :n_frames]
    padded = np.zeros((2, n_frames, plan.nfft), dtype=SPECTRAL)
    if plan.taper is None:
        padded[..., : plan.frame] = frames
    else:
        np.multiply(frames, plan.taper, out=padded[..., : plan.frame])
    spec = _fft.rfft(padded, plan.workers)
    rows = (last - j0)[:, None] + np.arange(-(plan.span - 1), 1)
    return spec, rows


def _onset_weights(power: np.ndarray, plan: GccPlan) -> np.ndarray:
    """Onset weight (J, B) of each frame and bin from the frame powers (J, B); the first
    plan.onset_frames frames (references only, never pooled) weigh 0.

    P_n = |X_L|^2 + |X_R|^2 of frame n summed over a band of plan.onset_band bins (one bin's power in a
    5 ms frame is too noisy to tell an onset from a fluctuation), P_ref its mean over the L frames
    before n on the grid, and the weight max(0, 1 - P_ref / P_n) in [0, 1]: the fraction of the band's
    power that was not there before. The reverberation of earlier sound is what P_ref measures, so the
    frames where a source starts, led by its direct sound, take the window. A band with P_n = 0 weighs 0.
    A frame's weight depends on that frame and the L before it only, so it is computed once per frame
    however many windows pool it.
    """
    lead, width = plan.onset_frames, plan.onset_band
    frames, bins = power.shape
    bands = -(-bins // width)
    padded = np.zeros((frames, bands * width), dtype=power.dtype)
    padded[:, :bins] = power
    # Row sums over contiguous rows of fixed length: the same rounding for one window or many.
    band_power = padded.reshape(frames, bands, width).sum(axis=-1)  # (J, bands)
    n = frames - lead
    # An explicit running sum over the lead: the same order for one frame or many.
    ref = band_power[:n].copy()
    for k in range(1, lead):
        ref += band_power[k : k + n]
    ref /= lead
    now = band_power[lead:]
    rise = np.maximum(now - ref, 0.0)
    weight = np.zeros_like(band_power)
    np.divide(rise, now, out=weight[lead:], where=now > 0)
    return np.repeat(weight, width, axis=-1)[..., :bins]


def _cross(right: np.ndarray, left: np.ndarray) -> np.ndarray:
    """right * conj(left), from real products and sums: numpy's complex multiply may fuse them
    (FMA) in its vector loop but not in the loop's tail, which would make a window's numbers depend on
    where its frames sit in the array, i.e. on how many windows share the call."""
    out = np.empty(np.broadcast_shapes(right.shape, left.shape), dtype=np.result_type(right, left))
    tmp = np.empty(out.shape, dtype=out.real.dtype)
    np.multiply(right.real, left.real, out=out.real)
    out.real += np.multiply(right.imag, left.imag, out=tmp)
    np.multiply(right.imag, left.real, out=out.imag)
    out.imag -= np.multiply(right.real, left.imag, out=tmp)
    return out


def _scaled(z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Complex z times real w, part by part (see `_cross`)."""
    out = np.empty(np.broadcast_shapes(z.shape, w.shape), dtype=z.dtype)
    out.real = z.real * w
    out.imag = z.imag * w
    return out


def _frame_sum(
    per_frame: np.ndarray, rows: np.ndarray, weight: np.ndarray | None = None, decay: np.ndarray | None = None
) -> np.ndarray:
    """Sum over each window's frames (W, B) of a per-frame quantity (J, B), frame by frame in order
    (so the rounding does not depend on how many windows share the call); weight (W, n, B) or None;
    decay (n,) a weight per frame position (older windows of the context), or None."""
    scale = _scaled if np.iscomplexobj(per_frame) else np.multiply
    decay = None if decay is None else decay.astype(np.finfo(per_frame.dtype).dtype)  # keep the precision
    total = None
    for n in range(rows.shape[1]):
        term = per_frame[rows[:, n]]
        if weight is not None:
            term = scale(term, weight[:, n])
        if decay is not None and decay[n] != 1.0:
            term = term * decay[n]
        total = term.copy() if total is None else total.__iadd__(term)
    return total


def _window_sums(per_frame: np.ndarray, rows: np.ndarray, plan: GccPlan) -> np.ndarray:
    """Sum over each window's frames (W, B) of a per-frame quantity (J, B), rows (W, n) consecutive.

    When the window hop is b frame steps and n a multiple of b, consecutive windows share all but b
    frames: the sums of blocks of b frames are formed once and each window adds its n / b blocks, in a
    fixed order (oldest first), so the rounding is the same for one window or many. Otherwise frame
    by frame (`_frame_sum`).
    """
    b = plan.hop // plan.step if plan.hop % plan.step == 0 else 0
    n = rows.shape[1]
    if b == 0 or n % b or n == b:
        return _frame_sum(per_frame, rows, decay=plan.frame_decay(n))
    blocks = n // b
    w = rows.shape[0]
    ends = rows[0, -1] - (blocks - 1) * b + b * np.arange(w + blocks - 1)  # last frame of each block
    part = per_frame[ends - b + 1]
    for t in range(1, b):
        part += per_frame[ends - b + 1 + t]
    # (blocks,): the weight of each block, oldest first, in the sums' precision
    decay = plan.frame_decay(n)[::b].astype(np.finfo(per_frame.dtype).dtype)
    total = part[:w].copy() if decay[0] == 1.0 else part[:w] * decay[0]
    for i in range(1, blocks):
        total += part[i : i + w] if decay[i] == 1.0 else part[i : i + w] * decay[i]
    return total


def _pooled_cross_spectrum(
    spec: np.ndarray,
    rows: np.ndarray,
    pooling: Pooling,
    weight: np.ndarray | None = None,
    cross: np.ndarray | None = None,
    plan: GccPlan | None = None,
) -> np.ndarray:
    """phi(f) of each window (W, B) from the frame spectra (2, J, B) and its frames' rows (W, n).

    "sum" (eq. 18): the mean over frames of X_R X_L^*.
    "max" (eq. 19): per window and frequency, the cross-spectrum X_R X_L^* of the ONE frame where its
    magnitude |X_R| |X_L| is largest; a max of complex numbers only means something by magnitude, and
    keeping that frame's phase is what lets a source active in a few frames dominate the window.
    weight: (W, n, B) or None; each frame's cross-spectrum is multiplied by it before pooling (onsets).
    cross: the frames' X_R X_L^* (J, B) when already computed; plan: for block sums (unweighted only).
    """
    left, right = spec[0], spec[1]
    if pooling == "sum":
        cross = _cross(right, left) if cross is None else cross
        if weight is None and plan is not None:
            return _window_sums(cross, rows, plan) / rows.shape[1]
        return _frame_sum(cross, rows, weight) / rows.shape[1]
    mag = np.abs(spec)  # |X_R X_L^*| = |X_R| |X_L|: the product of magnitudes ranks the frames
    rank = (mag[0] * mag[1])[rows]
    if weight is not None:
        rank *= weight
    choice = rank.argmax(axis=1)[:, None, :]  # (W, 1, B): which of the window's frames
    best = np.take_along_axis(rows[:, :, None], choice, 1)[:, 0]  # (W, B): its row in spec
    bins = np.arange(spec.shape[-1])
    phi = _cross(right[best, bins], left[best, bins])
    return phi if weight is None else _scaled(phi, np.take_along_axis(weight, choice, 1)[:, 0])


def _frame_stats(spec: np.ndarray) -> np.ndarray:
    """(J, 4, B) per frame: Re and Im of X_R X_L^*, |X_L|^2, |X_R|^2, from real products of the real
    and imaginary parts (fast, and the same rounding wherever a frame sits; see `_cross`)."""
    lr, li, rr, ri = spec[0].real, spec[0].imag, spec[1].real, spec[1].imag  # strided views: copying is slower
    out = np.empty((4, *lr.shape), dtype=lr.dtype)  # each statistic contiguous: strided outputs are many times slower
    tmp = np.empty_like(lr)
    np.multiply(rr, lr, out=out[0])
    out[0] += np.multiply(ri, li, out=tmp)
    np.multiply(ri, lr, out=out[1])
    out[1] -= np.multiply(rr, li, out=tmp)
    np.multiply(lr, lr, out=out[2])
    out[2] += np.multiply(li, li, out=tmp)
    np.multiply(rr, rr, out=out[3])
    out[3] += np.multiply(ri, ri, out=tmp)
    return np.moveaxis(out, 0, 1)


def _coherent_weighting(sums: np.ndarray, plan: GccPlan, phi: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """PHAT times the coherence weight, and that weight (both (W, B)), from the context sums (W, 4, B)
    of `_frame_stats`; phi: the pooled cross-spectrum, or None when it is the sums' own S_RL (sum
    pooling over the whole context), then worked out part by part.

    The weight, per window and bin in [0, 1], says how much of the pair's power is one plane wave,
    from the complex coherence Gamma = S_RL / sqrt(S_LL S_RR) over the context's frames:
    "msc": |Gamma|^2, the magnitude-squared coherence (1 for one source without reverberation or
    noise, near 0 for uncorrelated noise, sinc^2(2 pi f d / c) for a diffuse field);
    "cdr": CDR / (1 + CDR), CDR the coherent-to-diffuse ratio of Schwarz and Kellermann's estimator
    that needs no direction (IEEE/ACM TASLP 2015, arXiv:1502.03784) with the diffuse coherence
    Gamma_n = sinc(2 pi f d / c): the share of the power that is direct sound.
    """
    s_re, s_im, s_ll, s_rr = sums[:, 0], sums[:, 1], sums[:, 2], sums[:, 3]
    norm = s_ll * s_rr
    tiny = np.finfo(np.float64).tiny
    mag2 = s_re * s_re + s_im * s_im
    if plan.weighting == "msc":
        coherence = np.minimum(np.divide(mag2, norm, out=np.zeros_like(norm), where=norm > tiny), 1.0)
    else:
        inv = np.divide(1.0, np.sqrt(norm), out=np.zeros_like(norm), where=norm > tiny)
        gamma = np.empty(s_re.shape, dtype=np.result_type(s_re, 1j))
        gamma.real, gamma.imag = s_re * inv, s_im * inv
        coherence = _direct_share(gamma, plan.diffuse)
    if plan.coherence_power != 1.0:
        coherence = coherence**plan.coherence_power
    if phi is not None:
        return _scaled(_phat(phi, plan), coherence), coherence
    # PHAT of S_RL / N, part by part: |S_RL / N| floored at phat_eps of the window's largest.
    mag = np.sqrt(mag2) / plan.frames
    floor = plan.phat_eps * mag.max(axis=-1, keepdims=True) + tiny
    denom = np.maximum(mag, floor) if plan.phat_beta == 1.0 else np.maximum(mag, floor) ** plan.phat_beta
    scale = coherence / (denom * plan.frames)
    weighted = np.empty(s_re.shape, dtype=np.result_type(s_re, 1j))
    weighted.real, weighted.imag = s_re * scale, s_im * scale
    return weighted, coherence


def _direct_share(gamma: np.ndarray, diffuse: np.ndarray | None) -> np.ndarray:
    """CDR / (1 + CDR) from the complex coherence (W, B) and the diffuse coherence (B,), in [0, 1].

    CDR = (Gn Re G - |G|^2 - sqrt(Gn^2 Re(G)^2 - Gn^2 |G|^2 + Gn^2 - 2 Gn Re G + |G|^2)) / (|G|^2 - 1),
    floored at 0 (Schwarz and Kellermann's DOA-independent estimator; |G| is kept just below 1).
    """
    gn = np.zeros(gamma.shape[-1]) if diffuse is None else diffuse
    mag2 = np.minimum(gamma.real**2 + gamma.imag**2, 1.0 - 1e-6)
    re = gamma.real
    root = np.sqrt(np.maximum(gn**2 * re**2 - gn**2 * mag2 + gn**2 - 2.0 * gn * re + mag2, 0.0))
    cdr = np.maximum((gn * re - mag2 - root) / (mag2 - 1.0), 0.0)
    return cdr / (1.0 + cdr)


def _phat(phi: np.ndarray, plan: GccPlan) -> np.ndarray:
    """PHAT weighting phi / |phi|^beta, with |phi| floored at phat_eps * max|phi| of the window.

    The floor keeps bins that are numerically empty (filter stopbands, digital silence) from being
    blown up to unit weight; an all-zero window stays all zero and yields no peak.
    """
    mag = np.abs(phi)
    floor = plan.phat_eps * mag.max(axis=-1, keepdims=True) + np.finfo(mag.dtype).tiny
    denom = np.maximum(mag, floor)
    return phi / (denom if plan.phat_beta == 1.0 else denom**plan.phat_beta)


def _correlation(weighted: np.ndarray, plan: GccPlan, coherence: np.ndarray | None = None) -> np.ndarray:
    """GCC R(tau) on the grid tau = k / (rate * padding), |k| <= max_lag, normalised (W, 2 max_lag + 1).

    The spectrum is zero-padded to nfft * padding (band-limited interpolation of the nfft-point
    correlation; the Nyquist bin is halved because it becomes an interior bin). The value is scaled so
    that a perfectly coherent delay under PHAT scores 1. With coherence weights (W, B) the scale is
    their weighted sum instead of the number of bins: the score is then the coherence-weighted mean of
    cos(phase error) over the bins, 1 for a pure delay whatever the coherence, and a window whose bins
    are all incoherent still scores by how well its phases agree.
    """
    g = weighted * plan.bin_weight.astype(weighted.real.dtype)
    g[..., -1] *= 0.5
    n = plan.nfft * plan.padding
    r = _fft.irfft(g, n, plan.workers)
    mass = plan.bin_weight * 2.0
    mass[0], mass[-1] = plan.bin_weight[0], plan.bin_weight[-1]
    if coherence is None:
        norm: float | np.ndarray = n / float(np.sum(mass))
    else:
        # Row dot products over contiguous rows: the same rounding for one window or many.
        total = np.einsum("ij,j->i", np.ascontiguousarray(coherence), mass)
        ok = total > n * np.finfo(np.float64).tiny
        norm = np.divide(n, total, out=np.zeros_like(total), where=ok)[:, None]  # all-incoherent: no peak
    k = plan.max_lag
    return np.concatenate([r[:, n - k :], r[:, : k + 1]], axis=1) * norm


def gcc_windows(x: np.ndarray, plan: GccPlan, first: int = 0, own_frames: int = 0) -> tuple[np.ndarray, ...]:
    """Energy and GCC-PHAT correlation of every whole window of x.

    Args:
        x: (n, 2) float64 samples at plan.rate, full scale 1; column 0 left, column 1 right. x[0] is
            plan.lead samples before the start of window `first` (zeros before the stream's start):
            the frames of a window may reach back before it.
        plan: kernel sizes.
        first: index of x's first window on the stream's grid (it fixes where the frames fall when
            the window hop is not a multiple of the frame step).

    Returns:
        energy: (W,) mean square over both channels of each window (full scale 1, lead excluded).
        corr: (W, 2 max_lag + 1) normalised correlation on the lag grid, lag -max_lag first.
        power (only when own_frames > 0): (W, own_frames, nfft // 2 + 1) float32, |X_L|^2 + |X_R|^2 of
            each window's latest own_frames frames, oldest first (the presence's modulation reads them:
            computed once here, not transformed again).
    """
    count = count_windows(x.shape[0], plan)
    if count == 0:
        return np.zeros(0), np.zeros((0, 2 * plan.max_lag + 1))
    # Row dot products over contiguous rows (one per channel and window): the same summation order
    # for one window or many (einsum picks its loop from the strides, so the copy is not optional).
    own = sliding_window_view(x[plan.lead :].T, plan.window, axis=-1)[:, :: plan.hop][:, :count]
    rows = np.ascontiguousarray(own).reshape(-1, plan.window)
    sq = np.einsum("ij,ij->i", rows, rows).reshape(2, -1)
    energy = (sq[0] + sq[1]) / (2 * plan.window)
    spec, frame_rows = _frame_spectra(x, first, count, plan)
    pooled = frame_rows[:, -plan.pool_frames :]
    stats = None if plan.weighting == "phat" else _frame_stats(spec)
    if stats is None:
        phi = _pooled(spec, frame_rows, pooled, plan, None)
        corr = _correlation(_phat(phi, plan), plan)
    else:
        sums = _window_sums(stats, frame_rows[:, plan.onset_frames :], plan)  # (W, 4, B) over the context
        own_sum = plan.pooling == "sum" and plan.pool_frames == plan.frames and not plan.onset_frames
        phi = None if own_sum else _pooled(spec, frame_rows, pooled, plan, stats)
        weighted, coherence = _coherent_weighting(sums, plan, phi)
        corr = _correlation(weighted, plan, coherence)
    if own_frames <= 0:
        return energy, corr
    return energy, corr, _own_power(spec, stats, frame_rows[:, -own_frames:])


def _own_power(spec: np.ndarray, stats: np.ndarray | None, rows: np.ndarray) -> np.ndarray:
    """|X_L|^2 + |X_R|^2 (W, F, B) of the frames at rows (W, F), from the statistics when computed."""
    if stats is None:
        lr, li = spec.real, spec.imag
        power = np.multiply(lr, lr)
        power += np.multiply(li, li)  # the same products as _frame_stats': the same bits
        return power[0][rows] + power[1][rows]
    return stats[rows, 2] + stats[rows, 3]


def _pooled(
    spec: np.ndarray, frame_rows: np.ndarray, pooled: np.ndarray, plan: GccPlan, stats: np.ndarray | None
) -> np.ndarray:
    """phi of each window over its pooled frames, with onset weights when they are on; stats: the
    frames' `_frame_stats` when computed (coherence weighting), or None."""
    if plan.pooling == "sum" and plan.onset_frames and stats is not None:
        # Re and Im of each frame's X_R X_L^* times its weight, once per frame, then the windows'
        # (decayed) block sums of those real parts: no complex arithmetic per window.
        onset = _onset_weights(stats[:, 2] + stats[:, 3], plan)
        sums = _window_sums(stats[:, :2] * onset[:, None], pooled, plan) / pooled.shape[1]
        phi = np.empty((sums.shape[0], sums.shape[2]), dtype=np.result_type(sums, 1j))
        phi.real, phi.imag = sums[:, 0], sums[:, 1]
        return phi
    cross = None
    if plan.pooling == "sum":
        if stats is not None:
            cross = np.empty((stats.shape[0], stats.shape[2]), dtype=np.result_type(stats, 1j))
            cross.real, cross.imag = stats[:, 0], stats[:, 1]
        else:
            cross = _cross(spec[1], spec[0])
    if plan.onset_frames:
        power = spec[0].real ** 2 + spec[0].imag ** 2 + spec[1].real ** 2 + spec[1].imag ** 2
        onset = _onset_weights(power, plan)
        if plan.pooling == "sum":
            # Weight each frame once, then the windows' (decayed) block sums, as without onsets.
            return _window_sums(_scaled(cross, onset), pooled, plan) / pooled.shape[1]
        return _pooled_cross_spectrum(spec, pooled, plan.pooling, onset[pooled], cross)
    return _pooled_cross_spectrum(spec, pooled, plan.pooling, None, cross, plan)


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
