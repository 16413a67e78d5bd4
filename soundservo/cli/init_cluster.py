"""`soundservo init-cluster`: the TDOAs of K still sources, from the peaks of the first windows."""

from __future__ import annotations

import logging

import click

from soundservo.cli.options import field_option, input_log, pipeline_config, pipeline_options, stage_options

__all__ = ["command"]


@click.command("init-cluster")
@input_log()
@field_option("init_cluster", "sources", help="K, the number of sources.")
@field_option(
    "init_cluster",
    "windows",
    help="N, windows to cluster for one source (or --selection best): the first step listens N x 53 ms (40: 2.1 s).",
)
@field_option(
    "init_cluster",
    "multi_windows",
    help="N for two or more sources with --selection coactivity (150: the first step listens 8.0 s; the "
    "co-activity needs the longer record).",
)
@field_option("init_cluster", "threshold", help="Clustering distance (samples at the processing rate).")
@field_option(
    "init_cluster",
    "weighting",
    help="Cluster score: rank = frequency / (1 + 0.5 mean rank) (the paper); score = the members' summed "
    "GCC-PHAT scores / N (their confidences).",
)
@field_option(
    "init_cluster",
    "selection",
    help="How K >= 2 clusters are chosen: best = the K best-scored (the paper); coactivity = the most "
    "direct-looking cluster (highest mean peak score) of each group of clusters that rise and fall together "
    "(one source's direct path and reflections), so a reflection is not taken for the second source.",
)
@field_option("init_cluster", "candidates", help="With --selection coactivity: the best-scored clusters considered.")
@field_option(
    "init_cluster",
    "energy_contrast",
    help="With --selection coactivity: weight of the energy cue (two sources follow the windows' energy "
    "differently, a source and its reflections alike); 0 = off.",
)
@field_option(
    "init_cluster",
    "anchor",
    help="Two or more sources: harmonic = also read the log's /audio (tdoa passes it through) and take a "
    "voice's TDOA, found from the bins at its pitch harmonics, as one of the sources (a talker next to "
    "broadband noise is often in no window's peaks); none = the peaks alone (the paper).",
)
@field_option(
    "init_cluster",
    "min_voicing",
    help="With --anchor harmonic: the voicing (share of the most harmonic frames whose pitch continues the "
    "frame before's) under which no voice is heard and the peaks alone decide (noise 0.07-0.23, speech 0.55+).",
)
@field_option(
    "init_cluster",
    "anchored_energy_contrast",
    help="With a voiced anchor: weight of the energy cue in choosing the other sources (the voice drives "
    "the windows' energy; a second source's peaks give way to it, its reflections do not); 0 = off.",
)
@field_option(
    "init_cluster",
    "anchored_onset_weight",
    help="With a voiced anchor: power of each other cluster's onset correlation (how strongly its TDOA is "
    "heard in the 8 ms frames where the sound's power rises: the direct sound leads its reflections) in "
    "its directness; 0 = off.",
)
@field_option(
    "init_cluster",
    "turned_onset_weight",
    help="The same power when the first step turned (the onset evidence pooled over the headings).",
)
@field_option(
    "init_cluster",
    "turned_anchor_reach",
    help="When the first step turned: the voiced anchor's co-activity is read at the cluster nearest it "
    "within this many thresholds (its own source's peaks), not at its TDOA; 0 = at its TDOA (a still first "
    "step always).",
)
@field_option(
    "init_cluster",
    "onset_weight",
    help="One source: power of each cluster's onset correlation (also read from /audio) in its score, the "
    "best product chosen (the direct sound leads its reflections at every onset); 0 = the best-scored "
    "cluster (the paper).",
)
@field_option(
    "init_cluster",
    "turn",
    help="Two or more sources: after the N still windows the robot turns in place to +TURN, -TURN and back "
    "(deg; servo and sim command it) while the first step listens --turn-windows more, every window taken "
    "back to the start heading with its heading from /odom (an image whose floor and ceiling reflections "
    "pile up in one peak at the start heading splits as the robot turns); 0 = still (the paper).",
)
@field_option("init_cluster", "turn_windows", help="Windows heard while turning (150: 8.0 s, 15 deg/s at 30 deg).")
@field_option(
    "init_cluster",
    "straight_onset",
    help="Turning: a cluster at tau = 0 is a source straight ahead, not the artefact, when it stays there in "
    "the windows turned 5 deg or more (the artefact turns with the robot) and its onset correlation is at least "
    "this times the best other cluster's (a preset or --config with none: always excluded).",
)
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

    Clusters are scored by frequency / (1 + 0.5 mean rank): how often a TDOA appears, and how high
    among a window's peaks (or, with --weighting score, by the summed GCC-PHAT scores of their peaks).
    The robot must stay still during the N windows. With two or more sources the robot then turns in
    place (--turn, default 30 deg each way and back over --turn-windows, 8 s) and every window is taken
    back to the heading the first step started at, its heading from LOG's /odom (a log without /odom
    is taken as heard still: all its windows pooled as they are). The K chosen consistent clusters,
    ascending, are the sources' labels: by default (--selection coactivity) no two of them rise and
    fall together, so a source's reflection is not taken for a second source.
    With two or more sources and /audio in LOG (`tdoa` copies it by default), a voice heard in the
    same seconds is one of the K (--anchor harmonic): its TDOA from the bins at its pitch harmonics,
    the others chosen among the clusters as above, each weighed by its onset correlation (how strongly
    its TDOA is heard where the sound's power rises: the direct sound leads its reflections). One
    source with /audio: the best-scored clusters reranked by that onset correlation (--onset-weight).
    Without a voice, or without /audio, the peaks alone.
    A cluster at tau = 0 (electrical noise, a fan on the axis) is excluded unless --keep-zero.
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

    peaks, config = stage.first.windows, stage.config  # type: ignore[attr-defined]
    a = peaks[0].a  # (A of the input's microphone pair)
    shown = clusters[:8]
    # what --selection coactivity weighs
    centres = np.array([c.tdoa for c in shown])
    series = evidence(peaks, centres, config.threshold_s)
    onsets = stage.listener.onset_correlation(peaks)  # type: ignore[attr-defined]  # what the choice weighs
    onset = [f"{v:.3f}" for v in onsets(centres)] if onsets is not None else ["-"] * len(shown)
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
