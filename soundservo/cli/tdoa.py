"""`soundservo tdoa`: GCC-PHAT peaks of each window of `/audio`."""

from __future__ import annotations

import logging

import click

from soundservo.cli.options import input_log, pipeline_config, pipeline_options, stage_options
from soundservo.cli.view import open_view, view_options

__all__ = ["command"]


@click.command("tdoa")
@input_log()
@view_options()
@stage_options
def command(
    input: str,
    view: object,
    view_wait: bool,
    preset: str | None,
    config_file: str | None,
    output: str,
    overwrite: bool,
    passthrough: bool,
    **options: object,
) -> None:
    """Write `/tdoa/peaks` (soundservo_msgs/msg/TdoaPeaks) from the `/audio` of LOG ('-' = stdin).

    Each window (10 x 256 samples at 48 kHz, about 53 ms) gives its p best GCC-PHAT peaks, best first;
    a silent window (energy gate) gives an empty list so that the tracker predicts instead of jumping.
    By default the cross-spectra of 21 ms frames at 50 % overlap are pooled over the window and the two
    before it (160 ms, past only, older windows weighing less) and weighted by their coherence;
    `--preset paper` gives the paper's front end (85-sample frames, max pooling, PHAT). Every [tdoa]
    setting (`soundservo presets --table tdoa`) can be changed in a --config TOML file.
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs, stage_metadata
    from soundservo.stages.tdoa import TdoaStage

    config = pipeline_config(preset, config_file, pipeline_options(options))
    with open_view(
        open_output(output, overwrite=overwrite, audio=passthrough), view, command="tdoa", wait=view_wait
    ) as writer:
        # a file is read in ~1 s batches (same peaks, faster); a stream sample block by block
        stage = TdoaStage(config.tdoa, batch=0 if input == "-" else 48000)
        meta = stage_metadata(stage.name, config.parameters("tdoa"))
        run_stage_on_logs(stage, input, writer, passthrough=passthrough, metadata=meta)
    if stage.clock_gaps:
        logging.getLogger("soundservo").warning(
            "%s: %d /audio messages off the sample clock (samples lost?); peaks stay on the sample clock",
            input,
            stage.clock_gaps,
        )
