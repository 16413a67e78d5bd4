"""The Foxglove layout shipped in data/foxglove-layout.json, built with foxglove-sdk's layout types.

    python -m soundservo.view.layout > data/foxglove-layout.json

Panels (left to right, top to bottom): the GCC-PHAT peaks of each window; the tracked, desired and
true TDOAs; the bearing they mean; /cmd_vel; a 3D view of /tf with the true robot and sources; the
path seen from above; a button that stops servo (with --view-stop). TDOAs are plotted in
microseconds; the bearing is beta = asin(tau / A) with A = d / c for the default pair
(d = 0.31 m, c = 343 m/s).
"""

from __future__ import annotations

from typing import Any

from soundservo.log.topics import CMD_VEL, ODOM, PEAKS, TF, TRACK, TRUTH_ROBOT, TRUTH_SOURCES, TRUTH_TDOA
from soundservo.view.server import STOP_TOPIC

__all__ = ["A_DEFAULT", "build_layout"]

A_DEFAULT = 0.31 / 343  # s: the default microphone pair's largest TDOA, d / c
_US = ".@mul(1000000)"
_SOURCES = 2  # series drawn per source-indexed field (the paper's experiments have one or two sources)
_COLOURS = ("#4e98e2", "#f5774d")


def _plot(fl: Any, title: str, series: list[Any], y_label: str, **config: Any) -> Any:
    cfg = fl.PlotConfig(paths=series, y_axis_label=y_label, show_legend=True, legend_display="top", **config)
    return fl.PlotPanel(title=title, config=cfg)


def _peaks(fl: Any) -> Any:
    series = [
        fl.PlotSeries(value=f"{PEAKS}.tdoa[{k}]{_US}", label=f"peak {k + 1}", show_line=False, line_size=1.0)
        for k in range(5)
    ]
    return _plot(fl, "GCC-PHAT peaks of each window (us, best first)", series, "tau (us)")


def _tdoas(fl: Any) -> Any:
    series = []
    for i in range(_SOURCES):
        colour = _COLOURS[i]
        series += [
            fl.PlotSeries(value=f"{TRACK}.tdoa[{i}]{_US}", label=f"tracked {i}", color=colour),
            fl.PlotSeries(value=f"{TRACK}.desired[{i}]{_US}", label=f"desired {i}", color=colour, line_style="dashed"),
            fl.PlotSeries(value=f"{TRUTH_TDOA}.tdoa[{i}]{_US}", label=f"true {i}", color=colour, line_style="dotted"),
        ]
    return _plot(fl, "Tracked, desired and true TDOA (us)", series, "tau (us)")


def _bearing(fl: Any) -> Any:
    to_deg = f".@div({A_DEFAULT:.12g}).@asin.@degrees"
    series = []
    for i in range(_SOURCES):
        colour = _COLOURS[i]
        series += [
            fl.PlotSeries(value=f"{TRACK}.tdoa[{i}]{to_deg}", label=f"tracked {i}", color=colour),
            fl.PlotSeries(
                value=f"{TRUTH_TDOA}.tdoa[{i}]{to_deg}", label=f"true {i}", color=colour, line_style="dotted"
            ),
        ]
    return _plot(fl, "Bearing beta = asin(tau / A) (deg, left > 0)", series, "beta (deg)")


def _cmd_vel(fl: Any) -> Any:
    series = [
        fl.PlotSeries(value=f"{CMD_VEL}.linear.x", label="u (m/s)"),
        fl.PlotSeries(value=f"{CMD_VEL}.angular.z", label="omega (rad/s)"),
    ]
    return _plot(fl, "/cmd_vel as the robot was sent it", series, "u (m/s), omega (rad/s)")


def _scene(fl: Any) -> Any:
    topics = {
        TF: fl.BaseRendererPoseTopicSettings(visible=True),
        ODOM: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#4e98e2"),
        TRUTH_ROBOT: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#9e9e9e"),
        TRUTH_SOURCES: fl.BaseRendererPosesTopicSettings(visible=True, type="axis", axis_scale=0.5),
    }
    cfg = fl.ThreeDeeConfig(fixed_frame="odom", follow_tf="odom", topics=topics)
    return fl.ThreeDeePanel(title="3D: /tf (odom -> base_link), true robot and sources", config=cfg)


def _path(fl: Any) -> Any:
    series = [
        fl.PlotSeries(value=f"{ODOM}.pose.pose.position.y", x_value_path=f"{ODOM}.pose.pose.position.x",
                      label="odometry"),
        fl.PlotSeries(value=f"{TRUTH_ROBOT}.pose.position.y", x_value_path=f"{TRUTH_ROBOT}.pose.position.x",
                      label="true robot", line_style="dotted"),
        fl.PlotSeries(value=f"{TRUTH_SOURCES}.poses[0].position.y", x_value_path=f"{TRUTH_SOURCES}.poses[0].position.x",
                      label="true source 0", show_line=False),
    ]  # fmt: skip
    return _plot(fl, "Path from above: y (m) against x (m)", series, "y (m)", x_axis_val="custom",
                 time_range="all", x_axis_label="x (m)", axis_scales_mode="lockedScales")  # fmt: skip


def _stop(fl: Any) -> Any:
    cfg = fl.PublishConfig(topic_name=STOP_TOPIC, datatype="std_msgs/msg/Empty", value="{}",
                           button_text="Stop the robot", button_color="#d32f2f",
                           button_tooltip="servo --view-stop: stops the robot as Ctrl-C does")  # fmt: skip
    return fl.PublishPanel(title="Stop (servo --view-stop)", config=cfg)


def build_layout() -> str:
    """The layout as JSON text."""
    import foxglove.layouts as fl

    def row(*panels: Any, proportions: tuple[float, ...] | None = None) -> Any:
        weights = proportions or (1.0,) * len(panels)
        items = [fl.SplitItem(proportion=w, content=p) for p, w in zip(panels, weights, strict=True)]
        return fl.SplitContainer(direction="row", items=items)

    top = row(_peaks(fl), _tdoas(fl), _bearing(fl))
    bottom = row(_cmd_vel(fl), _scene(fl), _path(fl), _stop(fl), proportions=(1.0, 1.0, 1.0, 0.35))
    content = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=top), fl.SplitItem(content=bottom)])
    return fl.Layout(content=content).to_json()


if __name__ == "__main__":
    import json

    print(json.dumps(json.loads(build_layout()), indent=2))
