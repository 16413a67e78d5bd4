"""`soundservo init-cluster`: the TDOAs of K still sources, from the peaks of the first windows."""

from __future__ import annotations

import logging

import click

from soundservo.cli.options import field_option, input_log, pipeline_config, pipeline_options, stage_options

__all__ = ["command"]


@click.command("init-cluster")
@input_log()
@field_option("init_cluster", "sources")
@field_option("init_cluster", "windows")
@field_option("init_cluster", "selection")
@field_option("init_cluster", "turn")
@click.option(
    "--keep-zero", is_flag=True, default=None, help="Accept a cluster at tau = 0 (normally excluded as an artefact)."
)
@click.option(
    "--desired",
    is_flag=True,
    default=None,
    help="Mark the result as desired TDOAs tau* (a recording at the goal pose).",
)
@stage_options
def command(
    input: str,
    keep_zero: bool | None,
    desired: bool | None,
    preset: str | None,
    config_file: str | None,
    output: str,
    overwrite: bool,
    passthrough: bool,
    **options: object,
) -> None:
    """Cluster the /tdoa/peaks of LOG (the sources still) and write /tdoa/init.

    Clusters are scored by how often a TDOA appears and how high among a window's peaks (the paper).
    With two or more sources the robot turns in place after the still windows (--turn; LOG's /odom
    gives each window's heading; without /odom the windows are taken as heard still), and --selection
    says how the K are chosen: best = the K best-scored (the paper); coactivity = no two chosen that
    rise and fall together (a source's reflection is not a second source); anchored (default) = a
    voice heard in LOG's /audio is one source, the others by co-activity. One source with /audio: the
    best-scored clusters reranked by their onsets. Every other setting is in a --config file's
    [init_cluster] table (`soundservo presets`). A cluster at tau = 0 is excluded unless --keep-zero.
    """
    from soundservo.cli.runner import open_output, run_stage_on_logs, stage_metadata
    from soundservo.stages.init_cluster import InitClusterStage

    tables = pipeline_options(options)
    run = {"zero": "keep" if keep_zero else None, "desired": desired}
    tables.setdefault("init_cluster", {}).update({k: v for k, v in run.items() if v is not None})
    config = pipeline_config(preset, config_file, tables)
    stage = InitClusterStage(config.init_cluster)
    try:
        with open_output(output, overwrite=overwrite) as writer:
            meta = stage_metadata(stage.name, config.parameters("init_cluster"))
            run_stage_on_logs(stage, input, writer, passthrough=passthrough, metadata=meta)
        if config.init_cluster.turning and stage.heading.reference is None:
            logging.getLogger("soundservo").info(
                "%s: no /odom: the first step's windows are taken as heard with the robot still", input
            )
        if config.init_cluster.listens and stage.listener.onsets is None:
            logging.getLogger("soundservo").warning(
                "%s: no /audio to listen to for a voice or onsets (tdoa --no-passthrough?): the peaks alone", input
            )
    finally:
        _print_table(stage)


def _print_table(stage: object) -> None:
    from rich.console import Console
    from rich.table import Table

    clusters = getattr(stage, "clusters", [])
    if not clusters:
        return
    chosen = set() if stage.result is None else {round(t, 12) for t in stage.result.tdoa}  # type: ignore[attr-defined]
    table = Table(title="init-cluster: clusters of TDOA peaks (best first)")
    for col in ("TDOA (us)", "bearing (deg)", "frequency", "mean rank", "score", "directness", "onset", "chosen"):
        table.add_column(col, justify="right")
    import math

    import numpy as np

    from soundservo.stages.init_cluster import directness, evidence

    heard = stage.evidence  # type: ignore[attr-defined]
    a = heard.windows[0].a  # (A of the input's microphone pair)
    shown = clusters[:8]
    # what the co-activity and the onset cue weigh
    centres = np.array([c.tdoa for c in shown])
    series = evidence(heard.windows, centres, heard.threshold)
    onset = [f"{v:.3f}" for v in heard.onsets(centres)] if heard.onsets is not None else ["-"] * len(shown)
    for c, direct, on in zip(shown, directness(series), onset, strict=True):
        bearing = math.degrees(math.asin(max(-1.0, min(1.0, c.tdoa / a))))
        note = "yes" if round(c.tdoa, 12) in chosen else ("artefact (tau=0)" if c.artefact else "")
        table.add_row(
            f"{c.tdoa * 1e6:+.1f}",
            f"{bearing:+.1f}",
            f"{c.frequency:.2f}",
            f"{c.mean_rank:.2f}",
            f"{c.score:.3f}",
            f"{direct:.3f}",
            on,
            note,
        )
    console = Console(stderr=True)
    console.print(table)
    anchor = stage.listener.anchor  # type: ignore[attr-defined]
    if anchor is not None:
        if anchor.found:
            tau, voicing = anchor.tdoa * 1e6, anchor.voicing
            console.print(f"voiced anchor: {tau:+.1f} us (voicing {voicing:.2f}), one of the sources")
        else:
            console.print(f"no voice heard (voicing {anchor.voicing:.2f}): the clusters alone")
