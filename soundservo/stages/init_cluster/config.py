"""The first step's settings: what to find, how long to listen, which way of choosing, its cues' weights."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from soundservo.model import DEFAULT_MODEL
from soundservo.settings import Settings, derived, run_value, setting
from soundservo.stages.init_cluster.constants import ZERO_WIDTH

__all__ = ["InitClusterConfig", "SelectionName", "Weighting", "ZeroPolicy"]


class ZeroPolicy(enum.StrEnum):
    """What the first step does with a cluster at tau = 0 (a fan on the robot, electrical crosstalk)."""

    EXCLUDE = "exclude"
    KEEP = "keep"


class Weighting(enum.StrEnum):
    """How a cluster is scored."""

    RANK = "rank"  # the paper: frequency / (1 + RANK_WEIGHT * mean rank)
    SCORE = "score"  # the members' summed GCC-PHAT scores / N, the peaks' confidences


class SelectionName(enum.StrEnum):
    """The way K >= 2 sources are chosen (`soundservo.stages.init_cluster.selection`)."""

    BEST = "best"  # the paper: the K best-scored clusters
    COACTIVITY = "coactivity"  # no two chosen clusters rise and fall together
    ANCHORED = "anchored"  # a voice heard in /audio, the others by co-activity


@dataclass(frozen=True)
class InitClusterConfig(Settings):
    """Parameters of the first step (docs/design.md, "The first step")."""

    sources: int = run_value(1, ge=1, help="K, the number of sources to find.")
    windows: int = setting(
        40, paper=40, unit="windows", ge=1, help="N, the windows clustered (one source, or selection 'best')."
    )
    threshold: float = setting(1.0, paper=1.0, unit="samples", gt=0, help="Clustering distance (samples at `rate`).")
    rate: float = derived(16000.0, source="tdoa", gt=0, help="The processing rate (Hz) `threshold` is counted at.")
    d: float = derived(DEFAULT_MODEL.d, source="model", unit="m", gt=0, help="Microphone spacing (m).")
    c: float = derived(DEFAULT_MODEL.c, source="model", unit="m/s", gt=0, help="Speed of sound (m/s).")
    min_frequency: float = setting(
        0.4, paper=0.4, ge=0, le=1, help="Smallest share of the N windows a cluster must appear in to be consistent."
    )
    zero: ZeroPolicy = setting(
        ZeroPolicy.EXCLUDE, paper="exclude", help="'exclude' never chooses a cluster at tau = 0 (crosstalk, a fan)."
    )
    desired: bool = run_value(False, help="Mark the result as desired TDOAs tau* (a recording made at the goal pose).")
    weighting: Weighting = setting(
        Weighting.RANK, paper="rank", help="Cluster score: 'rank' (the paper) or 'score' (summed peak scores / N)."
    )
    selection: SelectionName = setting(
        SelectionName.ANCHORED,
        paper="best",
        help="How K >= 2 sources are chosen: 'best' (the paper), 'coactivity' or 'anchored' (on a voice).",
    )
    multi_windows: int | None = setting(
        150, paper=None, unit="windows", ge=1, help="N for K >= 2 with 'coactivity' or 'anchored' (off: `windows`)."
    )
    candidates: int = setting(
        8, paper=8, ge=1, help="The best-scored consistent clusters the rules beyond the paper choose among."
    )
    energy_contrast: float = setting(
        0.0, paper=0.0, ge=0, help="'coactivity': weight of the energy cue (two sources follow the energy apart)."
    )
    anchored_energy_contrast: float = setting(
        1.0, paper=0.0, ge=0, help="'anchored': weight of the energy cue (the voice drives the windows' energy)."
    )
    anchored_onset_weight: float = setting(
        0.25, paper=0.0, ge=0, help="'anchored', still: power of each candidate's onset correlation in its directness."
    )
    turned_onset_weight: float = setting(
        0.75, paper=0.0, ge=0, help="'anchored' over a turn: the same power (the onsets pooled over the headings)."
    )
    turned_anchor_reach: float = setting(
        2.0,
        paper=0.0,
        unit="thresholds",
        ge=0,
        help="'anchored' over a turn: read the voice's co-activity at its cluster within this distance.",
    )
    onset_weight: float = setting(
        2.0, paper=0.0, ge=0, help="One source: power of each candidate's onset correlation in its score (0 = off)."
    )
    turn: float = setting(
        30.0,
        paper=0.0,
        unit="deg",
        ge=0,
        le=45,
        help="K >= 2: after the still windows, turn in place to +turn, -turn and back (0 = still).",
    )
    turn_windows: int = setting(150, paper=150, unit="windows", ge=0, help="Windows heard while turning (150 = 8.0 s).")
    straight_onset: float | None = setting(
        0.8, paper=None, ge=0, help="Turning: a tau = 0 cluster is a source ahead at this x the best other's onsets."
    )

    @property
    def a(self) -> float:
        """A = d / c (s), the largest physical |tau|."""
        return self.d / self.c

    @property
    def anchored(self) -> bool:
        """Whether the first step looks for a voice in /audio (K >= 2, selection "anchored")."""
        return self.sources > 1 and self.selection == SelectionName.ANCHORED

    @property
    def listens(self) -> bool:
        """Whether the first step reads /audio: for a voiced anchor, or for the onset cue of one source."""
        return self.anchored or (self.sources == 1 and self.onset_weight > 0)

    @property
    def turning(self) -> bool:
        """Whether the first step turns the robot in place after its still windows (K >= 2, turn > 0)."""
        return self.sources > 1 and self.turn > 0 and self.turn_windows > 0

    @property
    def still_count(self) -> int:
        """N, the windows heard with the robot still: `multi_windows` for K >= 2 beyond the paper's
        selection (if set; co-activity needs the longer record), else `windows`."""
        if self.sources > 1 and self.selection != SelectionName.BEST and self.multi_windows is not None:
            return self.multi_windows
        return self.windows

    @property
    def window_count(self) -> int:
        """The windows the first step clusters: the N still ones, and `turn_windows` more when turning."""
        return self.still_count + (self.turn_windows if self.turning else 0)

    @property
    def threshold_s(self) -> float:
        """The clustering distance in seconds."""
        return self.threshold / self.rate

    @property
    def zero_width_s(self) -> float:
        """Half-width of the tau = 0 artefact zone in seconds."""
        return ZERO_WIDTH / self.rate
