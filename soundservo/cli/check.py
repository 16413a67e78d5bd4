"""`soundservo check`: the pre-flight of a rig: the sound card, the channel order, the robot."""

from __future__ import annotations

import contextlib
import logging
import math
import time
from typing import Any

import click

from soundservo.cli.options import SECONDS, config_option, input_log, overwrite_option, preset_option
from soundservo.errors import BadInput, RunFailure

__all__ = ["command"]

log = logging.getLogger("soundservo")
_TICK = 0.05  # s between two commands when no sound card paces the check


@click.command("check")
@input_log(required=False)
@click.option("--device", metavar="NAME|INDEX", help="Check this sound card (`soundservo devices`) instead of LOG.")
@click.option("--robot", "robot_spec", metavar="SPEC", help="Check this robot: a serial device or a pyserial URL.")
@click.option(
    "--move",
    is_flag=True,
    help="Let the robot make a small turn left and a small move forward (after a countdown, slowly).",
)
@click.option("-o", "--output", metavar="LOG", help="Write everything heard and done to this MCAP log.")
@click.option("--quiet-time", type=SECONDS, default=3.0, show_default=True, help="Seconds of background first.")
@click.option(
    "--prompt-time",
    type=SECONDS,
    default=4.0,
    show_default=True,
    help="Seconds to clap on the robot's left side.",
)
@click.option(
    "--countdown",
    type=click.FloatRange(0, 10),
    default=3.0,
    show_default=True,
    help="Seconds announced before the robot moves.",
)
@overwrite_option
@config_option
@preset_option
def command(input: str | None, device: str | None, robot_spec: str | None, move: bool, output: str | None,
            quiet_time: float, prompt_time: float, countdown: float, overwrite: bool, config_file: str | None,
            preset: str | None) -> None:  # fmt: skip
    """Check the rig before a first run; print one line per finding: ok, warning or fail, and the fix.

    The sound card (LOG, '-' for a stream, or --device): it opens at 48 kHz with the two channels of
    [capture] channels; per channel its level, clipping, DC offset and background noise floor; a dead
    channel or two identical ones; the pair's coherence on the background. Then the channel order:
    when told, clap a few times on the robot's LEFT side (a source on the left gives tau > 0). The robot
    (--robot): it connects, its identity, battery and motors; with --move, after a countdown, a 20 deg
    turn left and a 10 cm move forward at low speed, compared with its odometry, and the stop. Exit
    status 1 when a line fails.
    """
    from soundservo.cli.options import pipeline_config
    from soundservo.stages.check import CheckPlan, CheckStage

    if input is None and device is None and robot_spec is None:
        raise BadInput("nothing to check: give the rig's audio (LOG or --device) and/or --robot")
    if move and robot_spec is None:
        raise BadInput("--move needs --robot")
    config = pipeline_config(preset, config_file, {})
    plan = CheckPlan(quiet=quiet_time, prompt=prompt_time, move=move, countdown=countdown)
    if input is None and device is None:
        plan = CheckPlan(quiet=0.0, prompt=0.0, move=move, countdown=countdown)
    stage = CheckStage(plan, a=config.model.a, c=config.model.c)
    if robot_spec is not None:
        from soundservo.robot.base import robot_kind

        robot_kind(robot_spec)  # a bad spec is bad usage, before anything
    verdicts = _run(stage, input, device, robot_spec, output, overwrite, config)
    _print(verdicts)
    failed = [v for v in verdicts if v.status == "fail"]
    if failed:
        raise RunFailure(f"{len(failed)} of {len(verdicts)} checks failed: {', '.join(v.item for v in failed)}")


