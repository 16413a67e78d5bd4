"""`soundservo calibrate`: the microphones' spacing d and channel order (and D_x) from a turn in place."""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import click

from soundservo.cli.options import config_option, input_log, preset_option
from soundservo.errors import BadInput, RunFailure

__all__ = ["command", "rig_toml"]

log = logging.getLogger("soundservo")


@click.command("calibrate")
@input_log(required=False)
@click.option(
    "--robot",
    "robot_spec",
    required=True,
    metavar="SPEC",
    help="The robot that turns: a serial device (/dev/ttyUSB0) or a pyserial URL (socket://HOST:8101).",
)
@click.option("--device", metavar="NAME|INDEX", help="Listen on this sound card (`soundservo devices`) instead of LOG.")
@click.option(
    "-o",
    "--output",
    required=True,
    metavar="TOML",
    help="The rig file to write: a [model] table (and [capture] channels) for --config.",
)
@click.option("--log", "log_path", metavar="LOG", help="Also write what was heard and done to this MCAP log.")
@click.option("--overwrite", is_flag=True, help="Replace the output files if they exist.")
@click.option(
    "--turn",
    "turn_deg",
    type=click.FloatRange(180, 720),
    default=360.0,
    show_default=True,
    help="How far the robot turns in place (deg); 360 is best.",
)
@click.option(
    "--rate",
    "rate_deg",
    type=click.FloatRange(2, 45),
    default=20.0,
    show_default=True,
    help="How fast it turns (deg/s).",
)
@click.option(
    "--source-distance",
    type=click.FloatRange(0.3, 10),
    metavar="M",
    help="The loudspeaker's horizontal distance from the robot's axle (m): D_x is then fitted too.",
)
@click.option("--source-height", type=click.FloatRange(-3, 3), metavar="M",
              help="The loudspeaker's height above the microphones (m; needs --source-distance) "
                   "[0: at their height].")  # fmt: skip
@click.option(
    "--source-bearing",
    "bearing_deg",
    type=click.FloatRange(-180, 180),
    default=0.0,
    show_default=True,
    help="Where the loudspeaker is at the start, seen from the robot (deg, left positive).",
)
@config_option
@preset_option
def command(
    input: str | None,
    robot_spec: str,
    device: str | None,
    output: str,
    log_path: str | None,
    overwrite: bool,
    turn_deg: float,
    rate_deg: float,
    source_distance: float | None,
    source_height: float | None,
    bearing_deg: float,
    config_file: str | None,
    preset: str | None,
) -> None:
    """Turn the robot in place before a steady source and measure the microphone pair; write TOML.

    Put a loudspeaker playing white noise (speech is refused: too narrow a band to tell the direct sound
    from the floor's reflection) 1-3 m from the robot, at the microphones' height,
    in front of it (or say where with --source-bearing). The robot listens still for 2 s, TURNS IN
    PLACE through --turn degrees at --rate deg/s, stops, and the TDOAs of the turn are fitted against
    its odometry: tau(theta) = A sin(beta0 - theta), d = A c. A turn cannot tell a smaller d from a
    source above or below the microphones (it measures A cos(elevation)): give --source-height and
    --source-distance, or the source is assumed at their height. With --source-distance D_x is fitted
    from the turn's near-field curvature when the data support it. LOG is the rig's /audio ('-' = a
    stream, e.g. from `soundservo sim SCENARIO --serve-robot PORT -o -`); or --device. Refuses (exit 1,
    robot stopped, no file written) when no source is heard, the robot does not turn or the fit is poor.
    """
    from soundservo.cli.options import pipeline_config
    from soundservo.stages.calibrate import CalibrateStage, TurnPlan

    config = pipeline_config(preset, config_file, {})
    if source_height is not None and source_distance is None:
        raise BadInput("--source-height needs --source-distance (the elevation is their ratio)")
    _check_target(output, overwrite)
    if log_path is not None:
        _check_target(log_path, overwrite)
    stage = CalibrateStage(
        TurnPlan(turn=math.radians(turn_deg), rate=math.radians(rate_deg)),
        c=config.model.c, d=config.model.d, d_x=config.model.d_x, distance=source_distance,
        dz=source_height or 0.0, stated_bearing=math.radians(bearing_deg),
    )  # fmt: skip
    fit = _run(stage, input, device, robot_spec, log_path, overwrite, config, rate_deg)
    text = rig_toml(fit, config, source_distance=source_distance, source_height=source_height, turn_deg=turn_deg)
    _write_atomic(output, text)
    _report(fit, output, config, source_distance, source_height)


def _check_target(path: str, overwrite: bool) -> None:
    p = Path(path)
    if path == "-":
        raise BadInput("-o: calibrate writes a TOML file, not a stream")
    if p.is_dir():
        raise BadInput(f"{path}: is a directory")
    if p.exists() and not overwrite:
        raise BadInput(f"{path}: exists (use --overwrite to replace it)")
    if not p.parent.exists():
        raise BadInput(f"{path}: no such folder {p.parent}")


