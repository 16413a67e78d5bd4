"""`soundservo servo`: close the loop: peaks in, tracker and control law, commands to a robot."""

from __future__ import annotations

import logging
import time
from contextlib import closing
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import click

from soundservo.cli._ros2 import ros2_options, ros2_robot_options
from soundservo.cli.goals import check_source_count, desired_options, load_init, resolve_desired
from soundservo.cli.options import SECONDS, field_option, input_log, pipeline_config, pipeline_options, stage_options
from soundservo.cli.view import open_view, view_options
from soundservo.errors import RunFailure

if TYPE_CHECKING:
    from soundservo.pipeline import PipelineConfig
    from soundservo.stages.servo import ServoStage

__all__ = ["command"]

log = logging.getLogger("soundservo")


@click.command("servo")
@input_log()
@click.option(
    "--robot",
    "robot_spec",
    required=True,
    metavar="SPEC",
    help="sim (kinematic unicycle), none (log only), a serial device (/dev/ttyUSB0), a pyserial URL "
    "(socket://HOST:8101) or ros2 (any ROS 2 robot: cmd_vel and odom over DDS, ROS_DOMAIN_ID).",
)
@click.option(
    "--init",
    "init_log",
    metavar="LOG",
    help="Initial TDOAs: the /tdoa/init of this log (init-cluster). Default: cluster the first windows.",
)
@desired_options
@click.option(
    "--keep-zero", is_flag=True, help="Without --init: accept a source at tau = 0 (straight ahead) when initialising."
)
@field_option("init_cluster", "sources", help="K, the number of sources to servo (one --desired value each).")
@field_option(
    "init_cluster",
    "turn",
    help="Without --init, two or more sources: after its still windows the first step turns the robot in "
    "place to +TURN, -TURN and back (deg, over init_cluster.turn_windows, 8 s), its heading read from the "
    "robot's odometry; 0 = the robot stays still (the paper).",
)
@field_option("servo", "max_u", help="Largest |u| (m/s).")
@field_option("servo", "max_omega", help="Largest |omega| (rad/s, as in [servo] max_omega; 45 deg/s = 0.785).")
@field_option("servo", "stop_error")
@click.option("--duration", type=SECONDS, help="Stop after this many seconds of input [never].")
@click.option("--realtime/--no-realtime", default=None, help="Pace a file at its log times [on for serial robots].")
@click.option("--baud", type=int, help="Serial baud rate [9600].")
@click.option("--retries", type=int, help="Handshake attempts before giving up [5].")
@click.option("--sync-timeout", type=float, help="Seconds to wait for each handshake reply [1].")
@click.option("--connect-timeout", type=float,
              help="Seconds to retry a robot URL that refuses, or to wait for ROS 2 odometry [10].")  # fmt: skip
