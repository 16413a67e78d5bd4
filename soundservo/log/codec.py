"""CDR encoding of soundservo records: each record class maps to one ROS 2 type and back.

The CDR bytes are made by rosbags' serialiser from the shipped `.msg` definitions; this module only
converts between our frozen records (SI units, integer-nanosecond stamps, planar poses) and the ROS
message objects (Header stamps, quaternions, covariances).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from soundservo.log.records import (
    Audio,
    CmdVel,
    Distance,
    Odometry,
    Pose2D,
    PoseArray2D,
    Raw,
    Record,
    TdoaInit,
    TdoaPeaks,
    TdoaTrack,
    Transform2D,
)
from soundservo.log.schemas import typestore

__all__ = ["ROS_TYPE", "decode", "decode_generic", "decode_previous", "encode", "encode_generic", "ros_type_of"]

ROS_TYPE: dict[type, str] = {
    Audio: "foxglove_msgs/msg/RawAudio",
    TdoaPeaks: "soundservo_msgs/msg/TdoaPeaks",
    TdoaInit: "soundservo_msgs/msg/TdoaInit",
    Distance: "soundservo_msgs/msg/Distance",
    TdoaTrack: "soundservo_msgs/msg/TdoaTrack",
    CmdVel: "geometry_msgs/msg/Twist",
    Odometry: "nav_msgs/msg/Odometry",
    Transform2D: "tf2_msgs/msg/TFMessage",
    Pose2D: "geometry_msgs/msg/PoseStamped",
    PoseArray2D: "geometry_msgs/msg/PoseArray",
}
_ZERO36 = np.zeros(36)


def ros_type_of(record: Record) -> str:
    """The ROS 2 type name ('pkg/msg/Name') a record is written as."""
    if isinstance(record, Raw):
        return record.schema_name
    return ROS_TYPE[type(record)]


def _t(name: str) -> Any:
    return typestore().types[name]


def _time(ns: int) -> Any:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return _t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _header(ns: int, frame: str) -> Any:
    return _t("std_msgs/msg/Header")(stamp=_time(ns), frame_id=frame)


def _quat(theta: float) -> Any:
    return _t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0, kind: str = "Vector3") -> Any:
    return _t(f"geometry_msgs/msg/{kind}")(x=float(x), y=float(y), z=float(z))


def _pose(x: float, y: float, theta: float) -> Any:
    return _t("geometry_msgs/msg/Pose")(position=_vec(x, y, kind="Point"), orientation=_quat(theta))


def _to_audio(r: Audio) -> Any:
    data = np.ascontiguousarray(r.samples, dtype="<i2").reshape(-1).view(np.uint8)
    return _t("foxglove_msgs/msg/RawAudio")(
        timestamp=_time(r.stamp),
        data=data,
        format="pcm-s16",
        sample_rate=r.rate,
        number_of_channels=r.channels,
    )


def _from_audio(m: Any) -> Audio:
    if m.format != "pcm-s16":
        raise ValueError(f"unsupported RawAudio format {m.format!r} (only pcm-s16)")
    ch = int(m.number_of_channels)
    if ch < 1 or len(m.data) % (2 * ch):
        raise ValueError(f"RawAudio of {len(m.data)} bytes is not whole {ch}-channel int16 frames")
    samples = np.frombuffer(m.data.tobytes(), dtype="<i2").astype(np.int16).reshape(-1, ch)
    return Audio(stamp=_ns(m.timestamp), rate=int(m.sample_rate), samples=samples)


def _to_peaks(r: TdoaPeaks) -> Any:
    return _t("soundservo_msgs/msg/TdoaPeaks")(
        header=_header(r.stamp, "mic"),
        tdoa=np.array(r.tdoa),
        score=np.array(r.score),
        a=r.a,
        energy=r.energy,
        confidence=r.confidence,
        presence=r.presence,
    )


def _from_peaks(m: Any) -> TdoaPeaks:
    return TdoaPeaks(
        stamp=_ns(m.header.stamp),
        tdoa=m.tdoa,
        score=m.score,
        a=m.a,
        energy=m.energy,
        confidence=m.confidence,
        presence=m.presence,
    )


def _to_distance(r: Distance) -> Any:
    return _t("soundservo_msgs/msg/Distance")(
        header=_header(r.stamp, "mic"), value=r.value, drr=r.drr, level=r.level, direct=r.direct
    )


def _from_distance(m: Any) -> Distance:
    return Distance(_ns(m.header.stamp), float(m.value), float(m.drr), float(m.level), float(m.direct))


def _to_init(r: TdoaInit) -> Any:
    return _t("soundservo_msgs/msg/TdoaInit")(
        header=_header(r.stamp, "mic"),
        tdoa=np.array(r.tdoa),
        frequency=np.array(r.frequency),
        mean_rank=np.array(r.mean_rank),
        windows=r.windows,
        desired=r.desired,
    )


def _from_init(m: Any) -> TdoaInit:
    return TdoaInit(
        stamp=_ns(m.header.stamp),
        tdoa=m.tdoa,
        frequency=m.frequency,
        mean_rank=m.mean_rank,
        windows=int(m.windows),
        desired=bool(m.desired),
    )


def _to_track(r: TdoaTrack) -> Any:
    return _t("soundservo_msgs/msg/TdoaTrack")(
        header=_header(r.stamp, "mic"),
        tdoa=np.array(r.tdoa),
        measured=np.array(r.measured),
        desired=np.array(r.desired),
        error=np.array(r.error),
    )


def _from_track(m: Any) -> TdoaTrack:
    return TdoaTrack(
        stamp=_ns(m.header.stamp),
        tdoa=m.tdoa,
        measured=np.asarray(m.measured, dtype=bool),
        desired=m.desired,
        error=m.error,
    )


def _to_twist(r: CmdVel) -> Any:
    return _t("geometry_msgs/msg/Twist")(linear=_vec(r.u), angular=_vec(z=r.omega))


def _from_twist(m: Any) -> CmdVel:
    return CmdVel(u=float(m.linear.x), omega=float(m.angular.z))


def _to_odom(r: Odometry) -> Any:
    cov = _t("geometry_msgs/msg/PoseWithCovariance")(pose=_pose(r.x, r.y, r.theta), covariance=_ZERO36)
    twist = _t("geometry_msgs/msg/Twist")(linear=_vec(r.u), angular=_vec(z=r.omega))
    tcov = _t("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=_ZERO36)
    return _t("nav_msgs/msg/Odometry")(
        header=_header(r.stamp, r.frame_id), child_frame_id=r.child_frame_id, pose=cov, twist=tcov
    )


def _from_odom(m: Any) -> Odometry:
    p, t = m.pose.pose, m.twist.twist
    return Odometry(
        stamp=_ns(m.header.stamp),
        x=p.position.x,
        y=p.position.y,
        theta=_yaw(p.orientation),
        u=t.linear.x,
        omega=t.angular.z,
        frame_id=m.header.frame_id,
        child_frame_id=m.child_frame_id,
    )


def _to_tf(r: Transform2D) -> Any:
    tf = _t("geometry_msgs/msg/Transform")(translation=_vec(r.x, r.y), rotation=_quat(r.theta))
    ts = _t("geometry_msgs/msg/TransformStamped")(
        header=_header(r.stamp, r.frame_id), child_frame_id=r.child_frame_id, transform=tf
    )
    return _t("tf2_msgs/msg/TFMessage")(transforms=[ts])


def _from_tf(m: Any) -> Transform2D:
    if len(m.transforms) != 1:
        raise ValueError(f"TFMessage with {len(m.transforms)} transforms (soundservo writes one)")
    ts = m.transforms[0]
    tr = ts.transform
    return Transform2D(
        stamp=_ns(ts.header.stamp),
        x=tr.translation.x,
        y=tr.translation.y,
        theta=_yaw(tr.rotation),
        frame_id=ts.header.frame_id,
        child_frame_id=ts.child_frame_id,
    )


def _to_pose(r: Pose2D) -> Any:
    return _t("geometry_msgs/msg/PoseStamped")(header=_header(r.stamp, r.frame_id), pose=_pose(r.x, r.y, r.theta))


def _from_pose(m: Any) -> Pose2D:
    p = m.pose
    return Pose2D(_ns(m.header.stamp), p.position.x, p.position.y, _yaw(p.orientation), m.header.frame_id)


def _to_pose_array(r: PoseArray2D) -> Any:
    return _t("geometry_msgs/msg/PoseArray")(header=_header(r.stamp, r.frame_id), poses=[_pose(*p) for p in r.poses])


def _from_pose_array(m: Any) -> PoseArray2D:
    poses = tuple((p.position.x, p.position.y, _yaw(p.orientation)) for p in m.poses)
    return PoseArray2D(stamp=_ns(m.header.stamp), poses=poses, frame_id=m.header.frame_id)


_TO: dict[type, Callable[[Any], Any]] = {
    Audio: _to_audio,
    TdoaPeaks: _to_peaks,
    TdoaInit: _to_init,
    Distance: _to_distance,
    TdoaTrack: _to_track,
    CmdVel: _to_twist,
    Odometry: _to_odom,
    Transform2D: _to_tf,
    Pose2D: _to_pose,
    PoseArray2D: _to_pose_array,
}
_FROM: dict[str, Callable[[Any], Record]] = {
    ROS_TYPE[cls]: f
    for cls, f in {
        Audio: _from_audio,
        TdoaPeaks: _from_peaks,
        TdoaInit: _from_init,
        Distance: _from_distance,
        TdoaTrack: _from_track,
        CmdVel: _from_twist,
        Odometry: _from_odom,
        Transform2D: _from_tf,
        Pose2D: _from_pose,
        PoseArray2D: _from_pose_array,
    }.items()
}


def encode_generic(record: Record) -> bytes:
    """CDR bytes of a record by rosbags' serialiser (the reference the fast path is tested against)."""
    if isinstance(record, Raw):
        return record.data
    name = ROS_TYPE[type(record)]
    return bytes(typestore().serialize_cdr(_TO[type(record)](record), name))


