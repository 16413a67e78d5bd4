"""The topics soundservo writes (docs/design.md, "The log layer"): one table of names for every module.

Their ROS 2 types are in `soundservo.log.schemas` (from the shipped .msg files).
"""

from __future__ import annotations

__all__ = [
    "AUDIO",
    "CMD_VEL",
    "DISTANCE",
    "INIT",
    "ODOM",
    "PEAKS",
    "TF",
    "TRACK",
    "TRUTH_ROBOT",
    "TRUTH_SOURCES",
    "TRUTH_TDOA",
]

AUDIO = "/audio"
PEAKS = "/tdoa/peaks"
INIT = "/tdoa/init"
DISTANCE = "/distance"
TRACK = "/track"
CMD_VEL = "/cmd_vel"
ODOM = "/odom"
TF = "/tf"
TRUTH_ROBOT = "/sim/truth/robot"
TRUTH_SOURCES = "/sim/truth/sources"
TRUTH_TDOA = "/sim/truth/tdoa"
