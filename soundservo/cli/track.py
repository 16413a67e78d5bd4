"""`soundservo track`: the tracker run offline on a peaks log (and servo's deterministic replay)."""

from __future__ import annotations

import logging
from typing import Any

import click

from soundservo.cli.goals import desired_options, load_init, resolve_desired
from soundservo.cli.options import field_option, input_log, pipeline_config, pipeline_options, stage_options
from soundservo.errors import BadInput
from soundservo.stages.trackers import TRACKERS

__all__ = ["command", "logged_tracker"]

log = logging.getLogger("soundservo")


def logged_tracker(path: str) -> dict[str, Any] | None:
    """The tracker and model parameters a servo or sim run wrote into the log at `path`, as config
    tables {"model": ..., "track": ...} (None: there are none).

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
                return _replay_tables(track, params.get("model"))
    return None


def _replay_tables(track: dict[str, Any], model: Any) -> dict[str, Any]:
    """A logged tracker's settings as layer tables: its model fields go to [model], where they live."""
    from soundservo.pipeline import DERIVED, upgrade_logged

    own = {k: v for k, v in upgrade_logged({"track": track})["track"].items() if k not in DERIVED["track"]}
    logged_model = dict(model) if isinstance(model, dict) else {}
    logged_model.update({k: track[k] for k in ("l_hat", "d_x") if k in track})
    return {"model": logged_model, "track": own}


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
@field_option("track", "gate", help="Gate half-width (samples at the processing rate).")
@field_option("model", "l_hat", help="Assumed source range l_hat (m) of the prediction.")
@field_option("model", "d_x", help="Microphone midpoint ahead of the drive axle D_x (m).")
@field_option(
    "track",
    "filter",
    type=click.Choice(list(TRACKERS)),
    help="Tracker: paper = the nearest peak to the eq. 21 prediction; grid = a histogram Bayes filter over "
    "TDOA and source rate that weighs every peak by its score instead of taking one.",
)
@stage_options
def command(
    input: str,
    init_log: str,
    desired: tuple[float, ...] | None,
    desired_bearing: tuple[float, ...] | None,
    desired_from: str | None,
    preset: str | None,
    config_file: str | None,
    output: str,
    overwrite: bool,
    passthrough: bool,
    **options: object,
) -> None:
    """Follow each source's TDOA through the /tdoa/peaks of LOG and write /track.

    The prediction (paper eq. 21) uses the /cmd_vel of the input when it has one. On a servo or sim
    log the tracker starts from the parameters recorded in it, so the replay gives its /track bit for
    bit; options and --config change them on top. The filters' own settings live in --config files
    ([track.nearest], [track.alpha_beta], [track.kalman], [track.grid]; `soundservo presets --table track`).
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs, stage_metadata
    from soundservo.stages.track import TrackStage

    # a servo or sim log says how its tracker was set: replaying it reproduces its /track
    logged = logged_tracker(input)
    before = [(f"{input} (its tracker parameters)", logged)] if logged else []
    config = pipeline_config(preset, config_file, pipeline_options(options), before=tuple(before))
    init = load_init(init_log, desired=False)
    tau_star = resolve_desired(desired, desired_bearing, desired_from, a=config.model.a)
    if tau_star is not None and len(tau_star) != init.tdoa.size:  # type: ignore[attr-defined]
        raise BadInput(
            f"{init_log}: the init holds {init.tdoa.size} TDOA(s) but {len(tau_star)} desired value(s) were given"
        )  # type: ignore[attr-defined]
    # tracking starts at the window that completed the init (as servo does when it clusters itself)
    stage = TrackStage(init, tau_star, config.track, start=init.stamp)  # type: ignore[arg-type,attr-defined]
    with open_output(output, overwrite=overwrite, audio=passthrough) as writer:
        meta = stage_metadata(stage.name, {**stage.parameters(), **config.parameters()})
        run_stage_on_logs(stage, input, writer, passthrough=passthrough, metadata=meta)
    if stage.lost_events:
        log.warning(
            "a source was lost %d time(s) (%d windows with a lost source)", stage.lost_events, stage.lost_windows
        )
