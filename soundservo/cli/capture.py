"""`soundservo capture`: audio from a sound file or a sound card into `/audio` messages."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import click

from soundservo.cli.options import (
    SECONDS,
    config_option,
    field_option,
    output_log,
    overwrite_option,
    pipeline_config,
    pipeline_options,
    preset_option,
)
from soundservo.cli.runner import open_output, stage_metadata
from soundservo.cli.view import open_view, view_options
from soundservo.errors import BadInput
from soundservo.log.writer import LogWriter
from soundservo.stages.capture import MIN_RATE, CaptureConfig, CaptureStage

__all__ = ["command"]

log = logging.getLogger("soundservo")
_BLOCK = 1 << 16  # samples read from a file at a time


def _channels(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        left, right = (int(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected two channel indices L,R such as 0,1; got {value!r}") from None
    return left, right


@click.command("capture")
@click.option("--wav", "wav", metavar="FILE", help="Read a sound file (WAV, FLAC, OGG; any rate, >= 2 channels).")
@click.option("--device", metavar="NAME|INDEX", help="Capture live from a sound card (see `soundservo devices`).")
@click.option("--rate", type=int, default=48000, show_default=True, help="Live sample rate (Hz).")
@click.option("--duration", type=SECONDS, help="Stop after this many seconds [live: until Ctrl-C; a file: its end].")
@field_option("capture", "channels", callback=_channels, metavar="L,R", help="Channels of the left and right mics.")
@field_option("capture", "frame", help="Samples per /audio message, live; from a file too when given alone.")
@field_option("capture", "file_frame", help="Samples per /audio message from a sound file; off = --frame's.")
@config_option
@preset_option
@output_log
@overwrite_option
@view_options()
def command(
    wav: str | None,
    device: str | None,
    rate: int,
    duration: float | None,
    config_file: str | None,
    preset: str | None,
    output: str,
    overwrite: bool,
    view: object,
    view_wait: bool,
    **options: object,
) -> None:
    """Write `/audio` (foxglove_msgs/msg/RawAudio, pcm-s16, 2 channels) from --wav FILE or --device.

    Log times are on the sample clock: ns since the first sample for files, wall time for live capture.
    """
    if (wav is None) == (device is None):
        raise click.UsageError("give exactly one of --wav FILE or --device NAME|INDEX")
    pipeline = pipeline_config(preset, config_file, pipeline_options(options))
    config = pipeline.capture
    if options.get("capture__frame") is not None and options.get("capture__file_frame") is None:
        config = dataclasses.replace(config, file_frame=None)  # --frame alone: a file's messages too
    if wav is not None:
        _from_file(
            wav, config, output, overwrite, preset=pipeline.preset, duration=duration, view=view, view_wait=view_wait,
            min_rate=pipeline.tdoa.rate,
        )  # fmt: skip
    else:
        from soundservo.cli._live import capture_live

        _check_rate(f"--rate {rate}", rate, pipeline.tdoa.rate)
        capture_live(device or "", rate, duration, config, output, overwrite, view, view_wait)


def _check_rate(where: str, rate: int, processing_rate: int) -> None:
    """A capture the TDOA stage downstream could not use is refused now, before any output exists."""
    from soundservo.stages.tdoa import check_capture_rate

    try:
        check_capture_rate(rate, processing_rate)
    except BadInput as err:
        raise BadInput(f"{where}: {err}") from err


def _from_file(
    path: str,
    config: CaptureConfig,
    output: str,
    overwrite: bool,
    *,
    preset: str,
    view: object,
    view_wait: bool,
    duration: float | None = None,
    min_rate: int = 0,
) -> None:
    import soundfile as sf

    if not Path(path).is_file():
        raise BadInput(f"{path}: no such file")
    try:
        f = sf.SoundFile(path)
    except (sf.LibsndfileError, RuntimeError) as err:
        raise BadInput(f"{path}: not a readable sound file ({err})") from err
    with f:
        if f.frames == 0:
            raise BadInput(f"{path}: no samples")
        if f.samplerate >= MIN_RATE:  # lower rates: the capture stage's own message
            _check_rate(path, f.samplerate, min_rate)
        stage = CaptureStage(f.samplerate, f.channels, config, where=path, from_file=True)
        dtype = "int16" if f.subtype.startswith("PCM") else "float32"  # floats: checked for NaN
        frames = f.frames if duration is None else min(f.frames, max(1, round(duration * f.samplerate)))
        with open_view(
            open_output(output, overwrite=overwrite, audio=True), view, command="capture", wait=view_wait
        ) as writer:
            writer.write_metadata(stage_metadata("capture", {"preset": preset, **stage.parameters()}, source=path))
            _write_file(f, stage, writer, dtype, frames)


def _write_file(f: object, stage: CaptureStage, writer: LogWriter, dtype: str, frames: int) -> None:
    """Write the file's first `frames` samples."""
    # whole messages per block when a message fits in one (1 s from a file): nothing left over to join
    frame = stage.message_frames
    size = frame * (_BLOCK // frame) if frame <= _BLOCK else _BLOCK
    for block in f.blocks(blocksize=size, dtype=dtype, always_2d=True, frames=frames):  # type: ignore[attr-defined]
        for msg in stage.push(block):
            writer.write(msg)
    for msg in stage.finish():
        writer.write(msg)
    log.info("%s: %d /audio messages", stage.where, writer.count)
