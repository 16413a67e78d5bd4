"""Carry a stage's velocity commands to a robot and bring its odometry back as messages."""

from __future__ import annotations

from soundservo.log import topics
from soundservo.log.codec import decode, encode, ros_type_of
from soundservo.log.records import CmdVel, Message, Odometry, Transform2D
from soundservo.robot.base import Robot

__all__ = ["ODOM_TOPIC", "TF_TOPIC", "as_logged", "odometry_messages", "send_commands"]

ODOM_TOPIC, TF_TOPIC = topics.ODOM, topics.TF


def send_commands(outputs: list[Message], robot: Robot) -> list[Message]:
    """Send every `CmdVel` among `outputs` to `robot`; return `outputs` with each `CmdVel` replaced
    by what the robot was actually sent (clamped to its own limits, rounded to its units)."""
    return [_send(msg, robot) if isinstance(msg.record, CmdVel) else msg for msg in outputs]


def _send(msg: Message, robot: Robot) -> Message:
    cmd = msg.record
    assert isinstance(cmd, CmdVel)
    return Message(msg.topic, msg.log_time, robot.command(cmd.u, cmd.omega, msg.log_time))


def odometry_messages(odom: Odometry | None, log_time: int) -> list[Message]:
    """`/odom` and `/tf` (odom -> base_link) for the robot's latest odometry, at `log_time`."""
    if odom is None:
        return []
    tf = Transform2D(odom.stamp, odom.x, odom.y, odom.theta, odom.frame_id, odom.child_frame_id)
    return [Message(ODOM_TOPIC, log_time, odom), Message(TF_TOPIC, log_time, tf)]


def as_logged(odom: Odometry) -> Odometry:
    """`odom` as a reader of the log gets it back: the heading through the quaternion /odom stores.

    The live stages are fed this, not the robot's own value, so that a replay of the log (init-cluster
    on a servo log) computes with the same bits: yaw(quaternion(theta)) is not always theta to the last bit.
    """
    return decode(ros_type_of(odom), encode(odom))  # type: ignore[return-value]
