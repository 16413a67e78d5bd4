"""Room acoustics for the simulator: a shoebox room rendered block by block for moving geometry.

Pyroomacoustics has no moving sources, so the room response is rebuilt every block (one control step,
about 53 ms) from two parts (a "hybrid" model):

- Early part (lags below t_mix, default 50 ms): the image-source model of the shoebox for the current
  geometry, every block. Image positions are the exact shoebox images (the same set pyroomacoustics
  computes, checked in the tests), kept when they arrive before t_mix, each with amplitude
  beta^order / (4 pi r), a fractional delay (windowed sinc from a table of sub-sample phases) and air
  absorption (images grouped by path length, each group filtered by exp(-m(f) r / 2)).
- Late part: a statistical tail, Gaussian noise with the expected energy of a diffuse field,
  E[h^2] = c / (4 pi V fs) * exp(-13.8 t / RT60) per sample (with air absorption, per octave band), and
  the diffuse-field coherence sinc(2 f d / c) between the two microphones. It is the same for every
  emitter (a diffuse field does not depend on the source position), cached, and redrawn (a new
  realisation) when a microphone or an emitter has moved more than `refresh_distance`.

Absorption: one energy absorption coefficient alpha for all walls, from `pyroomacoustics.inverse_sabine`
(the wall reflection coefficient is sqrt(1 - alpha)). The target RT60 is the walls'; air absorption, when
on, shortens it a little at high frequencies, as in a real room.

Joining blocks: the early part is convolved by overlap-save with each block's own response, over the
block plus a short crossfade (default 128 samples at 48 kHz) into the next block; the next block fades
from that extension to its own output (equal-gain raised cosine). With a still geometry both are the
same signal, so the block path equals one full convolution (tested). The tail is a uniformly
partitioned convolution (partitions of about 40 ms); a redrawn tail replaces the old one with an
equal-power fade over one partition, so that does not click either.

Levels and noise: every emitter's signal has unit power (see `signals`) scaled by its gain. SNR is
defined against the power that the target sources (the scenario's [[source]] entries, not the [[noise]]
ones) produce at the microphones, averaged over the two, at the geometry of the first rendered block,
signals at their mean power (pauses included), early part plus tail: sensor noise (white, independent
per channel) has that power / 10^(SNR/10). The rendered audio is scaled so that this reference power is
-30 dBFS (RMS 0.0316): convert to int16 with clipping at +-1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import pyroomacoustics as pra
from numpy.typing import ArrayLike
from scipy.fft import irfft, next_fast_len, rfft

from soundservo.errors import BadInput
from soundservo.sim.geometry import SPEED_OF_SOUND, mic_positions, robot_to_room
from soundservo.sim.signals import LoopedSignal

__all__ = [
    "Emitter",
    "RenderOptions",
    "Renderer",
    "RoomModel",
    "air_absorption_coeffs",
    "image_sources",
]

# Energy attenuation of air (1/m) per octave band at 20 C, 50 % RH: pyroomacoustics' table up to 8 kHz,
# 16 kHz from ISO 9613-1 (about 0.29 dB/m), since we render up to 24 kHz.
_AIR_BANDS_HZ = np.array([125.0, 250.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0])
_AIR_COEFFS = np.array([*pra.parameters.Physics().get_air_absorption()["coeffs"], 0.067])
_REFERENCE_RMS = 10 ** (-30 / 20)  # the SNR reference power lands at -30 dBFS
_DECAY_60DB = 6.0 * np.log(10.0)  # energy decay exponent of 60 dB: exp(-13.8)


def air_absorption_coeffs(freqs: ArrayLike) -> np.ndarray:
    """Energy attenuation of air m(f) (1/m) at `freqs` (Hz), interpolated on log f, flat outside."""
    f = np.clip(np.asarray(freqs, dtype=np.float64), _AIR_BANDS_HZ[0], _AIR_BANDS_HZ[-1])
    return np.interp(np.log(f), np.log(_AIR_BANDS_HZ), _AIR_COEFFS)


@dataclass(frozen=True)
class RoomModel:
    """A shoebox room.

    Attributes:
        size: (L_x, L_y, L_z) in m; the room spans [0, L_x] x [0, L_y] x [0, L_z].
        rt60: target reverberation time of the walls (s).
        snr_db: sensor-noise SNR (dB), against the target sources' power at the microphones.
        air_absorption: whether air attenuates high frequencies along each path and in the tail.
        c: speed of sound (m/s).
    """

    size: tuple[float, float, float]
    rt60: float
    snr_db: float
    air_absorption: bool = True
    c: float = SPEED_OF_SOUND

    def __post_init__(self) -> None:
        if len(self.size) != 3 or min(self.size) <= 0:
            raise BadInput(f"room size must be 3 positive lengths (m), got {self.size}")
        if self.rt60 <= 0:
            raise BadInput(f"room rt60 must be > 0 s, got {self.rt60}")
        _ = self.absorption  # validate the RT60 against the room now, not at the first render

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    @cached_property
    def absorption(self) -> tuple[float, int]:
        """(energy absorption of the walls, pyroomacoustics' suggested image order) by inverse Sabine."""
        try:
            alpha, order = pra.inverse_sabine(self.rt60, list(self.size), c=self.c)
        except ValueError as err:
            raise BadInput(f"room {self.size} m cannot have rt60 {self.rt60} s: {err}") from err
        return float(alpha), int(order)

    @property
    def reflection(self) -> float:
        """Pressure reflection coefficient of the walls, beta = sqrt(1 - alpha)."""
        return float(np.sqrt(1.0 - self.absorption[0]))


@dataclass(frozen=True)
class Emitter:
    """Something that makes sound in the room.

    Attributes:
        signal: what it plays (unit power, at the capture rate).
        gain_db: emitted power (dB re the signal's unit power).
        height: z of the emitter (m above the floor).
        position: fixed (x, y) in m, in the room, or in the robot frame when `attached`; for the
            renderer's `sources` it is ignored (their positions are given to every `render` call).
        attached: the position is in the robot frame (a fan on the robot moves with it).
        target: counts as a target source for the SNR reference (a scenario [[source]]).
    """

    signal: LoopedSignal
    gain_db: float = 0.0
    height: float = 1.2
    position: tuple[float, float] | None = None
    attached: bool = False
    target: bool = True

    @property
    def gain(self) -> float:
        return float(10 ** (self.gain_db / 20))


@dataclass(frozen=True)
class RenderOptions:
    """Speed/accuracy trade-offs of the renderer (defaults measured in bench/sim_acoustics_speed.py).

    Attributes:
        t_mix: lag (s) where image sources end and the statistical tail takes over.
        fade: length (s) of the crossover from images to tail, ending at t_mix.
        crossfade: length (s) of the join between consecutive blocks.
        kernel_taps: taps of the fractional-delay kernel (windowed sinc).
        phases: sub-sample phases tabulated for the kernel (delay error <= 1 / (2 phases) samples).
        air_group: path-length step (m) of the groups that share one air-absorption filter.
        tail_length: the tail ends at tail_length * RT60 (s), about -72 dB for 1.2.
        refresh_distance: redraw the tail when a microphone or emitter has moved this far (m).
        steady_state: the signals were playing before t = 0 (room in steady state); else silent before.
        sensor_noise: add the sensor noise (off for exact tests).
    """

    t_mix: float = 0.05
    fade: float = 0.005
    crossfade: float = 128 / 48000
    kernel_taps: int = 64
    phases: int = 512
    air_group: float = 4.0
    tail_length: float = 1.2
    refresh_distance: float = 0.3
    steady_state: bool = True
    sensor_noise: bool = True


_MARGIN = 32  # zero samples around the early response, room for the air filters' short ringing


def _kernel_table(taps: int, phases: int) -> np.ndarray:
    """Hann-windowed sinc kernels, row p delays by p / phases of a sample: tap j is at j - taps/2 + 1."""
    frac = np.arange(phases + 1)[:, None] / phases
    t = np.arange(taps)[None, :] - (taps // 2 - 1) - frac
    w = 0.5 + 0.5 * np.cos(np.pi * t / (taps / 2))
    return np.sinc(t) * w


def _image_indices(size: np.ndarray, reach: float) -> np.ndarray:
    """All image index triples (m_x, m_y, m_z) that can lie within `reach` (m) of a point in the room."""
    n = np.ceil(reach / size).astype(int) + 1
    axes = [np.arange(-k, k + 1) for k in n]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _image_positions(indices: np.ndarray, size: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Shoebox images: along each axis, index m puts the image at m L + s (m even) or m L + L - s (odd),
    after |m| reflections (m = -1 is the mirror in the wall at 0, m = 1 in the wall at L)."""
    return indices * size + np.where(indices % 2 == 1, size - source, source)


def image_sources(size: ArrayLike, source: ArrayLike, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Image sources of `source` (m, 3D) in a shoebox of `size` (m) that can lie within `reach` (m) of
    any point of the room: (positions (n, 3) m, reflection orders (n,)). Order 0 is the source itself."""
    sz = np.asarray(size, dtype=np.float64)
    idx = _image_indices(sz, reach)
    return _image_positions(idx, sz, np.asarray(source, dtype=np.float64)), np.abs(idx).sum(axis=1)


class _Tail:
    """Statistical late reverberation for two microphones, partitioned for block convolution."""

    def __init__(self, room: RoomModel, rate: int, opts: RenderOptions, d: float, block: int) -> None:
        self.start = int((opts.t_mix - opts.fade) * rate)  # lag (samples) of tail sample 0
        n_fade = int(opts.fade * rate)
        length = max(block, int(opts.tail_length * room.rt60 * rate) - self.start)
        self.n_part = -(-length // block)
        n = self.n_part * block
        t = (self.start + np.arange(n)) / rate
        f = np.fft.rfftfreq(n, 1.0 / rate)
        self.coherence = np.sinc(2.0 * f * d / room.c)
        level = np.sqrt(room.c / (4 * np.pi * room.volume * rate))
        ramp = np.ones(n)
        ramp[:n_fade] = np.sin(0.5 * np.pi * (np.arange(n_fade) + 0.5) / n_fade)
        if room.air_absorption:
            masks = self._octave_masks(f)
            rates = _DECAY_60DB / room.rt60 + air_absorption_coeffs(_AIR_BANDS_HZ) * room.c
        else:
            masks, rates = np.ones((1, f.size)), np.array([_DECAY_60DB / room.rt60])
        self.masks = masks
        self.envelopes = level * ramp * np.exp(-0.5 * rates[:, None] * t[None, :])
        self.block, self.n = block, n

    @staticmethod
    def _octave_masks(f: np.ndarray) -> np.ndarray:
        """Power-complementary octave masks (sum of squares = 1): cos^2 crossovers on log2 f."""
        x = np.log2(np.maximum(f, 1.0) / _AIR_BANDS_HZ[0])
        b = np.arange(_AIR_BANDS_HZ.size)[:, None]
        u = np.clip(x[None, :] - b, -1.0, 1.0)
        m = np.cos(0.5 * np.pi * u)
        m[0, x < 0] = 1.0
        m[-1, x > _AIR_BANDS_HZ.size - 1] = 1.0
        return m

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """A new realisation, as partition spectra (n_part, 2, block + 1) for FFT size 2 * block."""
        w = rfft(rng.standard_normal((2, self.n)), axis=-1)
        w[1] = self.coherence * w[0] + np.sqrt(1.0 - self.coherence**2) * w[1]
        bands = irfft(w[:, None, :] * self.masks[None], self.n, axis=-1)  # (2, bands, n)
        h = np.einsum("mbn,bn->mn", bands, self.envelopes)
        parts = h.reshape(2, self.n_part, self.block).transpose(1, 0, 2)
        return rfft(parts, 2 * self.block, axis=-1)

    @staticmethod
    def impulse(spectra: np.ndarray, block: int) -> np.ndarray:
        """The tail (2, n) back from its partition spectra."""
        parts = irfft(spectra, 2 * block, axis=-1)[..., :block]
        return parts.transpose(1, 0, 2).reshape(2, -1)


@dataclass
class _TailState:
    """Running state of the partitioned tail convolution.

    `ring` holds the spectra of the last n_part input partitions, `filter` the current realisation
    (partition spectra), `previous` the one it replaced, faded out over the next output partition.
    """

    ring: np.ndarray
    filter: np.ndarray
    version: int = 0
    previous: np.ndarray | None = None
    next_part: int = 0
    out: dict[int, np.ndarray] = field(default_factory=dict)


class Renderer:
    """Renders the two microphone signals of a moving robot in a shoebox room, block by block.

    Channel 0 is the left microphone at (D_x, +d/2) in the robot frame, channel 1 the right one at
    (D_x, -d/2), both at `mic_height`. Call `render` with consecutive blocks, each with the robot pose
    and the target sources' positions for that block (held over the block).

    Example:
        r = Renderer(room, [Emitter(speech)], [], d_x=0.1, d=0.31, mic_height=0.5, rate=48000, seed=1)
        for k in range(n_steps):
            audio = r.render(k * 2560, 2560, pose, [source_xy])   # (2560, 2) float
    """

    def __init__(
        self,
        room: RoomModel,
        sources: Sequence[Emitter],
        noises: Sequence[Emitter] = (),
        *,
        d_x: float,
        d: float,
        mic_height: float,
        rate: int = 48000,
        seed: int = 0,
        options: RenderOptions | None = None,
    ) -> None:
        self.room, self.rate, self.d_x, self.d, self.mic_height = room, rate, d_x, d, mic_height
        self.opts = opts = options or RenderOptions()
        self.emitters: tuple[Emitter, ...] = (*sources, *noises)
        self.n_sources = len(sources)
        if any(e.signal.rate != rate for e in self.emitters):
            raise BadInput(f"every signal must be at the capture rate {rate} Hz")
        if any(e.position is None for e in noises):
            raise BadInput("a noise emitter needs a fixed position")
        self._size = np.asarray(room.size, dtype=np.float64)
        self._reach = room.c * opts.t_mix
        self._images = _image_indices(self._size, self._reach)
        self._order = np.abs(self._images).sum(axis=1)
        self._kernels = _kernel_table(opts.kernel_taps, opts.phases)
        self._pre = opts.kernel_taps // 2 + _MARGIN
        self._len = self._pre + int(np.ceil(opts.t_mix * rate)) + opts.kernel_taps // 2 + _MARGIN
        self._n_groups = int(np.ceil(self._reach / opts.air_group)) if room.air_absorption else 1
        self._xfade = max(1, round(opts.crossfade * rate))
        self._block = 1 << int(np.round(np.log2(0.04 * rate)))  # tail partition, about 40 ms
        self._tail = _Tail(room, rate, opts, d, self._block)
        self._seed = seed
        self._noise_rng = np.random.default_rng([seed, 0])
        self._air_cache: dict[int, np.ndarray] = {}
        self._next: int | None = None
        self._ext: np.ndarray | None = None
        self._state: _TailState | None = None
        self._anchor: np.ndarray | None = None
        self._sigma = 0.0
        self._scale = 1.0

    # ---------------------------------------------------------------- geometry of one block

    def _positions(self, robot_pose: ArrayLike, source_positions: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(mics (2, 3), emitters (E, 3)) in room coordinates (m)."""
        pose = np.asarray(robot_pose, dtype=np.float64)
        mics = np.column_stack([mic_positions(pose, self.d_x, self.d), np.full(2, self.mic_height)])
        src = np.asarray(source_positions, dtype=np.float64).reshape(-1, 2)
        if src.shape[0] != self.n_sources:
            raise ValueError(f"expected {self.n_sources} source positions, got {src.shape[0]}")
        pts = []
        for i, e in enumerate(self.emitters):
            xy = src[i] if i < self.n_sources else np.asarray(e.position, dtype=np.float64)
            if e.attached:
                xy = robot_to_room(pose, xy)
            pts.append([xy[0], xy[1], e.height])
        return mics, np.asarray(pts).reshape(-1, 3)

    def _early(self, mics: np.ndarray, emitters: np.ndarray) -> np.ndarray:
        """Early responses, shape (E, 2, groups, len): lag k - pre samples, grouped by path length."""
        n_e = emitters.shape[0]
        taps, ph = self.opts.kernel_taps, self.opts.phases
        out = np.zeros((n_e, 2, self._n_groups, self._len))
        beta = self.room.reflection
        t_mix, fade = self.opts.t_mix * self.rate, self.opts.fade * self.rate
        for i, s in enumerate(emitters):
            img = _image_positions(self._images, self._size, s)
            for m in range(2):
                r = np.sqrt(np.sum((img - mics[m]) ** 2, axis=1))
                keep = r < self._reach
                r, order = r[keep], self._order[keep]
                t = r / self.room.c * self.rate
                # images fade out over [t_mix - fade, t_mix]; the tail fades in over the same lags
                u = np.clip((t - (t_mix - fade)) / fade, 0.0, 1.0)
                amp = beta**order / (4 * np.pi * r) * np.cos(0.5 * np.pi * u)
                k0 = np.floor(t).astype(int)
                p = np.rint((t - k0) * ph).astype(int)
                g = np.minimum((r / self.opts.air_group).astype(int), self._n_groups - 1)
                idx = (g * self._len + k0 + self._pre - (taps // 2 - 1))[:, None] + np.arange(taps)
                vals = amp[:, None] * self._kernels[p]
                flat = np.bincount(idx.ravel(), vals.ravel(), minlength=self._n_groups * self._len)
                out[i, m] = flat.reshape(self._n_groups, self._len)
        return out

    def _air(self, nfft: int) -> np.ndarray:
        """Spectra (groups, nfft // 2 + 1) of the groups' air filters: zero-phase FIRs of 2 MARGIN + 1
        taps (fixed, so that every FFT size gives the same linear convolution), exp(-m(f) r / 2) at the
        group's middle path length r."""
        if nfft not in self._air_cache:
            if not self.room.air_absorption:
                self._air_cache[nfft] = np.ones((1, nfft // 2 + 1))
            else:
                grid = 8 * _MARGIN
                r = (np.arange(self._n_groups) + 0.5) * self.opts.air_group
                f = np.fft.rfftfreq(grid, 1.0 / self.rate)
                h = irfft(np.exp(-0.5 * r[:, None] * air_absorption_coeffs(f)[None, :]), grid, axis=-1)
                w = np.hanning(2 * _MARGIN + 3)[1:-1]  # zero only outside the 2 MARGIN + 1 taps
                taps = np.zeros((self._n_groups, nfft))
                taps[:, : _MARGIN + 1] = h[:, : _MARGIN + 1] * w[_MARGIN:]
                taps[:, -_MARGIN:] = h[:, -_MARGIN:] * w[:_MARGIN]
                self._air_cache[nfft] = rfft(taps, axis=-1).real  # symmetric taps: a real spectrum
        return self._air_cache[nfft]

    # ---------------------------------------------------------------- signals

    def _emitted(self, start: int, n: int) -> np.ndarray:
        """Emitted signals (E, n) from sample `start`, gains applied (zero before t = 0 unless steady)."""
        x = np.stack([e.gain * e.signal.samples(start, n) for e in self.emitters])
        if not self.opts.steady_state and start < 0:
            x[:, : min(n, -start)] = 0.0
        return x

    # ---------------------------------------------------------------- the late tail

    def _draw_tail(self, version: int) -> np.ndarray:
        """Realisation `version` of the tail: its own seed, so a run is the same whatever the blocks."""
        return self._tail.draw(np.random.default_rng([self._seed, 1, version]))

    def _tail_state(self, start: int) -> _TailState:
        tail, b = self._tail, self._block
        st = _TailState(ring=np.zeros((tail.n_part, b + 1), dtype=complex), filter=self._draw_tail(0))
        # prime the ring with the input partitions before the first output partition
        st.next_part = start // b - tail.n_part
        for _ in range(tail.n_part):
            self._tail_step(st, compute=False)
        return st

    def _tail_step(self, st: _TailState, *, compute: bool = True) -> None:
        """Push input partition q = next_part and, if asked, compute output partition q."""
        b, q, tail = self._block, st.next_part, self._tail
        seg = self._emitted((q - 1) * b - tail.start, 2 * b).sum(axis=0)
        st.ring[q % tail.n_part] = rfft(seg)
        st.next_part += 1
        if not compute:
            return
        x = st.ring[(q - np.arange(tail.n_part)) % tail.n_part]
        y = irfft(np.einsum("pk,pmk->mk", x, st.filter), 2 * b, axis=-1)[:, b:]
        if st.previous is not None:
            # two realisations are uncorrelated: an equal-power fade over one partition (~40 ms)
            old = irfft(np.einsum("pk,pmk->mk", x, st.previous), 2 * b, axis=-1)[:, b:]
            u = 0.5 * np.pi * (np.arange(b) + 0.5) / b
            y = np.sin(u) * y + np.cos(u) * old
            st.previous = None
        st.out[q] = y

    def _tail_output(self, start: int, n: int) -> np.ndarray:
        st, b = self._state, self._block
        assert st is not None
        while st.next_part * b < start + n:
            self._tail_step(st)
        q0, q1 = start // b, (start + n - 1) // b
        y = np.concatenate([st.out[q] for q in range(q0, q1 + 1)], axis=1)
        for q in [q for q in st.out if q < q1]:
            del st.out[q]
        return y[:, start - q0 * b : start - q0 * b + n].T

    def _maybe_refresh(self, points: np.ndarray) -> None:
        assert self._state is not None and self._anchor is not None
        if np.max(np.linalg.norm(points - self._anchor, axis=1)) > self.opts.refresh_distance:
            st = self._state
            st.version += 1
            st.previous, st.filter = st.filter, self._draw_tail(st.version)
            self._anchor = points

    # ---------------------------------------------------------------- public

    @property
    def pre_lags(self) -> int:
        """Samples of negative lag in the responses (the fractional-delay kernels are centred)."""
        return self._pre

    def impulse_response(
        self, robot_pose: ArrayLike, source_positions: ArrayLike, emitter: int = 0, *, acausal: bool = False
    ) -> np.ndarray:
        """Room response (2, n) from emitter `emitter` (0-based, sources then noises) to the two mics.

        Sample k is lag k / rate (s), or (k - pre_lags) / rate with `acausal` (the kernels' pre-ringing,
        which `render` applies too, matters for an emitter within about taps / 2 samples of a mic). The
        emitter's gain is not applied. The tail is the current realisation (the first before any render).
        """
        mics, pts = self._positions(robot_pose, source_positions)
        early = self._early(mics, pts[emitter : emitter + 1])[0]
        nfft = next_fast_len(self._len + self._tail.start + self._tail.n)
        spec = np.einsum("mgk,gk->mk", rfft(early, nfft, axis=-1), self._air(nfft))
        h = irfft(spec, nfft, axis=-1)
        tail = _Tail.impulse(self._state.filter if self._state else self._draw_tail(0), self._block)
        t0 = self._pre + self._tail.start
        h[:, t0 : t0 + tail.shape[1]] += tail
        return h[:, (0 if acausal else self._pre) : t0 + tail.shape[1]]

    def render(
        self, block_start_sample: int, n_samples: int, robot_pose: ArrayLike, source_positions: ArrayLike
    ) -> np.ndarray:
        """Audio (n_samples, 2) float from sample `block_start_sample`, for this block's geometry.

        Args:
            block_start_sample: index of the first sample (capture clock); must follow the previous call.
            n_samples: block length (samples, any size > 0).
            robot_pose: (x, y, theta) of the drive axle in the room (m, m, rad).
            source_positions: (n_sources, 2) positions (m) of the target sources, scenario order.
        """
        n0, n = int(block_start_sample), int(n_samples)
        if self._next is not None and n0 != self._next:
            raise ValueError(f"blocks must be consecutive: expected start {self._next}, got {n0}")
        if n <= 0:
            raise ValueError(f"n_samples must be > 0, got {n}")
        mics, pts = self._positions(robot_pose, source_positions)
        early = self._early(mics, pts)
        if self._state is None:
            self._start(n0, early)
            self._anchor = np.vstack([mics, pts])
        else:
            self._maybe_refresh(np.vstack([mics, pts]))
        y = self._early_output(n0, n, early)
        if self._ext is not None:
            w = np.sin(0.5 * np.pi * (np.arange(self._xfade) + 0.5) / self._xfade) ** 2
            y[: self._xfade] = (1 - w)[:, None] * self._ext + w[:, None] * y[: self._xfade]
        self._ext = y[n:].copy()
        out = y[:n] + self._tail_output(n0, n)
        if self.opts.sensor_noise:
            out += self._sigma * self._noise_rng.standard_normal((n, 2))
        self._next = n0 + n
        return out * self._scale

    def _early_output(self, n0: int, n: int, early: np.ndarray) -> np.ndarray:
        """Overlap-save of the emitted signals with this block's early responses: (n + crossfade, 2)."""
        post = self._len - self._pre
        m_in = n + self._xfade + self._len - 1
        nfft = next_fast_len(m_in)
        u = self._emitted(n0 - post + 1, m_in)
        spec_u = rfft(u, nfft, axis=-1)  # (E, bins)
        spec_h = np.einsum("emgk,gk->emk", rfft(early, nfft, axis=-1), self._air(nfft))
        v = irfft(np.einsum("ek,emk->mk", spec_u, spec_h), nfft, axis=-1)
        return v[:, self._len - 1 : self._len - 1 + n + self._xfade].T

    def _start(self, n0: int, early: np.ndarray) -> None:
        """First block: sensor-noise level and output scale from this geometry, tail state primed."""
        self._state = self._tail_state(n0)
        tail = _Tail.impulse(self._state.filter, self._block)
        tail_energy = float(np.mean(np.sum(tail**2, axis=1)))
        ref = 0.0
        for e, h in zip(self.emitters, early, strict=True):
            if e.target:
                ref += e.gain**2 * (float(np.mean(np.sum(h**2, axis=(1, 2)))) + tail_energy)
        if ref <= 0.0:  # no target source: take every emitter as the reference
            ref = sum(e.gain**2 for e in self.emitters) * tail_energy
        self._sigma = float(np.sqrt(ref / 10 ** (self.room.snr_db / 10)))
        self._scale = _REFERENCE_RMS / float(np.sqrt(ref))

    @property
    def output_scale(self) -> float:
        """Factor applied to the physical pressure to get the rendered full-scale float (set at start)."""
        return self._scale