def decode_generic(schema_name: str, data: bytes) -> Record:
    """The record of a CDR message by rosbags' deserialiser; unknown types come back as `Raw`.

    Raises:
        ValueError: the bytes are not a valid message of that type.
    """
    convert = _FROM.get(schema_name)
    if convert is None:
        return Raw(schema_name, bytes(data))
    try:
        msg = typestore().deserialize_cdr(data, schema_name)
    except Exception as err:  # rosbags raises assorted errors on short or bad buffers
        raise ValueError(f"not a valid {schema_name} message ({err})") from err
    return convert(msg)


# ---------------------------------------------------------------------------------------------------
# Fast path. The hot types are encoded and decoded here straight from their fixed CDR layout
# (little endian, alignment counted from the end of the 4-byte encapsulation header), without
# building rosbags message objects: ~1-2 us a message instead of 6-25 us. Each fast decoder accepts
# only bytes laid out exactly as rosbags writes them (every length consistent, nothing left over) and
# otherwise hands the bytes to the generic decoder, so it never accepts, rejects or decodes anything
# differently (tests/log/test_codec_fast.py compares both on generated records and on damaged bytes).

_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_HEAD = struct.Struct("<iII")  # Header: stamp sec, nanosec, frame_id length (with its NUL)
_D3, _D7 = struct.Struct("<3d"), struct.Struct("<7d")
_D6 = struct.Struct("<6d")
_D2 = struct.Struct("<2d")
_D4 = struct.Struct("<4d")
_ZERO36_BYTES = bytes(36 * 8)
_PCM = b"pcm-s16\x00"


