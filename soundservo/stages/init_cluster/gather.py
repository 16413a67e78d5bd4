"""What the first step gathered, for a way of choosing its sources: `Evidence` and `gather`.

The windows are still, or (when the first step turned in place) taken to the heading it started at
under both front/back hypotheses (turn.py); their clusters are formed once (clusters.py). A turn also
tells a source straight ahead from the tau = 0 artefact: the artefact stays at tau = 0 in the robot's
frame, so taken to the start heading it leaves the zone as the robot turns, while a source ahead stays.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from soundservo.errors import BadInput
from soundservo.stages.init_cluster.clusters import Cluster, Window, cluster_peaks, heard_at, turn_of
from soundservo.stages.init_cluster.config import InitClusterConfig
from soundservo.stages.init_cluster.constants import STRAIGHT_KEPT, STRAIGHT_TURN

__all__ = ["Evidence", "OnsetCorrelation", "check_windows", "gather", "straight_ahead"]

OnsetCorrelation = Callable[[np.ndarray], np.ndarray]  # delays (s) -> onset correlation (onsets.OnsetEvidence)


@dataclass(frozen=True)
class Evidence:
    """What the first step gathered.

    Attributes:
        windows: each window's peaks, still or taken to the start heading.
        clusters: their clusters, best-scored first (`straight_ahead` applied).
        threshold: the clustering distance (s).
        anchor: a voiced source's TDOA (s; harmonic.py), None when no voice was heard or looked for.
        onsets: the onset correlation at delays (s; onsets.py), None when no onset was heard.
    """

    windows: Sequence[Window]
    clusters: list[Cluster]
    threshold: float
    anchor: float | None = None
    onsets: OnsetCorrelation | None = None

    @property
    def eligible(self) -> list[Cluster]:
        """The clusters that may be chosen (consistent, not the tau = 0 artefact), best-scored first."""
        return [c for c in self.clusters if c.eligible]

    @property
    def turned(self) -> bool:
        """Whether some window was heard with the robot turned (a turning first step, from /odom)."""
        return any(turn_of(w) for w in self.windows)


def gather(
    peaks: Sequence[Window],
    config: InitClusterConfig,
    anchor: float | None = None,
    onsets: OnsetCorrelation | None = None,
) -> Evidence:
    """The clusters of `peaks` with the voice's `anchor` (s; None or NaN: none) and the `onsets` heard."""
    clusters = straight_ahead(peaks, cluster_peaks(peaks, config), config, onsets)
    voice = float(anchor) if anchor is not None and np.isfinite(anchor) else None
    return Evidence(peaks, clusters, config.threshold_s, voice, onsets)


def check_windows(peaks: Sequence[Window], config: InitClusterConfig) -> None:
    """Raise BadInput when `peaks` cannot give K sources: no windows, all empty, fewer peaks than K."""
    if not peaks:
        raise BadInput("no /tdoa/peaks windows to cluster")
    p = max(int(np.isfinite(pk.tdoa).sum()) // getattr(pk, "hypotheses", 1) for pk in peaks)
    if p == 0:
        raise BadInput(f"all {len(peaks)} windows are empty (gated): no peaks to cluster; is the source playing?")
    if config.sources > p:
        raise BadInput(f"{config.sources} sources is more than the {p} peaks per window in the input")


def straight_ahead(
    peaks: Sequence[Window], clusters: list[Cluster], config: InitClusterConfig, onsets: OnsetCorrelation | None
) -> list[Cluster]:
    """`clusters` with the tau = 0 zone's clusters that a turn shows to be a source straight ahead made
    eligible: heard in at least `min_frequency` of the windows turned by STRAIGHT_TURN or more and
    STRAIGHT_KEPT as often as in the still ones, with an onset correlation at least `straight_onset`
    times the best other candidate's (a room-fixed noise ahead has no onsets to speak of). Unchanged
    without onsets, turned windows or the rule."""
    turned_away = [p for p in peaks if abs(turn_of(p)) >= STRAIGHT_TURN]
    if config.straight_onset is None or onsets is None or not turned_away:
        return clusters
    still = [p for p in peaks if turn_of(p) == 0.0]
    others = np.array([c.tdoa for c in clusters if c.eligible][: config.candidates])
    thr = config.threshold_s

    def ahead(c: Cluster) -> bool:
        if not (c.artefact and c.consistent):
            return False
        heard_turned = heard_at(turned_away, c.tdoa, thr).frequency
        heard_still = heard_at(still, c.tdoa, thr).frequency if still else 0.0
        if heard_turned < max(config.min_frequency, STRAIGHT_KEPT * heard_still):
            return False
        heard = onsets(np.r_[c.tdoa, others])
        return not others.size or bool(heard[0] >= config.straight_onset * heard[1:].max())

    return [replace(c, artefact=False) if ahead(c) else c for c in clusters]
