"""The TDOA stage: GCC-PHAT peaks of each analysis window (paper section III-A, equations 17-19).

`/audio` (records.Audio, int16, channel 0 left, 1 right) -> resampled to the processing rate by a
streaming polyphase filter -> windows of N x frame_length (the paper's 53 ms) -> per analysis frame
(the paper: the window's N frames; by default 340-sample frames at 50 % overlap reaching back over the
`context` windows before, past samples only) the cross-spectrum X_right X_left^* (optionally weighted
by how much the frame's power rose over the frames before it, `onset_frames`), pooled ("max", eq. 19,
or "sum", eq. 18) -> PHAT, times the per-bin coherence of those frames (`weighting`) ->
correlation on a zero-padded grid over |tau| <= A plus a margin -> the p best local maxima,
parabola-refined -> `/tdoa/peaks` (records.TdoaPeaks, log_time = stamp = end of the window on the
sample clock).

tau = t_right - t_left (s): a source on the left reaches the left microphone first, so tau > 0
(docs/design.md, "Conventions"). A window whose energy fails the gate yields a TdoaPeaks with empty arrays, so the
tracker predicts instead of jumping to noise. Every window carries its confidence (P best peak right) and
presence (P a source is heard), from stages.confidence, 0 for a window without peaks.

Minimal use:
    peaks = tdoa_of_signal(x, 48000, TdoaConfig())       # x: (n, 2) float, full scale 1
    out = list(run_stage(TdoaStage(TdoaConfig()), audio_messages))
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from soundservo.config import config_dict
from soundservo.errors import BadInput
from soundservo.log import topics
from soundservo.log.records import Audio, Message, TdoaPeaks
from soundservo.model import DEFAULT_MODEL
from soundservo.settings import Settings, derived, setting
from soundservo.stages._gcc import GccPlan, check_finite, count_windows, gcc_windows, pick_peaks
from soundservo.stages._windows import firwin  # numpy, bit-identical to scipy.signal's (~0.8 s to import)
from soundservo.stages.capture import MIN_RATE
from soundservo.stages.confidence import MODULATION_MEMORY, Modulation, NoiseFloor, window_confidence, window_presence

__all__ = [
    "AUDIO_TOPIC",
    "MIN_RATE",
    "PEAKS_TOPIC",
    "Pooling",
    "StreamingResampler",
    "Taper",
    "TdoaConfig",
    "TdoaStage",
    "Weighting",
    "check_capture_rate",
    "tdoa_of_signal",
    "window_modulation_db",
    "window_snr_db",
]

AUDIO_TOPIC, PEAKS_TOPIC = topics.AUDIO, topics.PEAKS
# Windows per kernel call on the file path: keeps the frame spectra in cache (~1 MB), measured fastest.
_CHUNK_WINDOWS = 128
# Output samples per resampler gather: bounds the (chunk, taps) index arrays to a few MB.
_RESAMPLE_CHUNK = 8192
# Rows per GEMM of the decimating resampler (see StreamingResampler._emit_decimate): every call has
# this shape, so BLAS computes each output the same way whatever the block. Small blocks (64 rows:
# 1408 outputs at 48 -> 16 kHz) keep a live call, which computes its whole block, cheap, at no cost
# to a long file's resampling (docs/benchmarks.md, "Tuned constants").
_GEMM_ROWS = 64
# Width of the bands the onset weights are measured in (Hz): 8 bins of the paper's 128-point frames.
_ONSET_BAND_HZ = 1000.0


class Pooling(enum.StrEnum):
    """How the frames' cross-spectra of a window are pooled."""

    MAX = "max"  # eq. 19 (the paper's choice)
    SUM = "sum"  # eq. 18


class Weighting(enum.StrEnum):
    """The per-bin weight on the PHAT cross-spectrum."""

    PHAT = "phat"  # the paper: none
    MSC = "msc"  # magnitude-squared coherence over the context
    CDR = "cdr"  # direct share of the coherent-to-diffuse ratio (Schwarz and Kellermann 2015)


class Taper(enum.StrEnum):
    """The analysis window of each frame."""

    HANN = "hann"
    RECT = "rect"  # the paper's plain frames