class _Mismatch(Exception):
    """The bytes are not in the exact layout the fast path knows: use the generic decoder."""


def _a4(o: int) -> int:
    return o + (-(o - 4) % 4)


def _a8(o: int) -> int:
    return o + (-(o - 4) % 8)


def _string(b: bytes, o: int) -> tuple[str, int]:
    """A CDR string at absolute offset o (aligned 4): its text and the offset after its NUL."""
    o = _a4(o)
    (n,) = _U32.unpack_from(b, o)
    end = o + 4 + n
    if n == 0 or end > len(b) or b[end - 1] != 0:
        raise _Mismatch
    return b[o + 4 : end - 1].decode(), end


def _read_header(b: bytes) -> tuple[int, str, int]:
    """A message starting with std_msgs/Header: (stamp ns, frame_id, offset after it)."""
    if b[:4] != _LE:
        raise _Mismatch
    sec, nsec, _ = _HEAD.unpack_from(b, 4)
    frame, end = _string(b, 12)
    return sec * 1_000_000_000 + nsec, frame, end


def _f64_seq(b: bytes, o: int) -> tuple[np.ndarray, int]:
    """A float64[] at offset o: a read-only view of its values and the offset after them."""
    o = _a4(o)
    (n,) = _U32.unpack_from(b, o)
    if n == 0:
        return np.zeros(0), o + 4  # rosbags aligns the elements of a sequence only when there are some
    o = _a8(o + 4)
    end = o + 8 * n
    if end > len(b):
        raise _Mismatch
    return np.frombuffer(b, "<f8", n, o), end


