"""Source signals for the simulator: looped files, the paper's noise bursts, fan and ventilation noise,
and a talker who pauses (a signal heard in spurts).

Every signal is a `LoopedSignal`: one period of samples at the capture rate, read at any integer sample
index (negative ones too, so that a room can be in steady state at t = 0). Every period is normalised to
unit mean power (mean square 1 over the whole loop, silences included), so that a source's level in a
scenario is its emitted power in dB. Random signals are drawn from `numpy.random.default_rng(seed)`, so
the same seed gives the same samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import gcd
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy.signal import resample_poly

from soundservo.errors import BadInput

__all__ = [
    "NOISE_KINDS",
    "GatedSignal",
    "LoopedSignal",
    "fan_noise",
    "file_signal",
    "gated",
    "noise_bursts",
    "ventilation_noise",
    "white_noise",
]

_LOOP_SECONDS = 20.0  # length of generated noise loops; long enough that no periodicity shows in GCC


@dataclass(frozen=True, eq=False)
class LoopedSignal:
    """One period of a signal, repeated forever in both directions.

    Attributes:
        period: samples of one period (float64, unit mean power, read-only).
        rate: sample rate (Hz).
        name: what it is, for logs and error messages.
    """

    period: np.ndarray
    rate: int
    name: str

    def __post_init__(self) -> None:
        p = np.asarray(self.period, dtype=np.float64).reshape(-1)
        if p.size == 0 or not np.all(np.isfinite(p)):
            raise ValueError(f"signal {self.name!r}: empty or not finite")
        p = p.copy()
        p.setflags(write=False)
        object.__setattr__(self, "period", p)

    def samples(self, start: int, n: int) -> np.ndarray:
        """Samples start .. start + n - 1 (any integers), shape (n,)."""
        return np.take(self.period, np.arange(start, start + n), mode="wrap")


_GATE_RAMP_S = 0.01  # s: a spurt fades in and out over this, so that a cut mid-word makes no click


@dataclass(frozen=True, eq=False)
class GatedSignal(LoopedSignal):
    """A looped signal heard in spurts: `on` samples of it, then `off` samples of silence, repeated
    from sample 0 (and before it). The signal runs on under the silence, as a talker's words would.

    Each spurt fades in and out over `ramp` samples (raised cosine, inside the spurt). Its power while
    heard is the looped signal's (unit), so a source's level is its level while it speaks.
    """

    on: int = 1
    off: int = 0
    ramp: int = 0

    def samples(self, start: int, n: int) -> np.ndarray:
        return super().samples(start, n) * spurt_gate(np.arange(start, start + n), self.on, self.off, self.ramp)


def spurt_gate(i: np.ndarray, on: int, off: int, ramp: int) -> np.ndarray:
    """The gain (0-1) at sample indices `i` of spurts of `on` samples every `on + off`, each faded in
    and out over `ramp` samples (raised cosine)."""
    phase = np.mod(i, on + off)
    edge = np.minimum(phase, on - 1 - phase).astype(np.float64)  # samples to the nearer end of the spurt
    r = max(1, min(ramp, on // 2))
    g = 0.5 - 0.5 * np.cos(np.pi * np.clip((edge + 0.5) / r, 0.0, 1.0))
    return np.where(phase < on, g, 0.0)


def gated(signal: LoopedSignal, on_s: float, off_s: float) -> GatedSignal:
    """`signal` heard for `on_s` s, then silent for `off_s` s, repeated from t = 0."""
    on, off = max(1, round(on_s * signal.rate)), round(off_s * signal.rate)
    ramp = round(_GATE_RAMP_S * signal.rate)
    return GatedSignal(signal.period, signal.rate, f"{signal.name} (spurts)", on, off, ramp)


def _unit_power(x: np.ndarray) -> np.ndarray:
    p = float(np.mean(x * x))
    if p <= 0.0:
        raise ValueError("signal is silent")
    return x / np.sqrt(p)


def file_signal(path: Path | str, rate: int, *, fade_s: float = 0.01) -> LoopedSignal:
    """A sound file, mixed to mono, resampled to `rate` (Hz) by `resample_poly`, looped.

    The ends are faded over `fade_s` seconds so that the loop point does not click (a click is a
    broadband transient, which GCC-PHAT would take for a strong onset).
    """
    p = Path(path)
    try:
        x, fs = sf.read(p, dtype="float64", always_2d=True)
    except (OSError, RuntimeError, sf.LibsndfileError) as err:
        raise BadInput(f"{p}: cannot read sound file: {err}") from err
    x = x.mean(axis=1)
    g = gcd(int(fs), int(rate))
    if fs != rate:
        x = resample_poly(x, rate // g, int(fs) // g)
    nf = min(int(fade_s * rate), x.size // 4)
    if nf > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(nf) / nf)
        x[:nf] *= ramp
        x[-nf:] *= ramp[::-1]
    try:
        return LoopedSignal(_unit_power(x), rate, p.name)
    except ValueError as err:
        raise BadInput(f"{p}: {err}") from err


def noise_bursts(rate: int, seed: int, *, on_s: float = 0.025, off_s: float = 0.025) -> LoopedSignal:
    """The paper's second source: `on_s` s of white Gaussian noise, then `off_s` s of silence, looped.

    Each burst is a new draw; the loop holds about 20 s of bursts.
    """
    n_on, n_off = round(on_s * rate), round(off_s * rate)
    n_periods = max(1, round(_LOOP_SECONDS * rate / (n_on + n_off)))
    rng = np.random.default_rng(seed)
    x = np.zeros((n_periods, n_on + n_off))
    x[:, :n_on] = rng.standard_normal((n_periods, n_on))
    return LoopedSignal(_unit_power(x.reshape(-1)), rate, "bursts")


def _shaped_noise(rate: int, seed: int, gain_of_f: np.ndarray | None, name: str) -> LoopedSignal:
    """Gaussian noise with power spectrum gain_of_f(f)^2, made in the frequency domain.

    An inverse FFT of a random spectrum is exactly periodic, so the loop has no seam.
    """
    n = int(_LOOP_SECONDS * rate)
    rng = np.random.default_rng(seed)
    spec = rng.standard_normal(n // 2 + 1) + 1j * rng.standard_normal(n // 2 + 1)
    if gain_of_f is not None:
        spec *= gain_of_f
    spec[0] = 0.0  # no DC: a microphone does not pass it
    return LoopedSignal(_unit_power(np.fft.irfft(spec, n)), rate, name)


def _freqs(rate: int) -> np.ndarray:
    n = int(_LOOP_SECONDS * rate)
    return np.fft.rfftfreq(n, 1.0 / rate)


def white_noise(rate: int, seed: int) -> LoopedSignal:
    """White Gaussian noise, unit power."""
    return _shaped_noise(rate, seed, None, "white")


def fan_noise(rate: int, seed: int, *, blade_hz: float = 120.0, corner_hz: float = 800.0) -> LoopedSignal:
    """A computer fan: broadband noise low-passed at `corner_hz` (2nd order), above 60 Hz, plus blade-pass
    tones at `blade_hz` and its harmonics (narrow bands, 1 Hz wide) that stand 20 dB above the floor.

    Low-frequency noise is coherent at the two microphones, so a fan on the robot's axis (or on the robot)
    gives GCC-PHAT a steady peak near tau = 0, the paper's "aligned dots at alpha = 90 deg".
    """
    f = _freqs(rate)
    g = 1.0 / (1.0 + (f / corner_hz) ** 2)
    g *= 1.0 / (1.0 + (60.0 / np.maximum(f, 1e-3)) ** 2)
    for k in (1, 2, 3):
        g += 10.0 * g.max() * (np.abs(f - k * blade_hz) < 0.5) / k
    return _shaped_noise(rate, seed, g, "fan")


def ventilation_noise(rate: int, seed: int, *, corner_hz: float = 300.0) -> LoopedSignal:
    """Ventilation: pink-ish (1/sqrt f amplitude) noise above 40 Hz, low-passed at `corner_hz`."""
    f = np.maximum(_freqs(rate), 1.0)
    g = 1.0 / np.sqrt(f) / (1.0 + (f / corner_hz) ** 2) / (1.0 + (40.0 / f) ** 4)
    return _shaped_noise(rate, seed, g, "ventilation")


NOISE_KINDS = {
    "bursts": noise_bursts,
    "fan": fan_noise,
    "ventilation": ventilation_noise,
    "white": white_noise,
}
"""Generated signals by name: each is called as kind(rate, seed)."""