@ros2_options(rate=True)
@click.option(
    "--distance-desired",
    type=float,
    metavar="DB",
    help="Also stop at a distance: the goal's /distance feature (dB); needs `soundservo distance` in the chain.",
)
@click.option(
    "--distance-from",
    metavar="LOG",
    help="The goal's /distance feature: the median of the /distance of a log recorded at the goal.",
)
@view_options(stop=True)
@stage_options
def command(
    input: str,
    robot_spec: str,
    init_log: str | None,
    desired: tuple[float, ...] | None,
    desired_bearing: tuple[float, ...] | None,
    desired_from: str | None,
    keep_zero: bool,
    duration: float | None,
    realtime: bool | None,
    baud: int | None,
    retries: int | None,
    sync_timeout: float | None,
    connect_timeout: float | None,
    ros_namespace: str | None,
    ros_twist: str | None,
    ros_rate: float | None,
    distance_desired: float | None,
    distance_from: str | None,
    preset: str | None,
    config_file: str | None,
    output: str,
    overwrite: bool,
    passthrough: bool,
    view: Any,
    view_wait: bool,
    view_stop: bool,
    **options: Any,
) -> None:
    """Drive the robot until the tracked TDOAs of LOG's /tdoa/peaks reach their desired values.

    Writes /track, /cmd_vel, /odom, /tf (and /tdoa/init when it initialises itself), and passes
    its input through. Without --init it first finds the sources (init-cluster's first step) with the
    robot still; with two or more sources the robot then TURNS IN PLACE by --turn degrees each way
    and back before it starts to servo (the default; --turn 0 keeps it still). Every exit path stops
    the robot (VEL 0, RVEL 0, ENABLE 0, CLOSE); the driver
    also stops it when no command came for 0.5 s.
    """
    from soundservo.cli.runner import open_output

    goal = (desired, desired_bearing, desired_from)
    config = _config(options, preset, config_file, goal, keep_zero=keep_zero, init_log=init_log)
    config = _distance_goal(config, distance_desired, distance_from)
    stage = _stage(config, init_log)
    given = {"baud": baud, "retries": retries, "sync_timeout": sync_timeout, "connect_timeout": connect_timeout}
    robot_options = _robot_options(robot_spec, given, (ros_namespace, ros_twist, ros_rate))
    pace = realtime if realtime is not None else robot_spec not in ("sim", "none")
    # the output is checked and opened before the robot is connected (a refused output never enables
    # a robot), and the robot closes (stops) before the log does; one that never connects leaves no file
    with open_view(
        open_output(output, overwrite=overwrite, audio=passthrough), view, command="servo", wait=view_wait,
        stop=view_stop,
    ) as writer:  # fmt: skip
        run = _Run(input, robot_spec, pace=pace and input != "-", duration=duration, passthrough=passthrough)
        _drive(stage, config, writer, run, robot_options)
        _report(stage)


def _config(
    options: dict[str, Any],
    preset: str | None,
    config_file: str | None,
    goal: tuple[tuple[float, ...] | None, tuple[float, ...] | None, str | None],
    *,
    keep_zero: bool,
    init_log: str | None,
) -> PipelineConfig:
    """The run's config: the layers, then the goal (--desired, --desired-bearing or --desired-from, as
    `goal`) and as many sources as desired values, checked against --sources and --init."""
    desired, desired_bearing, desired_from = goal
    tables = pipeline_options(options)
    if keep_zero:
        tables.setdefault("init_cluster", {})["zero"] = "keep"
    config = pipeline_config(preset, config_file, tables)
    tau_star = resolve_desired(desired, desired_bearing, desired_from, a=config.model.a)
    if desired_from is None:  # a --desired-from log gives its own sources
        check_source_count(tau_star, config.servo.desired, options.get("init_cluster__sources"), init_log)
    if tau_star is not None:
        config = config.replace("servo", desired=tau_star)
    return config.replace("init_cluster", sources=len(config.servo.desired))


def _stage(config: PipelineConfig, init_log: str | None) -> ServoStage:
    """The servo stage of `config`, from the --init log or its own first step (said before it starts)."""
    from soundservo.stages.servo import ServoStage

    init = load_init(init_log) if init_log else None
    distance = config.distance if config.distance.servo else None
    stage = ServoStage(config.servo, config.track, init=init, init_config=config.init_cluster, distance=distance)
    _announce_first_step(stage, config.tdoa.frames * config.tdoa.frame_length)
    return stage


def _robot_options(
    robot_spec: str, given: dict[str, Any], ros: tuple[str | None, str | None, float | None]
) -> dict[str, Any]:
    """The robot's connection options that were given (`given`: the driver's; `ros`: namespace, twist
    and rate, refused for a robot that is not ROS 2)."""
    from soundservo.robot.base import robot_kind

    robot_options = {k: v for k, v in given.items() if v is not None}
    return robot_options | ros2_robot_options(robot_kind(robot_spec), *ros)


@dataclass(frozen=True)
class _Run:
    """How the stage runs: its input log, the robot, pacing at log times, --duration, pass-through."""

    input: str
    robot_spec: str
    pace: bool
    duration: float | None
    passthrough: bool


