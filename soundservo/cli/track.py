"""`soundservo track`: the tracker run offline on a peaks log (and servo's deterministic replay)."""

from __future__ import annotations

import logging
import math

import click

from soundservo.cli.options import (
    config_layers,
    float_list,
    input_log,
    stage_options,
)
from soundservo.errors import BadInput

__all__ = ["command", "load_init", "resolve_desired"]

log = logging.getLogger("soundservo")


def load_init(path: str, *, desired: bool | None = None) -> object:
    """The first `/tdoa/init` of the log at `path` (optionally only one marked desired or not)."""
    from soundservo.log import topics
    from soundservo.log.reader import LogReader
    from soundservo.log.records import TdoaInit

    with LogReader(path, topics={topics.INIT}) as reader:
        for msg in reader:
            rec = msg.record
            if isinstance(rec, TdoaInit) and (desired is None or rec.desired == desired):
                return rec
    kind = "" if desired is None else (" marked desired" if desired else " (not desired)")
    raise BadInput(f"{path}: no /tdoa/init{kind}; make one with `soundservo init-cluster`")


def pair_a(config_file: str | None) -> float:
    """A = d / c (s) of the microphone pair: the [tdoa] table of --config, or the paper's 0.31 / 343."""
    from soundservo.config import build_config
    from soundservo.stages.tdoa import TdoaConfig

    return build_config(TdoaConfig, *config_layers(config_file, "tdoa", {})).a


def resolve_desired(
    values: tuple[float, ...] | None,
    bearings: tuple[float, ...] | None,
    from_log: str | None,
    *,
    a: float,
) -> tuple[float, ...] | None:
    """tau* from --desired (s), --desired-bearing (deg: tau* = A sin) or --desired-from LOG, checked in [-A, A]."""
    from soundservo.stages.features import check_tdoa_range

    given = [v for v in (values, bearings, from_log) if v is not None]
    if len(given) > 1:
        raise click.UsageError("give only one of --desired, --desired-bearing, --desired-from")
    if bearings is not None:
        values = tuple(a * math.sin(math.radians(b)) for b in bearings)
    elif from_log is not None:
        values = tuple(float(v) for v in load_init(from_log, desired=True).tdoa)  # type: ignore[attr-defined]
    if values is not None:
        check_tdoa_range(values, a)  # before any robot is opened
    return values


def logged_tracker(path: str) -> dict[str, object] | None:
    """The tracker parameters a servo or sim run wrote into the log at `path` (None: there are none)."""
    from soundservo.log.reader import LogReader, parse_metadata

    if path == "-":
        return None
    with LogReader(path, topics=frozenset()) as reader:
        for _ in reader:
            pass
    for name, values in reader.metadata:
        meta = parse_metadata(values)
        params = meta.get("parameters")
        if name == "soundservo" and meta.get("stage") in ("servo", "sim") and isinstance(params, dict):
            track = params.get("track")
            if isinstance(track, dict):
                return track
    return None


@click.command("track")
@input_log()
@click.option("--init", "init_log", required=True, metavar="LOG", help="Initial TDOAs: the /tdoa/init of this log.")
@click.option("--desired", callback=float_list, metavar="S[,S]", help="Desired TDOAs tau* (s), one per source.")
@click.option(
    "--desired-bearing", callback=float_list, metavar="DEG[,DEG]", help="Desired bearings (deg); tau* = A sin(bearing)."
)
@click.option("--desired-from", metavar="LOG", help="Desired TDOAs from a log made with init-cluster --desired.")
@click.option("--gate", type=float, help="Gate half-width (samples at 16 kHz) [1.5].")
@click.option("--l-hat", type=float, help="Assumed source range l_hat (m) of the prediction [1].")
@click.option("--d-x", type=float, help="Microphone midpoint ahead of the drive axle D_x (m) [0.1].")
@click.option("--max-lost", type=int, help="Windows predicted before a source is reported lost [10].")
@click.option(
    "--filter",
    type=click.Choice(["paper", "alpha-beta", "kalman"]),
    help="Tracker [paper: nearest peak to the prediction].",
)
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
