"""The first step's result: the K sources a `Selection` chose, as one `/tdoa/init`."""

from __future__ import annotations

from collections.abc import Sequence

from soundservo.errors import BadInput
from soundservo.log.records import TdoaInit
from soundservo.stages.init_cluster.clusters import Cluster, Heard, Window
from soundservo.stages.init_cluster.config import InitClusterConfig
from soundservo.stages.init_cluster.gather import Evidence, OnsetCorrelation, check_windows, gather
from soundservo.stages.init_cluster.selection import selection_for

__all__ = ["TooFewSources", "choose", "init_cluster", "result"]


class TooFewSources(BadInput):
    """Fewer consistent clusters than sources; `zero_excluded` when one at tau = 0 was set aside."""

    def __init__(self, message: str, *, zero_excluded: bool) -> None:
        super().__init__(message)
        self.zero_excluded = zero_excluded


def init_cluster(
    peaks: Sequence[Window],
    config: InitClusterConfig,
    anchor: float | None = None,
    onsets: OnsetCorrelation | None = None,
) -> TdoaInit:
    """The K most probable TDOAs (s, ascending) of a still scene, from the peaks of its windows.

    `anchor`: a voiced source's TDOA (s, harmonic.HarmonicEvidence; None or NaN: none heard), used by
    the "anchored" selection. `onsets`: the onset correlation at given delays (onsets.OnsetEvidence),
    a cue of one source's choice and of the anchored one's; None: not used.

    Raises:
        BadInput: no windows; K greater than the number of peaks per window p; fewer than K
            consistent clusters (`TooFewSources`).
    """
    return choose(gather(peaks, config, anchor, onsets), config)


def choose(evidence: Evidence, config: InitClusterConfig) -> TdoaInit:
    """The sources `config`'s selection chooses from `evidence`, as the first step's result."""
    check_windows(evidence.windows, config)
    chosen = selection_for(config).choose(evidence, config.sources)
    if chosen is None:
        raise _not_enough(evidence.clusters, len(evidence.windows), config)
    return result(evidence.windows, chosen, desired=config.desired)


def result(windows: Sequence[Window], chosen: Sequence[Heard], *, desired: bool) -> TdoaInit:
    """The `/tdoa/init` of the sources `chosen` (ascending TDOA) after `windows`."""
    ordered = sorted(chosen, key=lambda s: s.tdoa)
    return TdoaInit(
        stamp=windows[-1].stamp,
        tdoa=[s.tdoa for s in ordered],
        frequency=[s.frequency for s in ordered],
        mean_rank=[s.mean_rank for s in ordered],
        windows=len(windows),
        desired=desired,
    )


def _not_enough(clusters: list[Cluster], n: int, config: InitClusterConfig) -> BadInput:
    found = [c for c in clusters if c.eligible]
    what = ", ".join(f"{c.tdoa * 1e6:+.1f} us" for c in found)
    msg = f"{len(found)} consistent TDOA{'s' if len(found) != 1 else ''} in {n} windows"
    msg += f" ({what})" if what else ""
    msg += f"; is the {'second ' if config.sources == 2 else ''}source playing?"
    excluded = any(c.artefact and c.consistent for c in clusters)
    if excluded:
        msg += " (a cluster at tau = 0 was excluded as an artefact)"
    return TooFewSources(msg, zero_excluded=excluded)
