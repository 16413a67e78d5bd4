"""`soundservo track`: the tracker run offline on a peaks log (and servo's deterministic replay)."""

from __future__ import annotations

import logging

import click

from soundservo.cli.goals import desired_options, load_init, pair_a, resolve_desired
from soundservo.cli.options import (
    config_layers,
    input_log,
    stage_options,
)
from soundservo.errors import BadInput

__all__ = ["command", "logged_tracker"]

log = logging.getLogger("soundservo")


def logged_tracker(path: str) -> dict[str, object] | None:
    """The tracker parameters a servo or sim run wrote into the log at `path` (None: there are none).

    Read from the file's metadata index, without reading its messages; a log without a summary (cut
    short) is scanned instead.
    """
    from soundservo.log.reader import parse_metadata

    if path == "-":
        return None
    for name, values in _metadata(path):
        meta = parse_metadata(values)
        params = meta.get("parameters")
        if name == "soundservo" and meta.get("stage") in ("servo", "sim") and isinstance(params, dict):
            track = params.get("track")
            if isinstance(track, dict):
                return track
    return None


def _metadata(path: str) -> list[tuple[str, dict[str, str]]]:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    from soundservo.log.reader import LogReader

    try:
        with open(path, "rb") as f:
            return [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata()]
    except (McapError, OSError, ValueError):
        with LogReader(path, topics=frozenset()) as reader:
            for _ in reader:
                pass
        return reader.metadata


@click.command("track")
@input_log()
@click.option("--init", "init_log", required=True, metavar="LOG", help="Initial TDOAs: the /tdoa/init of this log.")
@desired_options
@click.option("--gate", type=float, help="Gate half-width (samples at 16 kHz) [1.5].")
@click.option("--l-hat", type=float, help="Assumed source range l_hat (m) of the prediction [1].")
@click.option("--d-x", type=float, help="Microphone midpoint ahead of the drive axle D_x (m) [0.1].")
@click.option("--max-lost", type=int, help="Windows predicted before a source is reported lost [10].")
@click.option(
    "--filter",
    type=click.Choice(["paper", "alpha-beta", "kalman", "grid"]),
    help="Tracker [paper: nearest peak to the prediction; grid: a histogram Bayes filter over TDOA and "
    "source rate that weighs every peak by its score instead of taking one].",
)
@click.option("--max-rate", type=float, help="Bound on a source's own TDOA rate (samples/s), filters [none].")
@click.option("--rate-decay", type=float, help="Decay time (s) of a predicted source's own rate, filters [0: held].")
@stage_options
def command(
    input: str,
    init_log: str,
    desired: tuple[float, ...] | None,
    desired_bearing: tuple[float, ...] | None,
    desired_from: str | None,
    config_file: str | None,
    output: str,
    overwrite: bool,
    passthrough: bool,
    **options: object,
) -> None:
    """Follow each source's TDOA through the /tdoa/peaks of LOG and write /track.

    The prediction (paper eq. 21) uses the /cmd_vel of the input when it has one. On a servo or sim
    log the tracker starts from the parameters recorded in it, so the replay gives its /track bit for
    bit; options and --config change them on top.
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs
    from soundservo.config import build_config
    from soundservo.stages.track import TrackerConfig, TrackStage

    init = load_init(init_log, desired=False)
    tau_star = resolve_desired(desired, desired_bearing, desired_from, a=pair_a(config_file))
    if tau_star is not None and len(tau_star) != init.tdoa.size:  # type: ignore[attr-defined]
        raise BadInput(
            f"{init_log}: the init holds {init.tdoa.size} TDOA(s) but {len(tau_star)} desired value(s) were given"
        )  # type: ignore[attr-defined]
    # a servo or sim log says how its tracker was set: replaying it reproduces its /track
    logged = logged_tracker(input)
    base = [(f"{input} (its tracker parameters)", logged)] if logged else []
    config = build_config(TrackerConfig, *base, *config_layers(config_file, "track", options))
    # tracking starts at the window that completed the init (as servo does when it clusters itself)
    stage = TrackStage(init, tau_star, config, start=init.stamp)  # type: ignore[arg-type,attr-defined]
    with open_output(output, overwrite=overwrite) as writer:
        run_stage_on_logs(stage, input, writer, passthrough=passthrough)
    if stage.lost_events:
        log.warning(
            "a source was lost %d time(s) (%d windows with a lost source)", stage.lost_events, stage.lost_windows
        )
