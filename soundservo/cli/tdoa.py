"""`soundservo tdoa`: GCC-PHAT peaks of each window of `/audio`."""

from __future__ import annotations

import logging

import click

from soundservo.cli.options import field_option, float_list, input_log, pipeline_config, pipeline_options, stage_options
from soundservo.cli.view import open_view, view_options

__all__ = ["command"]


@click.command("tdoa")
@input_log()
@field_option("tdoa", "pooling", help="Pool the frames' cross-spectra: max (eq. 19) or sum (eq. 18).")
@field_option("tdoa", "frames", help="Frames per window.")
@field_option("tdoa", "frame_length", help="Frame length (s).")
@field_option("tdoa", "hop", help="Time between windows (s); off = one window.")
@field_option("tdoa", "peaks", help="Peaks kept per window, p.")
@field_option("tdoa", "padding", help="Zero-padding factor before the parabolic refinement.")
@field_option("tdoa", "rate", help="Processing rate (Hz).")
@field_option("tdoa", "gate_dbfs", help="Energy gate: windows quieter than this (dBFS) give no peaks.")
@click.option("--no-gate", is_flag=True, help="No absolute energy gate (every window gives peaks).")
@field_option("tdoa", "gate_floor_db", help="Relative gate: windows less than this many dB above the noise floor.")
@field_option("tdoa", "taper", help="Frame window (the paper's plain frames are rect).")
@field_option("tdoa", "phat_beta", help="PHAT-beta exponent (1 = PHAT, the paper).")
@field_option("tdoa", "band", callback=float_list, metavar="LO,HI", help="Only these frequencies (Hz); off = all.")
@field_option("tdoa", "onset_frames", help="Weight frames by their energy rise over this many frames before; 0 = off.")
@field_option("tdoa", "analysis_frame", help="Length (s) of the frames whose cross-spectra are pooled.")
@field_option("tdoa", "frame_overlap", help="Share of an analysis frame overlapped by the next one.")
@field_option("tdoa", "context", help="Windows a window's frame statistics span, itself included (past only).")
@field_option("tdoa", "context_decay", help="Weight of each older window of the context relative to the next.")
@field_option(
    "tdoa", "weighting", help="Per-bin weight on PHAT: phat (the paper), msc (coherence), cdr (direct share)."
)
@field_option("tdoa", "coherence_power", help="Exponent of the coherence weight.")
@field_option("tdoa", "gate_score", help="Confidence gate: windows whose best peak scores below this give no peaks.")
@field_option(
    "tdoa",
    "gate_confidence",
    help="Calibrated gate: windows whose confidence (the probability that the best peak is a direct path)"
    " is below this give no peaks.",
)
@field_option("tdoa", "min_separation", help="Smallest distance between two peaks (s).")
@field_option("model", "d", "--d", help="Microphone distance (m).")
@field_option("model", "c", "--c", help="Speed of sound (m/s).")
@view_options()
@stage_options
def command(
    input: str,
    no_gate: bool,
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
    `--preset paper` gives the paper's front end (85-sample frames, max pooling, PHAT).
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs, stage_metadata
    from soundservo.stages.tdoa import TdoaStage

    tables = pipeline_options(options)
    if no_gate:
        tables.setdefault("tdoa", {})["gate_dbfs"] = None
    config = pipeline_config(preset, config_file, tables)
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
