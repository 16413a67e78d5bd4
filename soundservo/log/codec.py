"""CDR encoding of soundservo records: each record class maps to one ROS 2 type and back.

The CDR bytes are made by rosbags' serialiser from the shipped `.msg` definitions; this module only
converts between our frozen records (SI units, integer-nanosecond stamps, planar poses) and the ROS
message objects (Header stamps, quaternions, covariances).
"""

from __future__ import annotations

import math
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

__all__ = ["ROS_TYPE", "decode", "encode", "ros_type_of"]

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
    )


def _from_peaks(m: Any) -> TdoaPeaks:
    return TdoaPeaks(stamp=_ns(m.header.stamp), tdoa=m.tdoa, score=m.score, a=m.a, energy=m.energy)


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


def encode(record: Record) -> bytes:
    """CDR bytes (little endian, with the 4-byte encapsulation header) of a record."""
    if isinstance(record, Raw):
        return record.data
    name = ROS_TYPE[type(record)]
    return bytes(typestore().serialize_cdr(_TO[type(record)](record), name))


def decode(schema_name: str, data: bytes) -> Record:
    """The record of a CDR message of type `schema_name`; unknown types come back as `Raw`.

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