def _run(stage: Any, input: str | None, device: str | None, robot_spec: str | None, output: str | None,
         overwrite: bool, config: Any) -> list[Any]:  # fmt: skip
    from soundservo.cli._rig import LIVE_RATE, audio_messages, run_with_robot
    from soundservo.log.writer import LogWriter, stage_metadata
    from soundservo.robot.base import Limits
    from soundservo.stages.check import robot_verdicts

    with contextlib.ExitStack() as stack:
        messages = None
        if input is not None or device is not None:
            messages = stack.enter_context(audio_messages(input, device, rate=LIVE_RATE,
                                                          channels=config.capture.channels))  # fmt: skip
        writer = stack.enter_context(LogWriter(output, overwrite=overwrite, compress=False)) if output else None
        robot, robot_lines = None, []
        if robot_spec is not None:  # the limits clamped low: a check never moves fast
            robot, robot_lines = _connect(robot_spec, Limits(0.1, math.radians(20)), stack)
        write = writer.write if writer is not None else (lambda m: None)
        if writer is not None:
            writer.write_metadata(stage_metadata(stage.name, stage.parameters(), robot=robot_spec or "none"))
        if robot_spec is not None and robot is None:  # the connection failed: the sound is checked alone
            stage = type(stage)(type(stage.plan)(**{**stage.plan.__dict__, "move": False}), a=stage.a, c=stage.c)
        if messages is not None:
            run_with_robot(stage, messages, robot, write, on_progress=lambda m: _echo(stage))
            if not stage.done:
                raise RunFailure(f"{input or 'the device'}: the audio ended before the check was over")
        elif robot is not None:
            _run_clock(stage, robot, write)
        robot_part = robot_verdicts(**robot_lines) if robot_spec is not None else []
        heard = stage.verdicts()
        motion = [v for v in heard if v.item.startswith("robot:")]
        verdicts = [v for v in heard if v not in motion] + robot_part + motion
        if writer is not None:
            rows = [[v.item, v.status, v.value, v.fix] for v in verdicts]
            writer.write_metadata(stage_metadata(stage.name, {"verdicts": rows}))
    return verdicts


def _connect(spec: str, limits: Any, stack: contextlib.ExitStack) -> tuple[Any, dict[str, Any]]:
    """The robot (closed by `stack`) and its connection facts, or None and the error."""
    from soundservo.robot.base import open_robot

    try:
        robot = stack.enter_context(open_robot(spec, limits=limits))
    except RunFailure as err:
        return None, {"identity": None, "error": str(err), "battery": None, "motors": None}
    identity = getattr(robot, "identity", None)
    status = robot.status() if hasattr(robot, "status") else None
    text = type(robot).__name__
    if identity is not None:
        text = f"{identity.robot_class} {identity.subclass} {identity.name!r}"
    return robot, {"identity": text, "error": None, "battery": getattr(status, "battery", None),
                   "motors": getattr(status, "motors_enabled", None)}  # fmt: skip


def _run_clock(stage: Any, robot: Any, write: Any) -> None:
    """The robot's part alone: the plan on the wall clock, a command every _TICK s."""
    from soundservo.log.records import CmdVel, Message
    from soundservo.robot.drive import odometry_messages

    t0 = time.monotonic_ns()
    try:
        while not stage.done:
            now = time.monotonic_ns() - t0
            for out in stage.tick(now):
                sent = robot.command(out.record.u, out.record.omega, now) if isinstance(out.record, CmdVel) else None
                write(Message(out.topic, now, sent) if sent is not None else out)
            odom = robot.odometry()
            if odom is not None:
                stage.odometry(odom, now)
                for out in odometry_messages(odom, now):
                    write(out)
            _echo(stage)
            time.sleep(_TICK)
    finally:
        robot.stop()


def _echo(stage: Any) -> None:
    for text in stage.announcements:
        click.echo(f"Info: {text}", err=True)
    stage.announcements.clear()


def _print(verdicts: list[Any]) -> None:
    width = max(len(v.item) for v in verdicts) if verdicts else 10
    for v in verdicts:
        line = f"{v.item:<{width}}  {v.status:<7}  {v.value}"
        click.echo(line + (f"\n{'':<{width}}  {'':<7}  fix: {v.fix}" if v.fix else ""))
