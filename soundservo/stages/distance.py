"""The distance stage: how far the speaker is, by ear, from the same /audio as the TDOA.

With one source a TDOA fixes a bearing and nothing else. Distance is in the balance of direct and
reverberant sound: the direct sound falls as 1/r^2 (6 dB per doubling of distance), while a room's
reverberant field is about the same everywhere. The pair's coherence tells them apart: the direct
sound is coherent between the microphones, a diffuse field has the coherence
Gamma_n(f) = sinc(2 pi f d / c). From the complex coherence Gamma_x of the two signals, the
coherent-to-diffuse ratio of each frequency bin is Schwarz and Kellermann's DOA-independent estimate
(IEEE/ACM TASLP 2015, arXiv:1502.03784):

    CDR = (Gn Re Gx - |Gx|^2 - sqrt(Gn^2 Re(Gx)^2 - Gn^2 |Gx|^2 + Gn^2 - 2 Gn Re Gx + |Gx|^2)) / (|Gx|^2 - 1),

clipped at 0. The window's direct share D is the mean of CDR / (1 + CDR) over the band's bins, and
the feature is the direct-to-reverberant ratio DRR = 10 log10(D / (1 - D)) (dB). Two more values are
published for comparison: the band level (dB re full scale) and the level of the direct part
(level + 10 log10 D). The level stops falling beyond the critical distance (about 1 m in a room
like paper-a's), the DRR keeps falling beyond it (docs/benchmarks.md, "Distance by ear").

Streaming: frames of `frame` s with a 50 % hop, Hann-tapered; the auto- and cross-spectra are
averaged recursively with time constant `smoothing` (s) (the coherence needs an average, and a long
one weights the loud speech over its pauses); at the end of every `window` (s), on the sample clock
from the first /audio, one `records.Distance` goes out on `/distance`. The default window is the
TDOA stage's default (850 samples at 16 kHz), so the servo gets one value per TDOA window.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from soundservo.config import config_dict
from soundservo.errors import BadInput
from soundservo.log import topics
from soundservo.log.records import Audio, Distance, Message
from soundservo.model import DEFAULT_MODEL
from soundservo.settings import Settings, derived, run_value, setting

__all__ = ["DISTANCE_TOPIC", "DistanceConfig", "DistanceKind", "DistanceStage", "direct_share", "distance_of_signal"]

DISTANCE_TOPIC = topics.DISTANCE


class DistanceKind(enum.StrEnum):
    """Which measured value is the servo feature `Distance.value`."""

    DRR = "drr"  # direct-to-reverberant ratio from the coherence (dB)
    LEVEL = "level"  # band level (dB re full scale)
    DIRECT = "direct"  # level of the direct part, level + 10 log10 D (dB)


@dataclass(frozen=True)
class DistanceConfig(Settings):
    """Settings of the distance feature and of its use by the servo (the `[distance]` table).

    The band stops at 300 Hz: below it the diffuse coherence of a 0.31 m pair is near 1 and the CDR is
    undefined. docs/design.md, "Distance by ear", explains the feature and the stacked law.
    """

    feature: DistanceKind = setting(
        DistanceKind.DRR, paper=DistanceKind.DRR, help="The value the servo drives: drr (measured best), level, direct."
    )
    frame: float = setting(512 / 48000, paper=512 / 48000, unit="s", gt=0, help="Analysis frame (512 at 48 kHz).")
    window: float = setting(
        850 / 16000, paper=850 / 16000, unit="s", gt=0, help="One output per window (the TDOA stage's window)."
    )
    smoothing: float = setting(1.0, paper=1.0, unit="s", gt=0, help="Time constant of the spectra's running average.")
    band: tuple[float, float] = setting(
        (300.0, 8000.0), paper=(300.0, 8000.0), unit="Hz", ge=0, help="(low, high) band of the estimate."
    )
    d: float = derived(DEFAULT_MODEL.d, source="model", unit="m", help="Microphone spacing, from [model].")
    c: float = derived(DEFAULT_MODEL.c, source="model", unit="m/s", help="Speed of sound, from [model].")
    servo: bool = setting(False, paper=False, help="The servo stacks the distance feature with the TDOA's.")
    desired: float | None = run_value(None, unit="dB", help="The goal's feature value, from a recording at the goal.")
    gain: float = setting(0.5, paper=0.5, unit="1/s", gt=0, help="lambda_d of the distance row of the stacked law.")
    slope: float = setting(1.0, paper=1.0, gt=0, help="kappa: the feature's fall per 20 log10 of the distance.")
    gate: float = setting(
        5e-5, paper=5e-5, unit="s", gt=0, help="Approach only while |tau - tau*| is below this (face first)."
    )
    probe: bool = setting(
        True, paper=False, help="Before driving, a small turn checks that the tracked TDOA moves as a source in front."
    )
    hold: float = setting(
        3.0, paper=0.0, unit="s", ge=0,
        help="At the goal: stop, average the feature this long, step to correct (0 = off).",
    )
    tolerance: float = setting(
        0.3, paper=0.3, unit="dB", gt=0, help="Held: a mean |s - s*| within this stays; beyond it, a step corrects it."
    )

    def validate(self) -> None:
        if len(self.band) != 2 or not self.band[0] < self.band[1]:
            raise ValueError("band must be (low, high) Hz, low < high")


def direct_share(gamma: np.ndarray, diffuse: np.ndarray) -> np.ndarray:
    """CDR / (1 + CDR) in [0, 1] per bin, from the complex coherence `gamma` and the diffuse one.

    The DOA-independent estimator of Schwarz and Kellermann (see the module doc); |Gx| is kept below
    1 so that a perfectly coherent bin gives a share of 1 rather than 0 / 0.
    """
    re = gamma.real
    mag2 = np.minimum(np.abs(gamma) ** 2, 1.0 - 1e-9)
    gn = diffuse
    root = np.sqrt(np.maximum(gn**2 * re**2 - gn**2 * mag2 + gn**2 - 2.0 * gn * re + mag2, 0.0))
    cdr = np.maximum((gn * re - mag2 - root) / (mag2 - 1.0), 0.0)
    return cdr / (1.0 + cdr)


class _Spectra:
    """Recursive averages of the two auto-spectra and the cross-spectrum over the band's bins."""

    def __init__(self, cfg: DistanceConfig, rate: int) -> None:
        self.n = max(8, round(cfg.frame * rate))
        self.hop = self.n // 2
        self.taper = np.hanning(self.n + 2)[1:-1]
        f = np.fft.rfftfreq(self.n, 1.0 / rate)
        self.bins = np.flatnonzero((f >= cfg.band[0]) & (f <= cfg.band[1]))
        if self.bins.size == 0:
            raise BadInput(f"distance: band {cfg.band} Hz holds no bin of a {self.n}-sample frame at {rate} Hz")
        self.diffuse = np.sinc(2.0 * f[self.bins] * cfg.d / cfg.c)
        self.alpha = math.exp(-self.hop / (cfg.smoothing * rate))
        # |X|^2 of a tapered frame -> power per band (full scale^2): one-sided, taper energy removed
        self.norm = 2.0 / (self.n * float(np.sum(self.taper**2)))
        self.p11 = self.p22 = np.zeros(self.bins.size)
        self.p12 = np.zeros(self.bins.size, dtype=complex)
        self.frames = 0

    def update(self, frames: np.ndarray) -> None:
        """Fold (m, n, 2) frames into the averages, in order."""
        spec = np.fft.rfft(frames * self.taper[None, :, None], axis=1)[:, self.bins, :]
        for x in spec:
            a = self.alpha if self.frames else 0.0  # the first frame starts the average
            self.p11 = a * self.p11 + (1 - a) * np.abs(x[:, 0]) ** 2
            self.p22 = a * self.p22 + (1 - a) * np.abs(x[:, 1]) ** 2
            self.p12 = a * self.p12 + (1 - a) * x[:, 1] * np.conj(x[:, 0])
            self.frames += 1

    def values(self) -> tuple[float, float, float]:
        """(DRR dB, level dB, direct level dB) of the current averages; NaN before any frame."""
        if self.frames == 0:
            return math.nan, math.nan, math.nan
        power = 0.5 * (self.p11 + self.p22)
        gamma = self.p12 / np.sqrt(np.maximum(self.p11 * self.p22, 1e-30))
        share = float(np.clip(np.mean(direct_share(gamma, self.diffuse)), 1e-6, 1 - 1e-6))
        level = 10.0 * math.log10(max(float(np.sum(power)) * self.norm, 1e-20))
        return 10.0 * math.log10(share / (1.0 - share)), level, level + 10.0 * math.log10(share)


