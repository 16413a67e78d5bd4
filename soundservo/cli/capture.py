"""`soundservo capture`: audio from a sound file or a sound card into `/audio` messages."""

from __future__ import annotations

import logging
from pathlib import Path

import click

from soundservo.cli.options import (
    config_option,
    field_option,
    output_log,
    overwrite_option,
    pipeline_config,
    pipeline_options,
    preset_option,
)
from soundservo.cli.runner import open_output, stage_metadata
from soundservo.errors import BadInput
from soundservo.log.writer import LogWriter
from soundservo.stages.capture import CaptureConfig, CaptureStage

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
@click.option("--duration", type=float, help="Live: stop after this many seconds (default: until Ctrl-C).")
@field_option("capture", "channels", callback=_channels, metavar="L,R", help="Channels of the left and right mics.")
@field_option("capture", "frame", help="Samples per /audio message.")
@config_option
@preset_option
@output_log
@overwrite_option
def command(
    wav: str | None,
    device: str | None,
    rate: int,
    duration: float | None,
    config_file: str | None,
    preset: str | None,
    output: str,
    overwrite: bool,
    **options: object,
) -> None:
    """Write `/audio` (foxglove_msgs/msg/RawAudio, pcm-s16, 2 channels) from --wav FILE or --device.

    Log times are on the sample clock: ns since the first sample for files, wall time for live capture.
    """
    if (wav is None) == (device is None):
        raise click.UsageError("give exactly one of --wav FILE or --device NAME|INDEX")
    pipeline = pipeline_config(preset, config_file, pipeline_options(options))
    config = pipeline.capture
    if wav is not None:
        _from_file(wav, config, output, overwrite, preset=pipeline.preset)
    else:
        from soundservo.cli._live import capture_live

        capture_live(device or "", rate, duration, config, output, overwrite)


def _from_file(path: str, config: CaptureConfig, output: str, overwrite: bool, *, preset: str) -> None:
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
        stage = CaptureStage(f.samplerate, f.channels, config, where=path)
        dtype = "int16" if f.subtype.startswith("PCM") else "float32"  # floats: checked for NaN
        with open_output(output, overwrite=overwrite) as writer:
            writer.write_metadata(stage_metadata("capture", {"preset": preset, **stage.parameters()}, source=path))
            _write_file(f, stage, writer, dtype)


def _write_file(f: object, stage: CaptureStage, writer: LogWriter, dtype: str) -> None:
    for block in f.blocks(blocksize=_BLOCK, dtype=dtype, always_2d=True):  # type: ignore[attr-defined]
        for msg in stage.push(block):
            writer.write(msg)
    for msg in stage.finish():
        writer.write(msg)
    log.info("%s: %d /audio messages", stage.where, writer.count)
