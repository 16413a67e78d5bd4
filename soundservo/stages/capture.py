"""The capture stage: blocks of multichannel samples in, `/audio` messages of fixed frames out.

Pure and streaming: whatever delivers the samples (a sound file, a sound card callback, the
simulator) pushes blocks of any size; the stage picks the (left, right) channel pair, converts to
int16 and cuts frames of `frame` samples stamped on the sample clock (ns of the first sample).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soundservo.config import config_dict
from soundservo.errors import BadInput
from soundservo.log import topics
from soundservo.log.records import Audio, Message
from soundservo.settings import Settings, setting

__all__ = ["AUDIO_TOPIC", "MIN_RATE", "CaptureConfig", "CaptureStage", "to_int16"]

AUDIO_TOPIC = topics.AUDIO
MIN_RATE = 8000  # Hz: below this the speech band and sub-sample TDOAs are gone


@dataclass(frozen=True)
class CaptureConfig(Settings):
    """Capture settings (the `[capture]` table).

    From a sound file nothing waits for 256-sample messages and the stages downstream cut their own
    frames, so their results do not depend on `file_frame`; 48000 (1 s at 48 kHz) makes ~100x fewer messages.
    """

    frame: int = setting(256, paper=256, unit="samples", ge=1, help="Samples per /audio message (live).")
    channels: tuple[int, int] = setting((0, 1), paper=(0, 1), ge=0, help="Input channels of the left and right mics.")
    file_frame: int | None = setting(
        48000, paper=None, unit="samples", ge=1, help="Samples per /audio message from a sound file; off = frame."
    )

    def validate(self) -> None:
        if len(self.channels) != 2 or len(set(self.channels)) != 2:
            raise ValueError(f"channels must be two different indices L,R, got {self.channels}")


def to_int16(block: np.ndarray, *, where: str = "input") -> np.ndarray:
    """Samples as int16: int16 kept, floats (full scale 1.0) rounded and clipped; NaN/inf refused."""
    b = np.asarray(block)
    if b.dtype == np.int16:
        return b
    if not np.issubdtype(b.dtype, np.floating):
        raise BadInput(f"{where}: unsupported sample type {b.dtype}")
    if not np.all(np.isfinite(b)):
        bad = int(np.argwhere(~np.isfinite(b))[0][0])
        raise BadInput(f"{where}: NaN or infinite sample at frame {bad}")
    # x 32768 so that int16 -> float (libsndfile, sounddevice) -> int16 is exact
    return np.clip(np.rint(b * 32768.0), -32768, 32767).astype(np.int16)


@dataclass
class CaptureStage:
    """Frames pushed sample blocks into `/audio` messages (no input topics: it is a source).

    Args:
        rate: sample rate of the blocks (Hz).
        input_channels: channel count of the blocks.
        config: frame length and channel pair.
        start_ns: time of the first sample (0 for files; wall time for live capture).
        where: the input's name, for error messages.
        from_file: the samples come from a sound file: messages of `config.file_frame` samples.
    """

    rate: int
    input_channels: int
    config: CaptureConfig = field(default_factory=CaptureConfig)
    start_ns: int = 0
    where: str = "input"
    from_file: bool = False
    name: str = "capture"
    topics: frozenset[str] = frozenset()
    writes: frozenset[str] = frozenset({AUDIO_TOPIC})

    def __post_init__(self) -> None:
        if self.rate < MIN_RATE:
            raise BadInput(f"{self.where}: sample rate {self.rate} Hz is below {MIN_RATE} Hz")
        if self.input_channels < 2:
            raise BadInput(f"{self.where}: {self.input_channels} channel(s); soundservo needs two microphones")
        if max(self.config.channels) >= self.input_channels:
            raise BadInput(
                f"{self.where}: channels {self.config.channels[0]},{self.config.channels[1]} asked for, "
                f"but it has {self.input_channels} (0..{self.input_channels - 1})"
            )
        self._pending = np.zeros((0, 2), dtype=np.int16)
        self._samples = 0  # samples emitted so far (the sample clock)
        file_frame = self.config.file_frame
        self._frame = file_frame if self.from_file and file_frame is not None else self.config.frame

    @property
    def message_frames(self) -> int:
        """Samples per `/audio` message (the last one may be shorter)."""
        return self._frame

    def _stamp(self, sample: int) -> int:
        return self.start_ns + (sample * 1_000_000_000) // self.rate

    def push(self, block: np.ndarray) -> list[Message]:
        """Add a block (frames, input_channels) of int16 or float samples; return the whole frames."""
        b = np.asarray(block)
        if b.ndim != 2 or b.shape[1] != self.input_channels:
            raise BadInput(f"{self.where}: block of shape {b.shape}, expected (n, {self.input_channels})")
        cols = list(self.config.channels)
        # The pair as one C-ordered array (fancy indexing gives a Fortran-ordered one, whose every
        # message would then be copied again): no copy at all for a stereo input read as (0, 1).
        pair = to_int16(b if cols == [0, 1] and b.shape[1] == 2 else b[:, cols], where=self.where)
        data = np.concatenate([self._pending, pair]) if len(self._pending) else np.ascontiguousarray(pair)
        n = self._frame
        whole = len(data) // n
        out = [self._message(data[i * n : (i + 1) * n]) for i in range(whole)]
        self._pending = data[whole * n :]
        return out

    def _message(self, samples: np.ndarray) -> Message:
        stamp = self._stamp(self._samples)
        self._samples += len(samples)
        return Message(AUDIO_TOPIC, stamp, Audio(stamp, self.rate, np.ascontiguousarray(samples)))

    def process(self, msg: Message) -> list[Message]:
        return []

    def finish(self) -> list[Message]:
        """Emit the last, partial frame, if any."""
        if not len(self._pending):
            return []
        out = [self._message(self._pending)]
        self._pending = self._pending[:0]
        return out

    def parameters(self) -> dict[str, Any]:
        return {
            **config_dict(self.config),
            "rate": self.rate,
            "input_channels": self.input_channels,
            "message_frames": self._frame,
        }