class DistanceStage:
    """Stage `/audio` -> `/distance`: the distance feature of each window (see the module doc).

    Args:
        config: the parameters.
    """

    name = "distance"
    topics = frozenset({topics.AUDIO})
    writes = frozenset({DISTANCE_TOPIC})

    def __init__(self, config: DistanceConfig | None = None) -> None:
        self.config = config or DistanceConfig()
        self._spectra: _Spectra | None = None
        self._rate = 0
        self._stamp0 = 0
        self._buf = np.zeros((0, 2))
        self._consumed = 0  # capture samples before _buf[0]
        self._window_index = 0

    def process(self, msg: Message) -> list[Message]:
        """Consume one `/audio` message; return the `/distance` of every window it completes."""
        audio = msg.record
        if not isinstance(audio, Audio):
            raise BadInput(f"distance: {msg.topic} carries {type(audio).__name__}, expected Audio")
        if audio.channels != 2:
            raise BadInput(f"distance: audio has {audio.channels} channels, expected 2 (left, right)")
        if self._spectra is None:
            self._spectra, self._rate, self._stamp0 = _Spectra(self.config, audio.rate), audio.rate, audio.stamp
        elif audio.rate != self._rate:
            raise BadInput(f"distance: sample rate changed from {self._rate} to {audio.rate} Hz")
        return [Message(DISTANCE_TOPIC, r.stamp, r) for r in self._push(audio.samples / 32768.0)]

    def _window_end(self, k: int) -> int:
        """Capture sample index just after window k (0-based)."""
        return math.floor((k + 1) * self.config.window * self._rate + 1e-9)

    def _push(self, x: np.ndarray) -> list[Distance]:
        sp = self._spectra
        assert sp is not None
        self._buf = np.concatenate([self._buf, x])
        out: list[Distance] = []
        while True:
            end = self._window_end(self._window_index)
            # frames that end by the window's end (frame j spans [j hop, j hop + n))
            last = (end - sp.n) // sp.hop
            first = sp.frames
            if self._consumed + self._buf.shape[0] < end:
                break
            if last >= first:
                idx = (np.arange(first, last + 1) * sp.hop - self._consumed)[:, None] + np.arange(sp.n)
                sp.update(self._buf[idx])
            drr, level, direct = sp.values()
            value = {DistanceKind.DRR: drr, DistanceKind.LEVEL: level, DistanceKind.DIRECT: direct}[self.config.feature]
            stamp = self._stamp0 + (end * 1_000_000_000) // self._rate
            out.append(Distance(stamp, value, drr, level, direct))
            self._window_index += 1
        drop = max(0, sp.frames * sp.hop - self._consumed)
        self._buf = self._buf[drop:]
        self._consumed += drop
        return out

    def finish(self) -> list[Message]:
        return []

    def parameters(self) -> dict[str, Any]:
        return config_dict(self.config)


def distance_of_signal(x: np.ndarray, rate: int, config: DistanceConfig | None = None) -> list[Distance]:
    """The /distance records of a (n, 2) float signal (full scale 1, left then right), as the stage."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise BadInput(f"distance: expected samples of shape (n, 2) (left, right), got {x.shape}")
    stage = DistanceStage(config)
    pcm = np.clip(np.rint(x * 32768.0), -32768, 32767).astype(np.int16)
    return [m.record for m in stage.process(Message(topics.AUDIO, 0, Audio(0, rate, pcm)))]  # type: ignore[misc]
