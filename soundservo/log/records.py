"""Typed records exchanged between stages, one frozen dataclass per ROS message type.

Times are integer nanoseconds on the audio sample clock (since the first sample, or wall time for live
capture). Angles in rad, distances in m, TDOAs in s, velocities in m/s and rad/s (docs/design.md, "Conventions").
Each record maps to exactly one ROS 2 type (see `soundservo.log.codec`); `Message` is the envelope
that carries a record on a topic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Audio",
    "CmdVel",
    "Distance",
    "Message",
    "Odometry",
    "Pose2D",
    "PoseArray2D",
    "Raw",
    "Record",
    "TdoaInit",
    "TdoaPeaks",
    "TdoaTrack",
    "Transform2D",
]


def _f64(values: object) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class Audio:
    """A block of captured audio (`foxglove_msgs/msg/RawAudio`, format `pcm-s16`).

    Attributes:
        stamp: time of the first sample (ns).
        rate: sample rate (Hz).
        samples: int16 array of shape (frames, channels); channel 0 = left, 1 = right.
    """

    stamp: int
    rate: int
    samples: np.ndarray

    def __post_init__(self) -> None:
        s = np.asarray(self.samples)
        if s.ndim != 2 or s.dtype != np.int16:
            raise ValueError(f"Audio.samples must be int16 (frames, channels), got {s.dtype} {s.shape}")
        object.__setattr__(self, "samples", s)

    @property
    def channels(self) -> int:
        return int(self.samples.shape[1])

    @property
    def end(self) -> int:
        """Time just after the last sample (ns)."""
        return self.stamp + round(self.samples.shape[0] * 1e9 / self.rate)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Audio)
            and (self.stamp, self.rate) == (other.stamp, other.rate)
            and np.array_equal(self.samples, other.samples)
        )


@dataclass(frozen=True, slots=True, eq=False)
class TdoaPeaks:
    """GCC-PHAT peaks of one analysis window (`soundservo_msgs/msg/TdoaPeaks`).

    Attributes:
        stamp: end of the window (ns).
        tdoa: candidate TDOAs tau = t_right - t_left (s), best first.
        score: GCC-PHAT value of each peak (dimensionless), same order.
        a: A = d / c (s), the largest physical |tau|.
        energy: mean square of the window, full scale = 1 (used by the energy gate).
        confidence: P(the best peak is within one sample of a direct path), 0-1 (stages.confidence);
            NaN when not computed (a record of a log written before the field).
        presence: P(a source is heard rather than the room's noise alone), 0-1 (stages.confidence);
            NaN when not computed.
    """

    stamp: int
    tdoa: np.ndarray
    score: np.ndarray
    a: float
    energy: float = 0.0
    confidence: float = math.nan
    presence: float = math.nan

    def __post_init__(self) -> None:
        object.__setattr__(self, "tdoa", _f64(self.tdoa))
        object.__setattr__(self, "score", _f64(self.score))
        if self.tdoa.shape != self.score.shape:
            raise ValueError("TdoaPeaks.tdoa and .score differ in length")

    @classmethod
    def _checked_by_caller(
        cls, stamp: int, tdoa: np.ndarray, score: np.ndarray, a: float, energy: float, confidence: float,
        presence: float,
    ) -> TdoaPeaks:
        """The record built without __post_init__: for the TDOA stage, which makes one per window
        (thousands per minute of audio, where the checks would cost more than the record). The caller
        guarantees what __post_init__ would make of its arguments: tdoa and score 1-D float64,
        read-only, of one length."""
        peaks = object.__new__(cls)
        values = (stamp, tdoa, score, a, energy, confidence, presence)
        for name, value in zip(_PEAKS_FIELDS, values, strict=True):
            object.__setattr__(peaks, name, value)
        return peaks

    def __eq__(self, other: object) -> bool:
        # NaN (not computed) equals NaN here: a record read back equals the one written
        return (
            isinstance(other, TdoaPeaks)
            and (self.stamp, self.a, self.energy) == (other.stamp, other.a, other.energy)
            and np.array_equal([self.confidence, self.presence], [other.confidence, other.presence], equal_nan=True)
            and np.array_equal(self.tdoa, other.tdoa)
            and np.array_equal(self.score, other.score)
        )


_PEAKS_FIELDS = ("stamp", "tdoa", "score", "a", "energy", "confidence", "presence")


@dataclass(frozen=True, slots=True, eq=False)
class TdoaInit:
    """Result of the tracker's first step (`soundservo_msgs/msg/TdoaInit`).

    Attributes:
        stamp: end of the last window used (ns).
        tdoa: the k TDOAs found (s), ascending.
        frequency: fraction of windows in which each cluster appears (0..1).
        mean_rank: mean rank of each cluster's peaks (0 = best peak).
        windows: number of windows clustered.
        desired: True when these TDOAs are desired values tau* (recorded at the goal pose).
    """

    stamp: int
    tdoa: np.ndarray
    frequency: np.ndarray
    mean_rank: np.ndarray
    windows: int
    desired: bool = False

    def __post_init__(self) -> None:
        for name in ("tdoa", "frequency", "mean_rank"):
            object.__setattr__(self, name, _f64(getattr(self, name)))

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, TdoaInit)
            and (self.stamp, self.windows, self.desired) == (other.stamp, other.windows, other.desired)
            and all(np.array_equal(getattr(self, n), getattr(other, n)) for n in ("tdoa", "frequency", "mean_rank"))
        )


@dataclass(frozen=True, slots=True)
class Distance:
    """The distance feature of one window (`soundservo_msgs/msg/Distance`).

    Attributes:
        stamp: end of the window (ns).
        value: the servo feature (dB): drr, level or direct, as the stage's config names.
        drr: direct-to-reverberant ratio from the pair's coherence (dB).
        level: band level of the two microphones (dB re full scale).
        direct: level of the direct part, level + 10 log10 of the direct share (dB).
    """

    stamp: int
    value: float
    drr: float
    level: float
    direct: float


@dataclass(frozen=True, slots=True, eq=False)
class TdoaTrack:
    """Tracked TDOA of each source in label order (`soundservo_msgs/msg/TdoaTrack`).

    Attributes:
        stamp: end of the window (ns).
        tdoa: TDOA of each source (s).
        measured: True where a peak was taken, False where the value is predicted.
        desired: desired TDOA tau* of each source (s); NaN when there is none.
        error: tdoa - desired (s).
    """

    stamp: int
    tdoa: np.ndarray
    measured: np.ndarray
    desired: np.ndarray
    error: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        object.__setattr__(self, "tdoa", _f64(self.tdoa))
        object.__setattr__(self, "desired", _f64(self.desired))
        m = np.asarray(self.measured, dtype=bool).reshape(-1)
        m.setflags(write=False)
        object.__setattr__(self, "measured", m)
        if self.error is None:
            with np.errstate(invalid="ignore"):  # inf - inf (no track, an unset goal) is NaN: no error to give
                err = self.tdoa - self.desired
        else:
            err = self.error
        object.__setattr__(self, "error", _f64(err))

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, TdoaTrack)
            and self.stamp == other.stamp
            and all(
                np.array_equal(getattr(self, n), getattr(other, n), equal_nan=n != "measured")
                for n in ("tdoa", "measured", "desired", "error")
            )
        )


@dataclass(frozen=True, slots=True)
class CmdVel:
    """A velocity command (`geometry_msgs/msg/Twist`): u (m/s) along x, omega (rad/s) about z."""

    u: float
    omega: float


@dataclass(frozen=True, slots=True)
class Odometry:
    """Robot pose and twist in frame `odom`, child `base_link` (`nav_msgs/msg/Odometry`).

    Attributes:
        stamp: time (ns). x, y: drive-axle position (m). theta: heading (rad, CCW from x).
        u: forward speed (m/s). omega: turn rate (rad/s).
    """

    stamp: int
    x: float
    y: float
    theta: float
    u: float = 0.0
    omega: float = 0.0
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass(frozen=True, slots=True)
class Transform2D:
    """A planar transform parent -> child (`tf2_msgs/msg/TFMessage` with one transform)."""

    stamp: int
    x: float
    y: float
    theta: float
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose (`geometry_msgs/msg/PoseStamped`): x, y (m), theta (rad)."""

    stamp: int
    x: float
    y: float
    theta: float = 0.0
    frame_id: str = "map"


@dataclass(frozen=True, slots=True)
class PoseArray2D:
    """Planar poses (`geometry_msgs/msg/PoseArray`), each (x, y, theta)."""

    stamp: int
    poses: tuple[tuple[float, float, float], ...]
    frame_id: str = "map"


@dataclass(frozen=True, slots=True)
class Raw:
    """A message of a type soundservo does not decode, kept as its CDR bytes for pass-through."""

    schema_name: str
    data: bytes


Record = (
    Audio | TdoaPeaks | Distance | TdoaInit | TdoaTrack | CmdVel | Odometry | Transform2D | Pose2D | PoseArray2D | Raw
)


@dataclass(frozen=True, slots=True)
class Message:
    """A record on a topic at a log time (ns, on the audio sample clock)."""

    topic: str
    log_time: int
    record: Record
