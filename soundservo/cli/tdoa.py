"""`soundservo tdoa`: GCC-PHAT peaks of each window of `/audio`."""

from __future__ import annotations

import logging

import click

from soundservo.cli.options import (
    config_layers,
    float_list,
    input_log,
    stage_options,
)

__all__ = ["command"]


@click.command("tdoa")
@input_log()
@click.option(
    "--pooling",
    type=click.Choice(["max", "sum"]),
    help="Pool the frames' cross-spectra: max (eq. 19, the paper) or sum (eq. 18) [sum].",
)
@click.option("--frames", type=int, help="Frames per window [10].")
@click.option("--frame-length", type=float, help="Frame length (s) [256/48000].")
@click.option("--hop", type=float, help="Time between windows (s) [one window].")
@click.option("--peaks", type=int, help="Peaks kept per window, p [5].")
@click.option("--padding", type=int, help="Zero-padding factor before the parabolic refinement [4].")
@click.option("--rate", type=int, help="Processing rate (Hz) [16000].")
@click.option("--gate-dbfs", type=float, help="Energy gate: windows quieter than this (dBFS) give no peaks [-60].")
@click.option("--no-gate", is_flag=True, help="No absolute energy gate (every window gives peaks).")
@click.option(
    "--gate-floor-db", type=float, help="Relative gate: windows less than this many dB above the noise floor [off]."
)
@click.option(
    "--taper",
    type=click.Choice(["hann", "rect"]),
    help="Frame window [hann; the paper does not say, rect = its plain frames].",
)
@click.option("--phat-beta", type=float, help="PHAT-beta exponent (1 = PHAT, the paper) [1].")
@click.option("--band", callback=float_list, metavar="LO,HI", help="Only these frequencies (Hz) [all].")
@click.option(
    "--onset-frames", type=int, help="Weight frames by their energy rise over this many frames before [0: off]."
)
@click.option(
    "--analysis-frame", type=float, help="Length (s) of the frames whose cross-spectra are pooled [340/16000]."
)
@click.option("--frame-overlap", type=float, help="Share of an analysis frame overlapped by the next [0.5].")
@click.option("--context", type=int, help="Windows a window's frame statistics span, itself included (past only) [3].")
@click.option(
    "--weighting",
    type=click.Choice(["phat", "msc", "cdr"]),
    help="Per-bin weight on PHAT: phat (the paper), msc (coherence), cdr (direct share) [msc].",
)
@click.option(
    "--context-decay", type=float, help="Weight of each older window of the context relative to the next [0.5]."
)
@click.option("--coherence-power", type=float, help="Exponent of the coherence weight [1].")
@click.option(
    "--gate-score",
    type=float,
    help="Confidence gate: windows whose best peak scores below this give no peaks (0.42: 3/4 right) [off].",
)
@click.option("--min-separation", type=float, help="Smallest distance between two peaks (s) [1/16000].")
@click.option("--d", "d", type=float, help="Microphone distance (m) [0.31].")
@click.option("--c", "c", type=float, help="Speed of sound (m/s) [343].")
@stage_options
def command(
    input: str,
    no_gate: bool,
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
    before it (160 ms, past only, older windows weighing less) and weighted by their coherence. The
    paper's form: --taper rect --pooling max --analysis-frame 0.005333 --frame-overlap 0 --context 1
    --weighting phat (or --preset paper).
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs
    from soundservo.config import build_config
    from soundservo.stages.tdoa import TdoaConfig, TdoaStage

    layers = config_layers(config_file, "tdoa", options)
    config = build_config(TdoaConfig, *layers, *([("--no-gate", {"gate_dbfs": None})] if no_gate else []))
    with open_output(output, overwrite=overwrite) as writer:
        # a file is read in ~1 s batches (same peaks, faster); a stream sample block by block
        stage = TdoaStage(config, batch=0 if input == "-" else 48000)
        run_stage_on_logs(stage, input, writer, passthrough=passthrough)
    if stage.clock_gaps:
        logging.getLogger("soundservo").warning(
            "%s: %d /audio messages off the sample clock (samples lost?); peaks stay on the sample clock",
            input,
            stage.clock_gaps,
        )