def _run(stage: Any, input: str | None, device: str | None, robot_spec: str, log_path: str | None,
         overwrite: bool, config: Any, rate_deg: float) -> Any:  # fmt: skip
    """Listen, turn, stop, fit; the robot is closed (stopped) and the log closed on every path."""
    import contextlib

    from soundservo.cli._rig import LIVE_RATE, audio_messages, run_with_robot
    from soundservo.log.writer import LogWriter, stage_metadata
    from soundservo.robot.base import Limits, open_robot, robot_kind

    if robot_kind(robot_spec) != "serial":
        raise BadInput(f"--robot {robot_spec}: calibrate needs a real robot or the sim's served one (a device or URL)")
    limits = Limits(0.1, math.radians(rate_deg) * 1.2)  # only the turn: anything faster is refused on the wire
    with contextlib.ExitStack() as stack:
        messages = stack.enter_context(audio_messages(input, device, rate=LIVE_RATE, channels=config.capture.channels))
        robot = stack.enter_context(open_robot(robot_spec, limits=limits))
        writer = stack.enter_context(LogWriter(log_path, overwrite=overwrite)) if log_path else None
        if writer is not None:
            writer.write_metadata(stage_metadata(stage.name, stage.parameters(), robot=robot_spec))
        log.warning("calibrate: 2 s still, then the robot TURNS IN PLACE %.0f deg at %.0f deg/s",
                    math.degrees(stage.plan.turn), math.degrees(stage.plan.rate))  # fmt: skip
        count = run_with_robot(stage, messages, robot, writer.write if writer is not None else (lambda m: None))
        if not stage.done:
            where = input if input is not None else f"device {device}"
            raise RunFailure(f"{where}: the audio ended during the {stage.phase} ({count} /audio messages); "
                             "robot stopped")  # fmt: skip
        try:
            fit = stage.fit()
        finally:
            if writer is not None:
                _, tau = stage.samples()
                writer.write_metadata(stage_metadata(stage.name, {"windows": len(tau)}, robot=robot_spec))
        if writer is not None:
            writer.write_metadata(stage_metadata(stage.name, _fit_dict(fit)))
    return fit


def _fit_dict(fit: Any) -> dict[str, Any]:
    import dataclasses

    return {k: (bool(v) if isinstance(v, bool) else v) for k, v in dataclasses.asdict(fit).items()}


def rig_toml(fit: Any, config: Any, *, source_distance: float | None, source_height: float | None,
             turn_deg: float) -> str:  # fmt: skip
    """The rig file: a `[model]` table (d; D_x when estimated) and `[capture] channels`, with comments."""
    c = config.model.c
    if source_distance is None:
        where = "the source assumed at the microphones' height (a turn measures A cos(elevation))"
    else:
        where = f"the source {source_distance:g} m away, {source_height or 0.0:g} m above the microphones"
    lines = [
        f"# soundservo calibrate: a {turn_deg:g} deg turn in place, {fit.inliers} of {fit.windows} windows on the",
        f"# source's curve, residual {fit.residual * 1e6:.1f} us; {where}.",
        f"# The source was at {math.degrees(fit.bearing):.1f} deg (from the axle, at the start of the turn).",
        "# Use it with: soundservo servo ... --config THIS_FILE",
        "[model]",
        f"d = {fit.d:.4f}  # m, +- {fit.d_sigma:.4f} (1 sigma); A = d / c = {fit.d / c * 1e6:.1f} us at c = {c:g} m/s",
    ]
    if fit.d_x is not None:
        lines.append(f"d_x = {fit.d_x:.3f}  # m, +- {fit.d_x_sigma:.3f}, from the turn's near-field curvature")
    else:
        lines.append(f"# d_x not estimated ({_why_no_d_x(fit)}): the configuration's {config.model.d_x:g} m stands")
    channels = tuple(config.capture.channels)
    if fit.swapped:
        channels = channels[::-1]
    if fit.swapped or channels != (0, 1):
        note = "the pair was swapped: the left microphone is on input" if fit.swapped else "as given:"
        lines += ["[capture]", f"channels = [{channels[0]}, {channels[1]}]  # {note} {channels[0]}"]
    return "\n".join(lines) + "\n"


def _why_no_d_x(fit: Any) -> str:
    if not fit.exact:
        return "give --source-distance"
    return fit.d_x_why or "the turn did not pin it down"


def _write_atomic(path: str, text: str) -> None:
    tmp = f"{path}.{os.getpid()}.part"
    Path(tmp).write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _report(fit: Any, output: str, config: Any, source_distance: float | None, source_height: float | None) -> None:
    order = "SWAPPED (channel 0 is the right microphone)" if fit.swapped else "right (channel 0 = left)"
    click.echo(f"d        {fit.d * 100:.2f} cm +- {fit.d_sigma * 100:.2f} (A = {fit.a * 1e6:.1f} us)")
    click.echo(f"channels {order}")
    if fit.d_x is not None:
        click.echo(f"D_x      {fit.d_x * 100:.1f} cm +- {fit.d_x_sigma * 100:.1f}")
    else:
        click.echo(f"D_x      not estimated ({_why_no_d_x(fit)}); {config.model.d_x:g} m kept")
    click.echo(f"source   {math.degrees(fit.bearing):.1f} deg at the start; residual {fit.residual * 1e6:.1f} us, "
               f"{fit.inliers}/{fit.windows} windows")  # fmt: skip
    if source_distance is None:
        log.info("the source was assumed at the microphones' height: one 0.3 m above them at 1.5 m makes d 2 %% small")
    click.echo(f"wrote {output}")