# Smallest distance between two reported peaks (s): one sample at the paper's 16 kHz.
MIN_SEPARATION = 1 / 16000
# PHAT guard: cross-spectrum magnitudes below this share of the window's largest are floored there
# instead of being amplified to unit weight (bins with no signal would otherwise count fully).
PHAT_EPS = 1e-8
# The running noise floor of the relative gate, the confidence and the presence: the smallest window
# energy of the last 3 s (a speaker's pauses are shorter, so the floor is the room's).
GATE_FLOOR_WINDOW = 3.0


@dataclass(frozen=True)
class TdoaConfig(Settings):
    """Settings of the TDOA stage (the `[tdoa]` table); docs/design.md, "The front end", explains them.

    The paper's front end (Fig. 4; the `paper` preset) is: rect frames of 85 samples at 16 kHz, max
    pooling (eq. 19) of 10 of them, PHAT. The defaults keep its 53 ms window and output rate, but pool
    21 ms frames at 50 % overlap over the current window and the two before it (160 ms, past samples
    only) and weight each bin by its magnitude-squared coherence; docs/benchmarks.md has the measurements.
    """

    rate: int = setting(16000, paper=16000, unit="Hz", ge=MIN_RATE, help="Processing rate the audio is resampled to.")
    frames: int = setting(10, paper=10, ge=1, help="N, frames per window; the window is N x frame_length.")
    frame_length: float = setting(
        256 / 48000, paper=256 / 48000, unit="s", gt=0, help="One frame of the window (256 samples at 48 kHz)."
    )
    hop: float | None = setting(None, paper=None, unit="s", gt=0, help="Time between window starts; off = one window.")
    taper: Taper = setting(Taper.HANN, paper=Taper.RECT, help="Analysis window of each frame.")
    pooling: Pooling = setting(
        Pooling.SUM, paper=Pooling.MAX, help="Pooling of the frames' cross-spectra: max (eq. 19) or sum (eq. 18)."
    )
    peaks: int = setting(5, paper=5, ge=1, help="p, the peaks kept per window (p > k sources).")
    padding: int = setting(4, paper=4, ge=1, help="Zero-padding (interpolation) factor before the parabolic fit.")
    lag_margin: float = setting(
        1 / 16000, paper=1 / 16000, unit="s", ge=0, help="Search beyond |tau| = A, so an axial source is a maximum."
    )
    nfft: int | None = setting(
        None,
        paper=None,
        unit="samples",
        ge=8,
        help="FFT size of a frame; off = the next power of 2 without wrap-around.",
    )
    phat_beta: float = setting(1.0, paper=1.0, ge=0, le=1, help="PHAT-beta: weight |phi|^-beta (1 = PHAT).")
    band: tuple[float, float] | None = setting(
        None, paper=None, unit="Hz", ge=0, help="(low, high): only these frequencies take part; off = all."
    )
    onset_frames: int = setting(
        4, paper=0, ge=0, help="L: weigh each frame by its power's rise over the L frames before (0 = off)."
    )
    analysis_frame: float | None = setting(
        340 / 16000, paper=None, unit="s", gt=0, help="Frames whose cross-spectra are pooled; off = frame_length."
    )
    frame_overlap: float = setting(0.5, paper=0.0, ge=0, lt=1, help="Share of an analysis frame shared with the next.")
    context: int = setting(
        3, paper=1, unit="windows", ge=1, help="Windows a window's statistics span, itself and those before it."
    )
    context_decay: float = setting(
        0.7, paper=1.0, gt=0, le=1, help="Weight of a frame per window of age in the context's sums."
    )
    pool_context: bool = setting(
        True, paper=True, help="Pool every frame of the context (false: only the current window's)."
    )
    weighting: Weighting = setting(Weighting.MSC, paper=Weighting.PHAT, help="Per-bin weight on the PHAT spectrum.")
    coherence_power: float = setting(1.0, paper=1.0, gt=0, help="Exponent of the coherence weight.")
    gate_dbfs: float | None = setting(
        -60.0,
        paper=-60.0,
        unit="dBFS",
        help="Energy gate: a quieter window (both channels' mean square) gives no peaks.",
    )
    gate_floor_db: float | None = setting(
        None, paper=None, unit="dB", help="Relative gate: a window less than this above the noise floor gives no peaks."
    )
    gate_score: float | None = setting(
        None, paper=None, ge=0, help="Score gate: a window whose best peak scores below this gives no peaks."
    )
    gate_confidence: float | None = setting(
        None, paper=None, ge=0, lt=1, unit="probability", help="Confidence gate (stages.confidence); off = none."
    )
    d: float = derived(DEFAULT_MODEL.d, source="model", unit="m", help="Microphone spacing, from [model].")
    c: float = derived(DEFAULT_MODEL.c, source="model", unit="m/s", help="Speed of sound, from [model].")
    workers: int = setting(1, paper=1, ge=1, help="Threads for scipy.fft (1 leaves a core to the rest of the chain).")

    def validate(self) -> None:
        checks = [
            (round(self.frame_length * self.rate) >= 8, "frame_length must be >= 8 samples at the processing rate"),
            (self.band is None or self.band[0] < self.band[1], "band must be (low, high) with low < high"),
            (
                self.analysis_frame is None or round(self.analysis_frame * self.rate) >= 8,
                "analysis_frame must be >= 8 samples at the processing rate",
            ),
            (self.d > 0 and self.c > 0, "d and c must be > 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise BadInput(message)

    @property
    def window_length(self) -> float:
        """Length (s) of a window, frames x frame_length: the period of the peaks (hop None)."""
        return self.frames * self.frame_length

    @property
    def a(self) -> float:
        """A = d / c (s), the largest physical |tau|."""
        return self.d / self.c

    def plan(self) -> GccPlan:
        """Integer sizes of the kernel at the processing rate."""
        window = self.frames * round(self.frame_length * self.rate)
        frame = round((self.analysis_frame or self.frame_length) * self.rate)
        step = max(1, round(frame * (1.0 - self.frame_overlap)))
        # Frames that end inside the current window and the context - 1 before it (the paper: 10).
        pooled = max(1, self.context * window // step)
        current = max(1, window // step)
        lag_samples = (self.a + self.lag_margin) * self.rate
        nfft = self.nfft or 1 << math.ceil(math.log2(frame + math.ceil(lag_samples)))
        if nfft < frame + lag_samples:
            raise BadInput(f"tdoa: nfft {nfft} < frame {frame} + largest lag {lag_samples:.1f} samples")
        return GccPlan(
            rate=self.rate,
            frame=frame,
            frames=pooled,
            step=step,
            window=window,
            pool_frames=pooled if self.pool_context else min(current, pooled),
            weighting=self.weighting,  # type: ignore[arg-type]
            coherence_power=self.coherence_power,
            context_decay=self.context_decay,
            diffuse=np.sinc(2.0 * np.arange(nfft // 2 + 1) * self.rate / nfft * self.d / self.c),
            hop=window if self.hop is None else max(1, round(self.hop * self.rate)),
            nfft=nfft,
            padding=self.padding,
            max_lag=math.ceil(lag_samples * self.padding),
            min_sep=MIN_SEPARATION * self.rate * self.padding,
            peaks=self.peaks,
            pooling="sum" if self.pooling == "sum" else "max",
            phat_eps=PHAT_EPS,
            phat_beta=self.phat_beta,
            bin_weight=_band_weight(nfft, self.rate, self.band),
            taper=None if self.taper == "rect" else _hann(frame),
            a=self.a,
            workers=self.workers,
            onset_frames=self.onset_frames,
            onset_band=max(1, round(_ONSET_BAND_HZ * nfft / self.rate)),
        )


def _hann(n: int) -> np.ndarray:
    """The periodic Hann window of n samples, computed as scipy.signal.get_window("hann", n) does
    (a general cosine window over n + 1 points, the last dropped), so that it is the same bits."""
    if n <= 1:
        return np.ones(n)
    fac = np.linspace(-np.pi, np.pi, n + 1)
    return (0.5 * np.cos(0.0 * fac) + 0.5 * np.cos(fac))[:-1]


def _band_weight(nfft: int, rate: int, band: tuple[float, float] | None) -> np.ndarray:
    """Per-bin weight: 1 inside the band (or everywhere), 0 outside."""
    freq = np.arange(nfft // 2 + 1) * rate / nfft
    if band is None:
        return np.ones_like(freq)
    weight = ((freq >= band[0]) & (freq <= band[1])).astype(np.float64)
    if not weight.any():
        raise BadInput(f"tdoa: band {band} Hz holds no FFT bin at {rate} Hz")
    return weight


class StreamingResampler:
    """Polyphase resampler rate_in -> rate_out whose state carries across blocks.

    Over a whole stream (every block through `process`, then `flush`) the output equals
    scipy.signal.resample_poly(x, up, down) with its default Kaiser (beta 5) filter: same filter, same
    zero-phase alignment (output sample j is at time j / rate_out), same length ceil(n up / down),
    to single precision: it works in float32 (7 significant digits where int16 audio has under 5; three
    times faster than float64). Each output sample is a fixed-order sum over the filter taps, so the
    numbers do not depend on how the input was cut into blocks: integer decimation (48, 32, 96 kHz ->
    16 kHz) as BLAS GEMMs of one fixed shape over blocks at fixed places (`_emit_decimate`), other
    ratios (44.1 kHz) as row-wise dot products of the gathered inputs.
    """

    def __init__(self, rate_in: int, rate_out: int, channels: int = 2) -> None:
        if rate_in < MIN_RATE:
            raise BadInput(f"sample rate {rate_in} Hz is below the minimum of {MIN_RATE} Hz")
        g = math.gcd(rate_in, rate_out)
        self.up, self.down = rate_out // g, rate_in // g
        self._channels = channels
        self._n_in = 0
        self._n_out = 0
        if self.up == self.down:
            return
        max_rate = max(self.up, self.down)
        half_len = 10 * max_rate
        h = firwin(2 * half_len + 1, 1.0 / max_rate, window=("kaiser", 5.0)) * self.up
        pre_pad = self.down - half_len % self.down
        self._offset = (half_len + pre_pad) // self.down  # output j sits at input time j * down / up
        taps = math.ceil((len(h) + pre_pad) / self.up)
        ext = np.zeros(taps * self.up)
        ext[pre_pad : pre_pad + len(h)] = h
        self._taps = ext.reshape(taps, self.up).T.astype(np.float32)  # [phase, k] = h'[phase + k up]
        if self.up == 1:
            self._init_bands(self._taps[0, ::-1])
        # History, one contiguous row per channel (the taps then slide over contiguous memory);
        # column 0 is input index _buf_start.
        self._buf = np.zeros((channels, taps - 1), dtype=np.float32)
        self._buf_start = -(taps - 1)
        self._valid = taps - 1  # columns of _buf holding input (the rest: zeros, integer decimation)

    def _init_bands(self, taps: np.ndarray) -> None:
        """The two banded tap matrices of integer decimation (up == 1), `taps` oldest input first.

        The input is cut into rows of `row` = down * ceil(taps / down) samples, row i starting at input
        _first + i row, where _first is the oldest input of output 0; row i's `row / down` outputs
        reach into row i + 1 at most, so outputs = rows @ band0 + next rows @ band1."""
        n_taps = taps.size
        self._row = self.down * math.ceil(n_taps / self.down)
        self._row_out = self._row // self.down
        self._first = self._offset * self.down - (n_taps - 1)
        bands = np.zeros((2, self._row, self._row_out), dtype=np.float32)
        for t in range(self._row_out):
            p = self.down * t + np.arange(n_taps)  # where output t's taps fall in rows i and i + 1
            bands[p // self._row, p % self._row, t] = taps
        self._bands = bands

    def process(self, x: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Feed (n, channels) samples times `scale` (e.g. int16 and 1 / 32768: full scale 1; a power of
        two, so exact in float32); return the output samples now complete (float32; float64 when the
        rates are equal)."""
        x = np.asarray(x)
        self._n_in += x.shape[0]
        if self.up == self.down:
            self._n_out += x.shape[0]
            return x * scale if scale != 1.0 else x.astype(np.float64, copy=False)
        ready = max(0, -(-self._n_in * self.up // self.down) - self._offset)
        if self.up == 1:
            self._append(x, scale, ready)
            return self._emit_decimate(ready)
        x = np.asarray(x, dtype=np.float64) * scale if scale != 1.0 else np.asarray(x, dtype=np.float64)
        self._buf = np.concatenate([self._buf, x.T], axis=1, dtype=np.float32)
        return self._emit(ready)

    def _append(self, x: np.ndarray, scale: float, ready: int) -> None:
        """Integer decimation: the buffer becomes its valid inputs, then x * scale (float32), then
        zeros up to the end of the block of the last output `ready` (what _emit_decimate reads)."""
        valid, n = self._valid, x.shape[0]
        per_block, rows = _GEMM_ROWS * self._row_out, _GEMM_ROWS * self._row
        need = self._first + -(-ready // per_block) * rows + self._row - self._buf_start if ready > self._n_out else 0
        buf = np.empty((self._channels, max(valid + n, need)), dtype=np.float32)
        buf[:, :valid] = self._buf[:, :valid]
        if x.dtype.kind in "iu" and x.dtype.itemsize <= 2 and math.frexp(scale)[0] == 0.5:
            # int16 and a power of two: exact in float32, so float32 arithmetic (1.7x faster) is exact
            np.multiply(x.T, np.float32(scale), out=buf[:, valid : valid + n])
        else:  # float64 product, rounded once to float32: the same numbers as float32(x * scale)
            np.multiply(x.T, scale, out=buf[:, valid : valid + n], casting="same_kind")
        buf[:, valid + n :] = 0.0
        self._buf, self._valid = buf, valid + n

    def flush(self) -> np.ndarray:
        """End of input (call once): the remaining output samples, the input being zero beyond its end."""
        if self.up == self.down:
            return np.zeros((0, self._channels))
        total = -(-self._n_in * self.up // self.down)
        if self.up == 1:
            return self._emit_decimate(total)
        last_input = ((total - 1 + self._offset) * self.down) // self.up if total > self._n_out else -1
        need = last_input + 1 - (self._buf_start + self._buf.shape[1])
        if need > 0:
            self._buf = np.concatenate([self._buf, np.zeros((self._channels, need), np.float32)], axis=1)
        return self._emit(total)

    def _emit(self, end: int) -> np.ndarray:
        """Compute outputs [_n_out, end) from the buffer (up > 1), then drop history no longer needed."""
        j = np.arange(self._n_out, max(end, self._n_out))
        m = (j + self._offset) * self.down
        pos, phase = m // self.up - self._buf_start, m % self.up
        taps = self._taps.shape[1]
        y = np.empty((j.size, self._channels), dtype=np.float32)
        for a in range(0, j.size, _RESAMPLE_CHUNK):
            rows = slice(a, a + _RESAMPLE_CHUNK)
            idx = pos[rows, None] - np.arange(taps)  # input index of tap k for each output
            h = self._taps[phase[rows]]
            for c in range(self._channels):
                # Row-wise dot products over contiguous rows: the same rounding whatever the block.
                y[rows, c] = np.einsum("nk,nk->n", self._buf[c, idx], h)
        self._n_out = max(end, self._n_out)
        keep_from = ((self._n_out + self._offset) * self.down) // self.up - (taps - 1)
        drop = max(0, keep_from - self._buf_start)
        self._buf = self._buf[:, drop:]
        self._buf_start += drop
        return y

    def _emit_decimate(self, end: int) -> np.ndarray:
        """Integer decimation: outputs [_n_out, end) as GEMMs over blocks of _GEMM_ROWS rows.

        Blocks sit at fixed places on the input (block b: rows b * _GEMM_ROWS on), and every GEMM has
        the same shape (_GEMM_ROWS, row) @ (row, row_out): BLAS's kernels and summation order depend
        on the shape, so an output gets the same bits whichever call computes it. A block whose inputs
        have not all arrived is computed with zeros there (those inputs meet zero taps in the outputs
        emitted now) and computed again by a later call; the history kept starts at the block of
        _n_out.
        """
        per_block, rows = _GEMM_ROWS * self._row_out, _GEMM_ROWS * self._row
        first, last = self._n_out // per_block, -(-end // per_block)
        if end <= self._n_out:
            return np.zeros((0, self._channels), dtype=np.float32)
        start = self._first + first * rows - self._buf_start
        span = (last - first) * rows + self._row  # the rows of the blocks, and one row after them
        seg = self._buf[:, start : start + span]
        if seg.shape[1] < span:  # inputs not yet arrived (or past the end, at flush): zeros
            seg = np.concatenate([seg, np.zeros((self._channels, span - seg.shape[1]), np.float32)], axis=1)
        # Block b's rows, and the rows one row later, of every channel: (channels, blocks, _GEMM_ROWS, row)
        # views of contiguous memory (each (_GEMM_ROWS, row) matrix is one BLAS operand).
        shape = (self._channels, last - first, _GEMM_ROWS, self._row)
        now = seg[:, : span - self._row].reshape(shape)
        later = seg[:, self._row : span].reshape(shape)
        y = np.matmul(now, self._bands[0])
        y += np.matmul(later, self._bands[1])
        y = y.reshape(self._channels, -1)[:, self._n_out - first * per_block : end - first * per_block].T
        y = np.ascontiguousarray(y)
        self._n_out = end
        drop = self._first + (end // per_block) * rows - self._buf_start
        self._buf = self._buf[:, drop:]
        self._buf_start += drop
        self._valid = max(0, self._valid - drop)
        return y


class _EnergyGate:
    """The energy gate: True where a window passes (see TdoaConfig.gate_dbfs / gate_floor_db)."""

    def __init__(self, cfg: TdoaConfig, plan: GccPlan) -> None:
        self._absolute = -np.inf if cfg.gate_dbfs is None else 10.0 ** (cfg.gate_dbfs / 10.0)
        self._relative = None if cfg.gate_floor_db is None else 10.0 ** (cfg.gate_floor_db / 10.0)
        self._floor = NoiseFloor(round(GATE_FLOOR_WINDOW * plan.rate / plan.hop))
        self.snr_db = np.zeros(0)  # of the last windows passed to `open`: dB over the running floor

    def open(self, energy: np.ndarray) -> np.ndarray:
        passed = energy >= self._absolute
        floor = self._floor.floors(energy)
        if self._relative is not None:
            passed &= energy >= floor * self._relative
        self.snr_db = NoiseFloor.snr_db(energy, floor)
        return passed


def window_snr_db(energy: np.ndarray, config: TdoaConfig | None = None) -> np.ndarray:
    """dB over the running noise floor of each window of a stream, from its energies (W,) in order,
    as the stage's gates see them (the floor: the smallest energy of the last GATE_FLOOR_WINDOW s)."""
    cfg = config or TdoaConfig()
    gate = _EnergyGate(cfg, cfg.plan())
    gate.open(np.asarray(energy, dtype=np.float64))
    return gate.snr_db


def _modulation(plan: GccPlan) -> Modulation:
    """The presence's modulation over the windows of MODULATION_MEMORY s (at least one)."""
    return Modulation(plan.rate, plan.window, max(1, round(MODULATION_MEMORY * plan.rate / plan.hop)))


def _shares_frames(plan: GccPlan, modulation: Modulation) -> int:
    """How many of the front end's latest frames of a window are the modulation's frames (its count),
    or 0 when they are not (another frame, step, transform size or taper, or frames out of phase with
    the windows): then the modulation transforms the window's samples itself."""
    same = (plan.frame, plan.step, plan.nfft) == (modulation.frame, modulation.step, modulation.nfft)
    aligned = (plan.window - plan.frame) % plan.step == 0 and plan.hop % plan.step == 0
    ok = same and aligned and plan.span >= modulation.frames and plan.taper is not None
    return modulation.frames if ok and np.array_equal(plan.taper, modulation.taper) else 0


def _own_samples(seg: np.ndarray, plan: GccPlan, count: int) -> np.ndarray:
    """Each window's own samples (count, 2, window) of a segment that starts plan.lead samples before the first."""
    return sliding_window_view(seg[plan.lead :], plan.window, axis=0)[:: plan.hop][:count]


def window_modulation_db(x: np.ndarray, config: TdoaConfig | None = None) -> np.ndarray:
    """The spectro-temporal modulation (dB, stages.confidence.Modulation) of every whole window of a
    two-channel signal x (n, 2) at the processing rate, as the stage's presence sees it."""
    plan = (config or TdoaConfig()).plan()
    x = np.asarray(x, dtype=np.float64)
    count = count_windows(x.shape[0] + plan.lead, plan)
    if count == 0:
        return np.zeros(0)
    return _modulation(plan).of_windows(_own_samples(np.r_[np.zeros((plan.lead, 2)), x], plan, count))


def check_capture_rate(rate: int, processing_rate: int) -> None:
    """The audio's rate must reach the processing rate: upsampling adds no detail, and a TDOA is
    only as fine as the samples it came from (at 8 kHz one sample is 125 us, 14 % of A = d / c)."""
    if rate < processing_rate:
        raise BadInput(
            f"sample rate {rate} Hz is below the lowest accepted, {processing_rate} Hz: the TDOA stage "
            f"works at [tdoa] rate = {processing_rate} Hz and upsampling adds no detail "
            f"(one sample at {rate} Hz is {1e6 / rate:.0f} us)"
        )


class _WindowStream:
    """Processing-rate samples in, TdoaPeaks of each whole window out (shared by stream and file)."""

    def __init__(self, cfg: TdoaConfig, rate_in: int, stamp: int) -> None:
        self.plan = cfg.plan()
        self.rate_in = rate_in
        check_capture_rate(rate_in, cfg.rate)
        self.resampler = StreamingResampler(rate_in, cfg.rate)
        self._gate = _EnergyGate(cfg, self.plan)
        self._modulation = _modulation(self.plan)
        self._own_frames = _shares_frames(self.plan, self._modulation)
        self._gate_score = cfg.gate_score
        self._gate_confidence = cfg.gate_confidence
        self._stamp0 = stamp
        lead = self.plan.lead  # samples the first window's frames reach back (silence before the stream)
        self._buf = np.zeros((lead, 2))
        self._buf_start = -lead  # processing-rate index of _buf[0]
        self._next = 0  # index of the next window (it starts at _next * hop)

    def push(self, y: np.ndarray) -> list[TdoaPeaks]:
        """Append resampled samples (n, 2); return the peaks of every window now complete."""
        plan = self.plan
        # float64 whatever the resampler gives (float32) or the caller (16 kHz input passes through)
        y = y.astype(np.float64, copy=False)
        self._buf = np.concatenate([self._buf, y]) if self._buf.size else y
        out: list[TdoaPeaks] = []
        while True:
            skip = self._next * plan.hop - plan.lead - self._buf_start  # > 0 only when hop > window
            n_win = min(count_windows(self._buf.shape[0] - skip, plan), _CHUNK_WINDOWS)
            if n_win == 0:
                break
            seg = self._buf[skip : skip + (n_win - 1) * plan.hop + plan.lead + plan.window]
            out += self._peaks(seg, self._next)
            self._next += n_win
        drop = min(max(0, self._next * plan.hop - plan.lead - self._buf_start), self._buf.shape[0])
        self._buf = self._buf[drop:]
        self._buf_start += drop
        return out

    def _peaks(self, seg: np.ndarray, first: int) -> list[TdoaPeaks]:
        plan = self.plan
        energy, corr, *power = gcc_windows(seg, plan, first, self._own_frames)
        tdoa, score = pick_peaks(corr, plan)
        passed = self._gate.open(energy)
        confidence = window_confidence(score, self._gate.snr_db)
        if self._gate_score is not None:
            passed &= np.nan_to_num(score[:, 0], nan=-np.inf) >= self._gate_score
        if self._gate_confidence is not None:
            passed &= confidence >= self._gate_confidence
        # what a window's own peaks say: 0 for a gated window, as the tracker would compute it from them
        if power:  # the front end's own frames, already transformed
            modulation = self._modulation.of_levels(self._modulation.band_levels(power[0]))
        else:
            modulation = self._modulation.of_windows(_own_samples(seg, plan, energy.size))
        presence = np.where(passed, window_presence(score, self._gate.snr_db, modulation), 0.0)
        confidence = np.where(passed, confidence, 0.0)
        ends = plan.window + plan.hop * (first + np.arange(energy.size, dtype=np.int64))
        stamps = self._stamp0 + (ends * 2_000_000_000 + plan.rate) // (2 * plan.rate)
        # Peaks are best first with NaN padding at the end, so each window keeps a prefix.
        counts = np.where(passed, np.isfinite(tdoa).sum(axis=1), 0).tolist()
        # The rows as TdoaPeaks holds them (1-D float64 read-only views), so each record is made without
        # its checks: the same record as TdoaPeaks(stamp, tdoa[i, :n], ...) gives (tested).
        tdoa, score = _read_only(tdoa), _read_only(score)
        make = TdoaPeaks._checked_by_caller
        rows = zip(stamps.tolist(), counts, energy.tolist(), confidence.tolist(), presence.tolist(), strict=True)
        return [make(stamp, tdoa[i, :n], score[i, :n], plan.a, e, p, q) for i, (stamp, n, e, p, q) in enumerate(rows)]


def _read_only(x: np.ndarray) -> np.ndarray:
    """A read-only float64 view of x (a copy if x is not float64)."""
    view = np.asarray(x, dtype=np.float64).view()
    view.flags.writeable = False
    return view


def tdoa_of_signal(x: np.ndarray, rate: int, config: TdoaConfig | None = None, *, stamp: int = 0) -> list[TdoaPeaks]:
    """TdoaPeaks of every whole window of a two-channel signal (the vectorised file path).

    Args:
        x: (n, 2) float samples, full scale 1; column 0 left microphone, column 1 right.
        rate: sample rate of x (Hz, >= 8000); resampled to config.rate.
        config: parameters (default: the paper's).
        stamp: time of the first sample (ns); window stamps are stamp + end of window.

    Returns:
        One TdoaPeaks per window, identical to what TdoaStage yields for the same samples.

    Raises:
        BadInput: x is not (n, 2), holds NaN/inf, or the rate is below 8 kHz.
    """
    cfg = config or TdoaConfig()
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != 2:
        raise BadInput(f"tdoa: expected samples of shape (n, 2) (left, right), got {x.shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise BadInput(f"tdoa: expected float samples (full scale 1), got {x.dtype}")
    check_finite(x)
    stream = _WindowStream(cfg, int(rate), stamp)
    # In blocks of about one kernel call's windows, resampled block by block: every array then stays
    # small enough for the caches (the resampler's output is the same however its input is cut).
    resampler = stream.resampler
    block = max(1, _CHUNK_WINDOWS * stream.plan.hop * resampler.down // resampler.up)
    out = []
    for i in range(0, x.shape[0], block):
        out += stream.push(resampler.process(x[i : i + block].astype(np.float64, copy=False)))
    return out + stream.push(resampler.flush())


class TdoaStage:
    """Stage `/audio` -> `/tdoa/peaks`: GCC-PHAT peaks of each window (see the module docstring).

    Output messages have log_time = TdoaPeaks.stamp = time of the window's last sample plus one sample
    period at the processing rate, counted on the sample clock from the first Audio's stamp.

    Args:
        config: the parameters.
        batch: input samples to gather before resampling (0: every message at once, as a live
            stream needs). The peaks are the same for any batch (the resampler carries its state);
            only when they come out differs. Offline, about one second is several times faster,
            because the resampler's cost per call dominates 256-sample messages.
    """

    name = "tdoa"
    topics = frozenset({AUDIO_TOPIC})
    writes = frozenset({PEAKS_TOPIC})

    def __init__(self, config: TdoaConfig | None = None, *, batch: int = 0) -> None:
        self.config = config or TdoaConfig()
        self.config.plan()  # validate the derived sizes now, not at the first message
        self._stream: _WindowStream | None = None
        self.batch = batch
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self.clock_gaps = 0  # /audio whose stamp is off the sample clock by more than its length
        self._next_stamp: int | None = None

    def process(self, msg: Message) -> list[Message]:
        """Consume one `/audio` message; return the `/tdoa/peaks` of the windows it completes."""
        audio = msg.record
        if not isinstance(audio, Audio):
            raise BadInput(f"tdoa: {msg.topic} carries {type(audio).__name__}, expected Audio")
        if audio.channels != 2:
            raise BadInput(f"tdoa: audio has {audio.channels} channels, expected 2 (left, right)")
        if self._stream is None:
            self._stream = _WindowStream(self.config, audio.rate, audio.stamp)
        elif audio.rate != self._stream.rate_in:
            raise BadInput(f"tdoa: sample rate changed from {self._stream.rate_in} to {audio.rate} Hz")
        self._check_clock(audio)
        self._pending.append(audio.samples)
        self._pending_n += len(audio.samples)
        return self._drain() if self._pending_n >= self.batch else []

    def _check_clock(self, audio: Audio) -> None:
        """Count messages whose stamp disagrees with the samples counted (a live capture that lost
        samples to an overflow): the windows stay on the sample clock, which then lags wall time."""
        if self._next_stamp is not None and abs(audio.stamp - self._next_stamp) > audio.end - audio.stamp:
            self.clock_gaps += 1
        self._next_stamp = audio.end

    def _drain(self) -> list[Message]:
        if not self._pending or self._stream is None:
            return []
        samples = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        self._pending, self._pending_n = [], 0
        y = self._stream.resampler.process(samples, 1.0 / 32768.0)
        return self._messages(self._stream.push(y))

    def finish(self) -> list[Message]:
        """Flush the resampler and emit the last whole windows (a partial last window is dropped)."""
        if self._stream is None:
            return []
        out = self._drain()
        return out + self._messages(self._stream.push(self._stream.resampler.flush()))

    def parameters(self) -> dict[str, Any]:
        return config_dict(self.config)

    @staticmethod
    def _messages(peaks: list[TdoaPeaks]) -> list[Message]:
        return [Message(PEAKS_TOPIC, p.stamp, p) for p in peaks]
