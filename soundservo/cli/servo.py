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

from soundservo.cli.options import (
    config_layers,
    config_option,
    input_log,
    output_log,
    overwrite_option,
    passthrough_option,
)
from soundservo.errors import BadInput, RunFailure

__all__ = ["command"]

log = logging.getLogger("soundservo")


def _floats(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        return tuple(float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {value!r}") from None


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
@click.option(
    "--desired", callback=_floats, metavar="S[,S]", help="Desired TDOAs tau* (s), one per source, in label order [0]."
)
@click.option(
    "--desired-bearing",
    callback=_floats,
    metavar="DEG[,DEG]",
    help="Desired bearings (deg, left > 0); tau* = A sin(bearing).",
)
@click.option(
    "--desired-from", metavar="LOG", help="Desired TDOAs from the /tdoa/init of a log made with init-cluster --desired."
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
@click.option("--max-omega", type=float, help="Largest |omega| (deg/s) [45].")
@click.option("--stop-error", type=float, help="Stop when ||e||_inf stays below this (s) for 1 s [never].")
@click.option("--duration", type=float, help="Stop after this many seconds of input [never].")
@click.option("--realtime/--no-realtime", default=None, help="Pace a file at its log times [on for serial robots].")
@click.option("--baud", type=int, help="Serial baud rate [9600].")
@click.option("--retries", type=int, help="Handshake attempts before giving up [5].")
@click.option("--sync-timeout", type=float, help="Seconds to wait for each handshake reply [1].")
@config_option
@output_log
@overwrite_option
@passthrough_option
def command(
    input: str,
    robot_spec: str,
    init_log: str | None,
    desired: tuple[float, ...] | None,
    desired_bearing: tuple[float, ...] | None,
    desired_from: str | None,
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
    **options: Any,
) -> None:
    """Drive the robot until the tracked TDOAs of LOG's /tdoa/peaks reach their desired values.

    Writes /track, /cmd_vel, /odom, /tf (and /tdoa/init when it initialises itself), and passes
    its input through. Every exit path stops the robot (VEL 0, RVEL 0, ENABLE 0, CLOSE); the driver
    also stops it when no command came for 0.5 s.
    """
    from soundservo.cli.runner import open_output
    from soundservo.cli.track import load_init, resolve_desired
    from soundservo.config import build_config
    from soundservo.robot.base import Limits, open_robot
    from soundservo.stages.servo import ServoConfig, ServoStage
    from soundservo.stages.track import TrackerConfig

    tau_star = resolve_desired(desired, desired_bearing, desired_from)
    servo_opts = {**options, "desired": tau_star, "max_omega": None if max_omega is None else math.radians(max_omega)}
    config = build_config(ServoConfig, *config_layers(config_file, "servo", servo_opts))
    tracker = build_config(
        TrackerConfig, *config_layers(config_file, "track", {"l_hat": config.l_hat, "d_x": config.d_x})
    )
    stage = ServoStage(config, tracker, init=load_init(init_log) if init_log else None)
    given = {"baud": baud, "retries": retries, "sync_timeout": sync_timeout}
    robot_options = {k: v for k, v in given.items() if v is not None}
    pace = realtime if realtime is not None else robot_spec not in ("sim", "none")
    with open_output(output, overwrite=overwrite) as writer, _terminate_on_sigterm():
        robot = open_robot(robot_spec, limits=Limits(config.max_u, config.max_omega), **robot_options)
        with robot:
            _run(stage, robot, input, writer, passthrough=passthrough, pace=pace and input != "-", duration=duration)
        _report(stage)


def _run(
    stage: Any, robot: Any, source: str, writer: Any, *, passthrough: bool, pace: bool, duration: float | None
) -> None:
    from soundservo.cli.runner import stage_metadata
    from soundservo.log.reader import LogReader
    from soundservo.log.records import Message, Raw
    from soundservo.robot.drive import odometry_messages, send_commands

    writer.write_metadata(stage_metadata(stage.name, stage.parameters(), robot=str(type(robot).__name__)))
    reader = LogReader(source, on_metadata=lambda name, values: writer.write_metadata(values, name=name))
    t0: tuple[int, float] | None = None
    with reader:
        for entry in reader.entries():
            msg = entry.message if entry.topic in stage.topics else None  # a bad message is not copied
            if passthrough:
                writer.write(
                    Message(entry.topic, entry.log_time, Raw(entry.schema_name, entry.data)),
                    schema_data=entry.schema_data,
                )
            if msg is None:
                continue
            t0 = t0 or (entry.log_time, time.monotonic())
            if duration is not None and (entry.log_time - t0[0]) * 1e-9 > duration:
                break
            if pace:
                time.sleep(max(0.0, t0[1] + (entry.log_time - t0[0]) * 1e-9 - time.monotonic()))
            outputs = stage.process(msg)
            send_commands(outputs, robot)
            for msg in [*outputs, *odometry_messages(robot.odometry(), entry.log_time)]:
                writer.write(msg)
            if stage.done:
                break
    if stage.windows == 0:
        raise BadInput(f"{reader.name}: no /tdoa/peaks messages")
    if reader.truncated:
        raise RunFailure(f"{reader.name}: input {reader.problem} (upstream stage gone?); robot stopped")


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
