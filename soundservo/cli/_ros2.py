"""The `--ros-*` options of `servo --robot ros2` and `sim --serve-ros2`, declared once."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from soundservo.robot.ros2_dds import TWIST_KINDS

__all__ = ["ros2_options", "ros2_robot_options"]

_HELP_TWIST = ("cmd_vel type: plain = geometry_msgs/msg/Twist, stamped = TwistStamped, frame base_link "
               "(ROS 2 Jazzy's diff_drive_controller) [plain].")  # fmt: skip


def ros2_options(*, rate: bool) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """--ros-namespace, --ros-twist (and --ros-rate for a controller) as `ros_namespace`, ... kwargs."""

    def wrap(f: Callable[..., Any]) -> Callable[..., Any]:
        if rate:
            f = click.option("--ros-rate", type=float, metavar="HZ",
                             help="--robot ros2: most commands per second on cmd_vel [20].")(f)  # fmt: skip
        f = click.option("--ros-twist", type=click.Choice(TWIST_KINDS), help=_HELP_TWIST)(f)
        namespace_help = "ROS 2 namespace of cmd_vel and odom (topics /NS/cmd_vel, /NS/odom) [none]."
        return click.option("--ros-namespace", metavar="NS", help=namespace_help)(f)

    return wrap


def ros2_robot_options(robot_kind: str, namespace: str | None, twist: str | None, rate: float | None) -> dict[str, Any]:
    """The `Ros2Robot.connect` options given; a UsageError when they are given for another robot."""
    given = {k: v for k, v in {"namespace": namespace, "twist": twist, "rate": rate}.items() if v is not None}
    if given and robot_kind != "ros2":
        raise click.UsageError("--ros-namespace, --ros-twist and --ros-rate need --robot ros2")
    return given