def _bool_seq(b: bytes, o: int) -> tuple[np.ndarray, int]:
    o = _a4(o)
    (n,) = _U32.unpack_from(b, o)
    end = o + 4 + n
    if end > len(b):
        raise _Mismatch
    raw = np.frombuffer(b, np.uint8, n, o + 4) if n else np.zeros(0, np.uint8)
    if n and raw.max() > 1:
        raise _Mismatch  # rosbags would keep the odd byte inside a bool array
    return raw.view(bool), end


def _done(b: bytes, end: int) -> None:
    if end != len(b):
        raise _Mismatch


def _yaw_of(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


_AUDIO_TAIL = struct.Struct("<I8sII")  # after the data: format length, "pcm-s16\0", rate, channels


def _fast_audio(b: bytes) -> Audio:
    if b[:4] != _LE:
        raise _Mismatch
    sec, nsec, n = _HEAD.unpack_from(b, 4)
    o = 16 + n + (-n % 4)  # the format string is aligned to 4 after the data
    if o + 20 != len(b):
        raise _Mismatch
    length, fmt, rate, ch = _AUDIO_TAIL.unpack_from(b, o)
    if length != 8 or fmt != _PCM or ch < 1 or n % (2 * ch):
        raise _Mismatch
    samples = np.frombuffer(b, "<i2", n // 2, 16).reshape(-1, ch)
    return Audio(stamp=sec * 1_000_000_000 + nsec, rate=rate, samples=samples)


def _fast_peaks(b: bytes) -> TdoaPeaks:
    stamp, _, o = _read_header(b)
    tdoa, o = _f64_seq(b, o)
    score, o = _f64_seq(b, o)
    o = _a8(o)
    a, energy, confidence, presence = _D4.unpack_from(b, o)
    _done(b, o + 32)
    return TdoaPeaks(stamp=stamp, tdoa=tdoa, score=score, a=a, energy=energy, confidence=confidence, presence=presence)


def _fast_track(b: bytes) -> TdoaTrack:
    stamp, _, o = _read_header(b)
    tdoa, o = _f64_seq(b, o)
    measured, o = _bool_seq(b, o)
    desired, o = _f64_seq(b, o)
    error, o = _f64_seq(b, o)
    _done(b, o)
    return TdoaTrack(stamp=stamp, tdoa=tdoa, measured=measured, desired=desired, error=error)


def _fast_twist(b: bytes) -> CmdVel:
    if b[:4] != _LE or len(b) != 52:
        raise _Mismatch
    lx, _, _, _, _, az = _D6.unpack_from(b, 4)
    return CmdVel(u=lx, omega=az)


def _fast_odom(b: bytes) -> Odometry:
    stamp, frame, o = _read_header(b)
    child, o = _string(b, o)
    o = _a8(o)
    _done(b, o + 85 * 8)
    x, y, _, qx, qy, qz, qw = _D7.unpack_from(b, o)
    u, _, _, _, _, omega = _D6.unpack_from(b, o + 43 * 8)
    return Odometry(stamp, x, y, _yaw_of(qx, qy, qz, qw), u, omega, frame, child)


def _fast_pose(b: bytes) -> Pose2D:
    stamp, frame, o = _read_header(b)
    o = _a8(o)
    _done(b, o + 56)
    x, y, _, qx, qy, qz, qw = _D7.unpack_from(b, o)
    return Pose2D(stamp, x, y, _yaw_of(qx, qy, qz, qw), frame)


def _fast_pose_array(b: bytes) -> PoseArray2D:
    stamp, frame, o = _read_header(b)
    o = _a4(o)
    (n,) = _U32.unpack_from(b, o)
    o = _a8(o + 4) if n else o + 4
    _done(b, o + 56 * n)
    poses = []
    for i in range(n):
        x, y, _, qx, qy, qz, qw = _D7.unpack_from(b, o + 56 * i)
        poses.append((x, y, _yaw_of(qx, qy, qz, qw)))
    return PoseArray2D(stamp=stamp, poses=tuple(poses), frame_id=frame)


class _Out:
    """A CDR little-endian buffer under construction; offsets count from after the header."""

    __slots__ = ("n", "parts")

    def __init__(self) -> None:
        self.parts: list[bytes] = [_LE]
        self.n = 0

    def align(self, a: int) -> None:
        pad = -self.n % a
        if pad:
            self.parts.append(bytes(pad))
            self.n += pad

    def raw(self, data: bytes) -> None:
        self.parts.append(data)
        self.n += len(data)

    def u32(self, v: int) -> None:
        self.align(4)
        self.raw(_U32.pack(v))

    def string(self, s: str) -> None:
        data = s.encode()
        self.u32(len(data) + 1)
        self.raw(data + b"\x00")

    def header(self, ns: int, frame: str) -> None:
        sec, nsec = divmod(int(ns), 1_000_000_000)
        self.raw(_TIME.pack(sec, nsec))
        self.string(frame)

    def doubles(self, *values: float) -> None:
        self.align(8)
        self.raw(struct.pack(f"<{len(values)}d", *values))

    def f64_seq(self, arr: np.ndarray) -> None:
        self.u32(arr.size)
        if not arr.size:
            return  # no alignment for an empty sequence (as rosbags writes it)
        self.align(8)
        self.raw(np.ascontiguousarray(arr, dtype="<f8").tobytes())

    def pose(self, x: float, y: float, theta: float) -> None:
        self.doubles(float(x), float(y), 0.0, 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2))

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _enc_audio(r: Audio) -> bytes:
    # the samples go into the join as a buffer: one copy of the audio instead of two (tobytes, then join)
    data = np.ascontiguousarray(r.samples, dtype="<i2").reshape(-1)
    sec, nsec = divmod(int(r.stamp), 1_000_000_000)
    pad = bytes(-data.nbytes % 4)
    return b"".join(
        (_LE, _HEAD.pack(sec, nsec, data.nbytes), data, pad, b"\x08\x00\x00\x00", _PCM,
         struct.pack("<II", r.rate, r.channels))
    )  # fmt: skip


_MIC = b"\x04\x00\x00\x00mic\x00"  # frame_id "mic": the header is then 16 bytes, a multiple of 8
_COUNT_PAD = struct.Struct("<I4x")  # a sequence's count, then the padding to its float64 elements


def _enc_peaks(r: TdoaPeaks) -> bytes:
    # The layout of _Out's general path with frame "mic", in one join: this message is written per window.
    sec, nsec = divmod(int(r.stamp), 1_000_000_000)
    n = r.tdoa.size
    if n == 0:
        body = (_TIME.pack(sec, nsec), _MIC, bytes(8))
    else:
        count = _COUNT_PAD.pack(n)
        body = (_TIME.pack(sec, nsec), _MIC, count, r.tdoa.astype("<f8").tobytes(),
                _COUNT_PAD.pack(r.score.size), r.score.astype("<f8").tobytes())  # fmt: skip
    return b"".join((_LE, *body, _D4.pack(r.a, r.energy, r.confidence, r.presence)))


def _enc_track(r: TdoaTrack) -> bytes:
    out = _Out()
    out.header(r.stamp, "mic")
    out.f64_seq(r.tdoa)
    out.u32(r.measured.size)
    out.raw(r.measured.astype(np.uint8).tobytes())
    out.f64_seq(r.desired)
    out.f64_seq(r.error)
    return out.bytes()


def _enc_twist(r: CmdVel) -> bytes:
    return _LE + _D6.pack(float(r.u), 0.0, 0.0, 0.0, 0.0, float(r.omega))


def _enc_odom(r: Odometry) -> bytes:
    out = _Out()
    out.header(r.stamp, r.frame_id)
    out.string(r.child_frame_id)
    out.pose(r.x, r.y, r.theta)
    out.raw(_ZERO36_BYTES)
    out.doubles(float(r.u), 0.0, 0.0, 0.0, 0.0, float(r.omega))
    out.raw(_ZERO36_BYTES)
    return out.bytes()


def _enc_pose(r: Pose2D) -> bytes:
    out = _Out()
    out.header(r.stamp, r.frame_id)
    out.pose(r.x, r.y, r.theta)
    return out.bytes()


def _enc_pose_array(r: PoseArray2D) -> bytes:
    out = _Out()
    out.header(r.stamp, r.frame_id)
    out.u32(len(r.poses))
    for p in r.poses:
        out.pose(*p)
    return out.bytes()


_FAST_TO: dict[type, Callable[[Any], bytes]] = {
    Audio: _enc_audio,
    TdoaPeaks: _enc_peaks,
    TdoaTrack: _enc_track,
    CmdVel: _enc_twist,
    Odometry: _enc_odom,
    Pose2D: _enc_pose,
    PoseArray2D: _enc_pose_array,
}
_FAST_FROM: dict[str, Callable[[bytes], Record]] = {
    ROS_TYPE[cls]: f
    for cls, f in {
        Audio: _fast_audio,
        TdoaPeaks: _fast_peaks,
        TdoaTrack: _fast_track,
        CmdVel: _fast_twist,
        Odometry: _fast_odom,
        Pose2D: _fast_pose,
        PoseArray2D: _fast_pose_array,
    }.items()
}
_FAST_ERRORS = (_Mismatch, struct.error, UnicodeDecodeError, ValueError, IndexError)


def encode(record: Record) -> bytes:
    """CDR bytes (little endian, with the 4-byte encapsulation header) of a record."""
    fast = _FAST_TO.get(type(record))
    return encode_generic(record) if fast is None else fast(record)


def decode(schema_name: str, data: bytes) -> Record:
    """The record of a CDR message of type `schema_name`; unknown types come back as `Raw`.

    Raises:
        ValueError: the bytes are not a valid message of that type.
    """
    fast = _FAST_FROM.get(schema_name)
    if fast is not None:
        try:
            return fast(data)
        except _FAST_ERRORS:
            pass  # not the layout the fast path knows: the generic decoder accepts or refuses it
    return decode_generic(schema_name, data)


# ---------------------------------------------------------------------------------------------------
# Earlier layouts, which logs written before a field was added still hold (schemas.PREVIOUS has their
# definitions; the reader picks the decoder by the schema a channel carries). The fields added since
# come back as NaN, "not computed".


def _peaks_before_confidence(b: bytes) -> TdoaPeaks:
    """TdoaPeaks as written before `confidence` and `presence` (header, tdoa, score, a, energy)."""
    try:
        stamp, _, o = _read_header(b)
        tdoa, o = _f64_seq(b, o)
        score, o = _f64_seq(b, o)
        o = _a8(o)
        a, energy = _D2.unpack_from(b, o)
        _done(b, o + 16)
        return TdoaPeaks(stamp=stamp, tdoa=tdoa, score=score, a=a, energy=energy)
    except _FAST_ERRORS as err:
        raise ValueError(f"not a valid TdoaPeaks message of the layout without confidence ({err!r})") from err


_PREVIOUS_FROM: dict[str, tuple[Callable[[bytes], Record], ...]] = {
    ROS_TYPE[TdoaPeaks]: (_peaks_before_confidence,),
}


def decode_previous(schema_name: str, version: int, data: bytes) -> Record:
    """The record of a CDR message in the earlier layout `version` (an index into
    schemas.PREVIOUS[schema_name]) of a type.

    Raises:
        ValueError: the bytes are not a valid message of that layout.
    """
    return _PREVIOUS_FROM[schema_name][version](data)


# ---------------------------------------------------------------------------------------------------
# Many messages of one layout at once (what `analyze` reads): the numbers straight into numpy columns.

Field = tuple[str, int, str, int]  # name, offset, dtype, count


def _seq_field(b: bytes, o: int, name: str, dtype: str, fields: list[Field]) -> int:
    """Append the elements of the sequence at o to `fields`; return the offset after it."""
    o = _a4(o)
    (n,) = _U32.unpack_from(b, o)
    if n == 0:
        fields.append((name, o + 4, dtype, 0))
        return o + 4
    size = np.dtype(dtype).itemsize
    start = _a8(o + 4) if size == 8 else o + 4
    fields.append((name, start, dtype, n))
    return start + size * n


def _layout(schema: str, b: bytes) -> list[Field]:
    """The numeric fields of the message b (offsets in b); raises _Mismatch for any other layout."""
    if schema == ROS_TYPE[CmdVel]:
        if b[:4] != _LE or len(b) != 52:
            raise _Mismatch
        return [("linear", 4, "<f8", 3), ("angular", 28, "<f8", 3)]
    if schema not in _COLUMN_TYPES:
        raise _Mismatch
    _, _, o = _read_header(b)
    fields: list[Field] = [("sec", 4, "<i4", 1), ("nanosec", 8, "<u4", 1)]
    if schema == ROS_TYPE[Odometry]:
        _, o = _string(b, o)
        o = _a8(o)
        fields += [("pose", o, "<f8", 7), ("pose_cov", o + 56, "<f8", 36)]
        fields += [("twist", o + 344, "<f8", 6), ("twist_cov", o + 392, "<f8", 36)]
        o += 85 * 8
    elif schema == ROS_TYPE[Pose2D]:
        o = _a8(o)
        fields.append(("pose", o, "<f8", 7))
        o += 56
    elif schema == ROS_TYPE[PoseArray2D]:
        o = _seq_field(b, o, "poses", "<f8", fields)
        name, start, dtype, n = fields[-1]
        fields[-1] = (name, start, dtype, 7 * n)  # each Pose is 7 float64 in a row
        o = start + 56 * n if n else o
    elif schema == ROS_TYPE[TdoaTrack]:
        for name, dtype in (("tdoa", "<f8"), ("measured", "u1"), ("desired", "<f8"), ("error", "<f8")):
            o = _seq_field(b, o, name, dtype, fields)
    elif schema == ROS_TYPE[TdoaPeaks]:
        o = _seq_field(b, o, "tdoa", "<f8", fields)
        o = _seq_field(b, o, "score", "<f8", fields)
        if fields[-1][3] != fields[-2][3]:
            raise _Mismatch  # the record refuses it: leave the error to the per-message path
        o = _a8(o)
        fields += [("a", o, "<f8", 1), ("energy", o + 8, "<f8", 1)]
        fields += [("confidence", o + 16, "<f8", 1), ("presence", o + 24, "<f8", 1)]
        o += 32
    _done(b, o)
    return fields


_COLUMN_TYPES = {ROS_TYPE[c] for c in (Odometry, Pose2D, PoseArray2D, TdoaTrack, TdoaPeaks)}


def decode_columns(schema_name: str, datas: list[bytes]) -> dict[str, np.ndarray] | None:
    """The numeric fields of many messages of one type, one (messages, count) array per field.

    Only when every message has the first one's layout byte for byte (same length, strings, sequence
    counts and padding; only the numbers differ), so that each would decode (generic decoder) to the
    same values: the arrays hold exactly those values. Otherwise None: decode them one by one.
    Fields: 'sec', 'nanosec' (the header stamp), then per type 'linear', 'angular' (Twist), 'pose'
    (x, y, z, qx, qy, qz, qw), 'poses' (7 per pose), 'tdoa', 'measured' (uint8 0/1), 'desired',
    'error', 'score', 'a', 'energy', 'confidence', 'presence'.
    """
    if not datas:
        return None
    try:
        fields = _layout(schema_name, datas[0])
        _FAST_FROM[schema_name](datas[0])  # the first message decodes (strings included)
    except _FAST_ERRORS:
        return None
    size = len(datas[0])
    if any(len(d) != size for d in datas):
        return None
    rows = np.frombuffer(b"".join(datas), np.uint8).reshape(len(datas), size)
    fixed = np.ones(size, bool)
    for _, off, dtype, n in fields:
        fixed[off : off + np.dtype(dtype).itemsize * n] = False
    if not (rows[:, fixed] == rows[0, fixed]).all():
        return None
    out = {name: rows[:, off : off + np.dtype(dtype).itemsize * n].copy().view(dtype) for name, off, dtype, n in fields}
    measured = out.get("measured")
    if measured is not None and measured.size and measured.max() > 1:
        return None
    return out


def yaw_of(q: np.ndarray) -> list[float]:
    """Heading (rad) of each quaternion row (x, y, z, w), computed as the per-message decoder does."""
    x, y, z, w = (q[:, i] for i in range(4))
    num, den = 2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)
    return [math.atan2(a, b) for a, b in zip(num.tolist(), den.tolist(), strict=True)]
