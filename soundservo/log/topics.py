"""The topics soundservo writes, with their ROS 2 types (SPEC section 3): one table for every stage."""

from __future__ import annotations

__all__ = [
    "AUDIO",
    "CMD_VEL",
    "INIT",
    "ODOM",
    "PEAKS",
    "TF",
    "TOPICS",
    "TRACK",
    "TRUTH_ROBOT",
    "TRUTH_SOURCES",
    "TRUTH_TDOA",
]

AUDIO = "/audio"
PEAKS = "/tdoa/peaks"
INIT = "/tdoa/init"
TRACK = "/track"
CMD_VEL = "/cmd_vel"
ODOM = "/odom"
TF = "/tf"
TRUTH_ROBOT = "/sim/truth/robot"
TRUTH_SOURCES = "/sim/truth/sources"
TRUTH_TDOA = "/sim/truth/tdoa"

TOPICS: dict[str, str] = {
    AUDIO: "foxglove_msgs/msg/RawAudio",
    PEAKS: "soundservo_msgs/msg/TdoaPeaks",
    INIT: "soundservo_msgs/msg/TdoaInit",
    TRACK: "soundservo_msgs/msg/TdoaTrack",
    CMD_VEL: "geometry_msgs/msg/Twist",
    ODOM: "nav_msgs/msg/Odometry",
    TF: "tf2_msgs/msg/TFMessage",
    TRUTH_ROBOT: "geometry_msgs/msg/PoseStamped",
    TRUTH_SOURCES: "geometry_msgs/msg/PoseArray",
    TRUTH_TDOA: "soundservo_msgs/msg/TdoaTrack",
}
