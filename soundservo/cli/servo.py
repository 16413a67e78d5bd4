"""`soundservo servo`: close the loop: peaks in, tracker and control law, commands to a robot."""

from __future__ import annotations

import logging
import math
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import click

from soundservo.cli.goals import desired_options, load_init, pair_a, resolve_desired
from soundservo.cli.options import (
    config_layers,
    input_log,
    stage_options,
)
from soundservo.cli.view import open_view, view_options
from soundservo.errors import RunFailure

__all__ = ["command"]

log = logging.getLogger("soundservo")


@click.command("servo")
@input_log()
@click.option(
    "--robot",
    "robot_spec",
    required=True,
    metavar="SPEC",
    help="sim (kinematic unicycle), none (log only), a serial device (/dev/ttyUSB0) or a pyserial URL (socket://HOST:8101).",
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
@click.option("--l-hat", type=float, help="Assumed source range l_hat (m) [1].")
@click.option("--d-x", type=float, help="Microphone midpoint ahead of the drive axle D_x (m) [0.1].")
@click.option(
    "--inputs",
    type=click.Choice(["auto", "omega", "u-omega"]),
    help="Inputs driven [auto: omega for one source, u-omega for more].",
)
@click.option(
    "--gain",
    type=click.Choice(["paper", "adaptive", "constant"]),
    help="Gain: paper 5 exp(-4000 x), ViSP adaptive, constant [paper].",
)
@click.option("--integral-gain", type=float, help="Integral term k_i (1/s^2) [0: off].")
@click.option("--max-u", type=float, help="Largest |u| (m/s) [0.3].")
@click.option("--max-omega", type=float, help="Largest |omega| (deg/s) [45]; in --config [servo] max_omega is rad/s.")
@click.option("--stop-error", type=float, help="Stop when ||e||_inf stays below this (s) for 1 s [never].")
@click.option("--duration", type=float, help="Stop after this many seconds of input [never].")
@click.option("--realtime/--no-realtime", default=None, help="Pace a file at its log times [on for serial robots].")
@click.option("--baud", type=int, help="Serial baud rate [9600].")
@click.option("--retries", type=int, help="Handshake attempts before giving up [5].")
@click.option("--sync-timeout", type=float, help="Seconds to wait for each handshake reply [1].")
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
    max_omega: float | None,
    duration: float | None,
    realtime: bool | None,
    baud: int | None,
    retries: int | None,
    sync_timeout: float | None,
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
    its input through. Every exit path stops the robot (VEL 0, RVEL 0, ENABLE 0, CLOSE); the driver
    also stops it when no command came for 0.5 s.
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs, stage_metadata
    from soundservo.config import build_config
    from soundservo.robot.base import Limits, open_robot
    from soundservo.stages.init_cluster import InitClusterConfig
    from soundservo.stages.servo import ServoConfig, ServoStage
    from soundservo.stages.track import TrackerConfig

    tau_star = resolve_desired(desired, desired_bearing, desired_from, a=pair_a(config_file))
    servo_opts = {**options, "desired": tau_star, "max_omega": None if max_omega is None else math.radians(max_omega)}
    config = build_config(ServoConfig, *config_layers(config_file, "servo", servo_opts))
    tracker = build_config(
        TrackerConfig, *config_layers(config_file, "track", {"l_hat": config.l_hat, "d_x": config.d_x})
    )
    zero = {"zero": "keep" if keep_zero else None}
    init_config = build_config(
        InitClusterConfig,
        ("servo", {"sources": len(config.desired)}),
        *config_layers(config_file, "init_cluster", zero),
    )
    stage = ServoStage(config, tracker, init=load_init(init_log) if init_log else None, init_config=init_config)
    given = {"baud": baud, "retries": retries, "sync_timeout": sync_timeout}
    robot_options = {k: v for k, v in given.items() if v is not None}
    pace = realtime if realtime is not None else robot_spec not in ("sim", "none")
    out = open_view(open_output(output, overwrite=overwrite), view, command="servo", wait=view_wait, stop=view_stop)
    with out as writer, _terminate_on_sigterm():
        robot = open_robot(robot_spec, limits=Limits(config.max_u, config.max_omega), **robot_options)
        with robot:
            hook = _RobotHook(stage, robot, pace=pace and input != "-", duration=duration)
            meta = stage_metadata(stage.name, stage.parameters(), robot=type(robot).__name__)
            report = run_stage_on_logs(stage, input, writer, passthrough=passthrough, metadata=meta, hook=hook)
            if report.truncated:
                raise RunFailure(f"{input}: input {report.problem} (upstream stage gone?); robot stopped")
        _report(stage)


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
        from soundservo.log.records import CmdVel
        from soundservo.robot.drive import odometry_messages, send_commands

        sent = send_commands(outputs, self.robot)
        for out in sent:  # the prediction uses what the robot got, and the log says so
            if isinstance(out.record, CmdVel):
                self.stage.applied(out.record)
        return [*sent, *odometry_messages(self.robot.odometry(), msg.log_time)]

    def done(self) -> bool:
        return bool(self.stage.done)


def _report(stage: Any) -> None:
    if stage.done:
        log.info("goal reached after %d windows", stage.windows)
    if stage.tracker is not None and stage.tracker.lost.any():
        log.warning("source(s) %s lost at the end of the run", list(stage.tracker.lost.nonzero()[0]))


class Terminated(RunFailure):
    """SIGTERM arrived: the run stops like after an error (robot stopped, log closed, exit 1)."""


@contextmanager
def _terminate_on_sigterm() -> Iterator[None]:
    def handler(signum: int, frame: object) -> None:
        raise Terminated("terminated by SIGTERM; robot stopped, log closed")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
