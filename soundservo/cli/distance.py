"""`soundservo distance`: the distance feature of each window of `/audio`."""

from __future__ import annotations

import click

from soundservo.cli.options import field_option, float_list, input_log, pipeline_config, pipeline_options, stage_options

__all__ = ["command"]


@click.command("distance")
@input_log()
@field_option("distance", "feature", help="Which value /distance carries: drr (measured best), level or direct.")
@field_option("distance", "smoothing", help="Time constant of the recursive spectra (s).")
@field_option("distance", "band", callback=float_list, metavar="LO,HI", help="Band of the estimate (Hz).")
@stage_options
def command(
    input: str,
    preset: str | None,
    config_file: str | None,
    output: str,
    overwrite: bool,
    passthrough: bool,
    **options: object,
) -> None:
    """Write `/distance` (soundservo_msgs/msg/Distance) from the `/audio` of LOG ('-' = stdin).

    Per window (the TDOA stage's 53 ms): the pair's direct-to-reverberant ratio from its coherence
    (dB; it falls as the speaker gets farther), the band level and the direct part's level. Chain it
    after `tdoa` (which passes /audio through) and before `servo --distance-desired` or
    `--distance-from GOAL.mcap` to face the speaker and stop at the goal's distance.
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs, stage_metadata
    from soundservo.stages.distance import DistanceStage

    config = pipeline_config(preset, config_file, pipeline_options(options))
    stage = DistanceStage(config.distance)
    with open_output(output, overwrite=overwrite, audio=passthrough) as writer:
        meta = stage_metadata(stage.name, config.parameters("distance"))
        run_stage_on_logs(stage, input, writer, passthrough=passthrough, metadata=meta)