def _drive(stage: ServoStage, config: PipelineConfig, writer: Any, run: _Run, robot_options: dict[str, Any]) -> None:
    """Connect the robot, run the stage on the input into `writer`, and stop the robot (before the log
    closes); a run cut upstream or a robot lost on the way is a RunFailure, with the log kept."""
    from soundservo.cli.runner import run_stage_on_logs, stage_metadata
    from soundservo.robot.base import Limits, open_robot

    robot = open_robot(run.robot_spec, limits=Limits(config.servo.max_u, config.servo.max_omega), **robot_options)
    with closing(robot), robot:
        hook = _RobotHook(stage, robot, pace=run.pace, duration=run.duration)
        params = {**stage.parameters(), **config.parameters("distance")}
        meta = stage_metadata(stage.name, params, robot=type(robot).__name__)
        report = run_stage_on_logs(stage, run.input, writer, passthrough=run.passthrough, metadata=meta, hook=hook)
        if report.truncated:
            raise RunFailure(f"{run.input}: input {report.problem} (upstream stage gone?); robot stopped")
        lost = getattr(robot, "lost", None)  # lost after the last command: the run did not end well
        if lost:
            raise RunFailure(f"robot {run.robot_spec}: the link was lost during the run ({lost}); log kept")


def _announce_first_step(stage: Any, period: float) -> None:
    """Say what the first step will do with the robot (it moves when it turns); `period`: one window (s)."""
    c = stage.init_config
    if stage.init is not None:
        return
    still = c.still_count * period
    if c.turning:  # the robot moves without a goal to move to: said by default, not only with -v
        log.warning("first step: %.1f s with the robot still, then %.1f s turning in place +-%g deg and back "
                    "(init_cluster.turn = 0: still)", still, c.turn_windows * period, c.turn)  # fmt: skip
    else:
        log.info("first step: %.1f s with the robot still", still)


def _distance_goal(config: Any, desired: float | None, from_log: str | None) -> Any:
    """The distance task's goal s* (dB) from --distance-desired or --distance-from LOG (turns it on)."""
    import numpy as np

    from soundservo.errors import BadInput
    from soundservo.log import topics
    from soundservo.log.reader import LogReader

    if desired is not None and from_log is not None:
        raise click.UsageError("give only one of --distance-desired, --distance-from")
    if from_log is not None:
        with LogReader(from_log, topics={topics.DISTANCE}) as reader:
            values = [m.record.value for m in reader if np.isfinite(m.record.value)]
        if not values:
            raise BadInput(f"{from_log}: no /distance values; make them with `soundservo distance`")
        desired = float(np.median(values))
    if desired is None:
        return config
    if not np.isfinite(desired):
        raise BadInput(f"--distance-desired: must be a finite number (dB), got {desired}")
    return config.replace("distance", servo=True, desired=desired)


class _RobotHook:
    """Paces a file at its log times, stops after `duration`, sends commands, logs odometry."""

    def __init__(self, stage: Any, robot: Any, *, pace: bool, duration: float | None) -> None:
        self.stage, self.robot, self.pace, self.duration = stage, robot, pace, duration
        self._t0: tuple[int, float] | None = None

    def before(self, msg: Any) -> bool:
        self._t0 = self._t0 or (msg.log_time, time.monotonic())
        elapsed = (msg.log_time - self._t0[0]) * 1e-9
        if self.duration is not None and elapsed > self.duration:
            return False
        if self.pace:  # a robot cannot be commanded faster than time passes
            time.sleep(max(0.0, self._t0[1] + elapsed - time.monotonic()))
        return True

    def after(self, msg: Any, outputs: list[Any]) -> list[Any]:
        from soundservo.log.records import Audio, CmdVel
        from soundservo.robot.drive import as_logged, odometry_messages, send_commands

        if isinstance(msg.record, Audio):  # the first step's listening: nothing to send, no odometry
            return outputs
        sent = send_commands(outputs, self.robot)
        for out in sent:  # the prediction uses what the robot got, and the log says so
            if isinstance(out.record, CmdVel):
                self.stage.applied(out.record)
        odom = self.robot.odometry()
        if odom is not None:
            self.stage.odometry(as_logged(odom))  # the first step's turn reads its heading as the log has it
        return [*sent, *odometry_messages(odom, msg.log_time)]

    def done(self) -> bool:
        return bool(self.stage.done)


def _report(stage: Any) -> None:
    if stage.done:
        log.info("goal reached after %d windows", stage.windows)
    if stage.tracker is not None and stage.tracker.lost.any():
        log.warning("source(s) %s lost at the end of the run", list(stage.tracker.lost.nonzero()[0]))
