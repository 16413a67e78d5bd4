"""The tracker's first step: find the K true TDOAs among the GCC-PHAT peaks of a still scene.

Paper section III-B: with the robot and the sources still, the peaks of N windows are clustered by their
distance in tau; each cluster is scored by how often it appears combined with its mean rank among the
peaks, and the K best clusters are the sources' TDOAs tau_i(t_0) (or the desired values tau_i^* when
the recording was made at the goal pose).

Clustering (deterministic, 1-D, greedy mode seeking):
    1. every remaining peak is a candidate centre c; its members are, in each window, the peak nearest
       to c if |tau - c| <= threshold;
    2. the candidate with the best score wins; its centre moves to the mean of its members and the
       members are taken again around that mean, until they no longer change (mean shift);
    3. every remaining peak within the threshold of the centre is removed, and 1-2 repeat until no peak
       is left.

Score of a cluster (`weighting="rank"`, the paper): `score = frequency / (1 + rank_weight * mean_rank)`
where `frequency` is the fraction of the N windows (empty windows included) in which the cluster has a
peak and `mean_rank` the mean rank of its member peaks (0 = a window's best peak). With
`weighting="score"` (beyond the paper) the peaks' GCC-PHAT scores are the confidences instead:
`score = sum of the members' GCC-PHAT scores / N`, so a cluster of strong peaks beats a cluster of as
many weak ones whatever their ranks. A cluster is *consistent* when `frequency >= min_frequency`; the K
consistent clusters with the best scores are kept.

Choosing K >= 2 clusters (`selection`): "best" (the paper) takes the K best-scored consistent clusters.
In a reverberant room a source's strong reflections are consistent clusters too, often better scored
than a weaker second source (paper-b: a speech reflection taken for the burst source). "coactivity"
(beyond the paper, the default) uses what tells them apart on a still scene: the direct path and the
reflections of ONE source rise and fall together with that source's activity, two different sources
do not. Each of the `candidates` best-scored consistent clusters gets an evidence series over the N
windows (the GCC-PHAT score of its member peak, 0 where it has none) and a directness, the mean score
of its member peaks (1 = a pure delay: a direct path is sharper than its reflections). The K clusters
chosen, at least 2 x threshold apart, maximise

    prod_i directness_i x prod_{i<j} (1 - rho_ij)

    x prod_{i<j} (1 + energy_contrast |eta_i - eta_j|)

where rho_ij is the rank (Spearman) correlation of the evidence series of i and j: co-active clusters
(one source's family, rho > 0) are not chosen together, and of a family the most direct-looking one is
taken. eta_i is the rank correlation of cluster i's evidence with the windows' energy: the louder source
drives the energy, and its direct path and its reflections follow it alike, while a second source's
peaks give way when the first is loud (eta < 0). A reflection family whose peaks come and go with the
other source and the room more than with its own source's activity (rho near 0; paper-b's start pose has
one at +8.6 samples that the speech alone and the bursts alone each produce, so it follows both) is
then told from the second source by eta (that cluster near 0, the bursts near -0.4). The cue is off by
default (energy_contrast = 0: it wins on paper-b's geometry and loses a few rooms of the generated ones;
see InitClusterConfig). With K = 1 both selections are the same (the best-scored cluster), unless the
onset cue is on (`onset_weight`, the default, beyond the paper): the stage also reads the first step's
`/audio` and takes, of the `candidates` best-scored clusters, the one with the largest score x onset
correlation ** onset_weight (`soundservo.stages.onsets`: a source's direct sound leads its reflections
at every onset, so a reflection that scores as well as the direct path is heard later).

Anchoring on a voice (`anchor="harmonic"`, beyond the paper, the default for K >= 2): next to a
broadband source a talker's direct path is often not among the clusters at all (the broadband source
owns most bins of every window). The stage then also reads the first step's `/audio` and finds the
voiced source's TDOA from the bins at its pitch harmonics (`soundservo.stages.harmonic`); that TDOA is
one of the K, and the K - 1 others are chosen among the clusters more than 2 x threshold from it by the
co-activity rule above, the anchor's evidence series taken at its TDOA (over a turn at its own cluster,
the candidate nearest it within `turned_anchor_reach` x threshold; the output keeps the anchor's TDOA),
with the energy cue on
(`anchored_energy_contrast`: the anchor is the voice that drives the energy) and each candidate's
directness multiplied by its onset correlation to the power `anchored_onset_weight`, or
`turned_onset_weight` when the first step turned (`soundservo.stages.onsets`: how strongly its delay
is heard in the 8 ms frames where the sound's power rises; the direct sound leads its reflections,
and a source that never stops, the paper's bursts, has no activity that would tell its direct path
from its reflections). Without a voice (fewer
than `min_voicing` of the most harmonic frames continue the pitch of the frame before) or without
`/audio` in the input, the rules above apply alone.

Turning in place (`turn`, beyond the paper, the default for K >= 2): after its N still windows the
first step turns the robot in place, +turn, -turn and back, over `turn_windows` more windows (the
servo stage and the simulator command it; the heading comes back on /odom), and every window's peaks
are taken to the heading the first step started at under both front/back hypotheses
(`soundservo.stages.turn`), the onset evidence too; the voice's anchor is heard in the still windows
only. Clustering then runs as above over all the windows: a peak a cluster takes is taken under both
hypotheses. The direct path of a source stays one cluster over the turn, and an image near tau = 0
whose floor and ceiling reflections pile up in one peak at the start heading (paper-b's bursts) splits
as the robot turns. Offline on a log without /odom the windows are taken as heard still.

The tau = 0 artefact: crosstalk, electrical noise or a fan heard equally by both microphones gives a
peak at exactly tau = 0 in almost every window (the paper sees it "at alpha = 90 deg during all the
frames", section IV). By default (`zero="exclude"`) a cluster whose centre is within `zero_width` samples
of 0 is never chosen as a source; with `zero="keep"` it is an ordinary cluster (a source straight ahead,
e.g. a recording of tau* = 0 at the goal pose of an orientation task). A turning first step can tell
a source straight ahead from the artefact (`straight_onset`, beyond the paper, the default): the
artefact stays at tau = 0 in the robot's frame, so taken to the start heading it leaves the zone as the
robot turns, while a source straight ahead stays in it. A consistent cluster of the zone is then a
source like any other when it is heard in at least `min_frequency` of the windows turned by 5 deg or
more and in at least 3/4 as many of them as of the still windows (the artefact only as often as the
turned windows' clutter), and its onset correlation is at least `straight_onset` times the best of the
other candidates' (a room-fixed noise near tau = 0, a ventilation outlet ahead, has no onsets to speak
of).
"""

from __future__ import annotations

import enum
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from soundservo.config import config_dict
from soundservo.errors import BadInput
from soundservo.log.records import Audio, Message, Odometry, TdoaInit, TdoaPeaks
from soundservo.log.topics import AUDIO, INIT, ODOM, PEAKS
from soundservo.settings import Settings, derived, run_value, setting
from soundservo.stages.harmonic import RATE as ANCHOR_RATE
from soundservo.stages.harmonic import HarmonicAnchor, HarmonicEvidence, as_float
from soundservo.stages.onsets import OnsetEvidence
from soundservo.stages.tdoa import StreamingResampler
from soundservo.stages.turn import TurnedPeaks, heading_change, turned

__all__ = [
    "Anchor",
    "Cluster",
    "FirstStep",
    "FirstStepHeading",
    "InitClusterConfig",
    "InitClusterStage",
    "Selection",
    "VoiceListener",
    "cluster_peaks",
    "coactivity",
    "directness",
    "evidence",
    "init_cluster",
    "straight_ahead",
]


class ZeroPolicy(enum.StrEnum):
    """What the first step does with a cluster at tau = 0 (a fan on the robot, electrical crosstalk)."""

    EXCLUDE = "exclude"
    KEEP = "keep"


class Weighting(enum.StrEnum):
    """How a cluster is scored (see the module docstring)."""

    RANK = "rank"  # the paper: frequency / (1 + rank_weight * mean rank)
    SCORE = "score"  # the members' summed GCC-PHAT scores / N, the peaks' confidences


class Selection(enum.StrEnum):
    """How the K clusters are chosen among the consistent ones (see the module docstring)."""

    BEST = "best"  # the paper: the K best-scored
    COACTIVITY = "coactivity"  # the most direct-looking cluster of each group of co-active clusters


class Anchor(enum.StrEnum):
    """What may anchor the first step (see the module docstring)."""

    HARMONIC = "harmonic"  # a voiced source's TDOA from its pitch harmonics in /audio (K >= 2)
    NONE = "none"  # the peaks alone (the paper)


_REFINE = 10  # mean-shift iterations per cluster (it settles in 2-3 on real data)


@dataclass(frozen=True)
class InitClusterConfig(Settings):
    """Parameters of the first step.

    Attributes:
        sources: K, the number of sources to find.
        windows: N, the number of windows to cluster (the stage emits after N windows); see also
            multi_windows (K >= 2) and `window_count`.
        threshold: clustering distance (samples at `rate`); in seconds `threshold / rate`
            (1 sample at 16 kHz = 62.5 us).
        rate: the processing rate (Hz) that `threshold` and `zero_width` are counted at.
        min_frequency: smallest fraction of the N windows a cluster must appear in to be consistent.
            Random peaks also cluster: m peaks spread over [-A, A] fill a +-threshold bin in a fraction
            of about 1 - (1 - threshold / (A rate))^m of the windows (0.2 for m = 3, 1 sample, A = 14.5
            samples), and the fullest of the bins more; 0.4 stays above that for the paper's geometry.
        rank_weight: w in `score = frequency / (1 + w * mean_rank)`; 0 ranks by frequency alone.
        zero: "exclude" (default) never chooses a cluster centred within `zero_width` of tau = 0, the
            typical artefact; "keep" treats it like any other cluster.
        zero_width: half-width (samples at `rate`) of the artefact zone around tau = 0.
        desired: mark the result as desired TDOAs tau* (a recording made at the goal pose).
        weighting: "rank" (the paper: frequency / (1 + rank_weight * mean rank)) or "score" (the sum of
            the members' GCC-PHAT scores over N, the peaks' confidences); see the module docstring.
        selection: "best" (the paper: the K best-scored consistent clusters) or "coactivity" (K >= 2: the
            most direct-looking cluster of each group of clusters whose evidence rises and falls
            together; see the module docstring).
        multi_windows: N when K >= 2 and selection is "coactivity" (None: `windows`): the rank
            correlations need more windows than a single source's clustering (their standard error is
            about 1 / sqrt(N): 0.16 at N = 40, 0.08 at 150); 150 windows = 8.0 s of listening.
        candidates: with selection "coactivity", how many of the best-scored consistent clusters are
            candidates (the K chosen are among them; at least K are).
        energy_contrast: with selection "coactivity", the weight w of the energy cue: each pair of chosen
            clusters multiplies the value by 1 + w |eta_i - eta_j| (module docstring); 0 = off (the
            default: with w = 1 bench_first_step measured paper-b's start pose 62 -> 78 % on the tune
            seeds and 60 -> 70 % on the report seeds, but the generated rooms 55 -> 50 % and 78 -> 72 %).
        anchor: "harmonic" (K >= 2: a voiced source's TDOA found in the first step's /audio is one of the
            K, module docstring) or "none" (the peaks alone, the paper). One source keeps the peaks
            (measured: the anchor over 2.1 s was no better than the clusters on the report rooms).
        min_voicing: the voicing under which there is no voice to anchor on: the share of the most
            harmonic frames whose pitch continues the frame before's (noise of any colour 0.07-0.23, a
            talker next to noise bursts 0.55 or more; harmonic.HarmonicAnchor).
        anchored_energy_contrast: the energy cue's weight w when a voiced anchor is one of the K (the
            anchor, the louder source, follows the windows' energy; a second source's peaks give way to
            it, its reflections do not): bench_first_step on the tune seeds, rooms / paper-b, w = 0 / 0.5
            / 1 / 2: 72/80, 75/85, 72/88, 72/88 %. Without an anchor `energy_contrast` applies.
        onset_weight: one source: the power g of the onset correlation (onsets.OnsetEvidence, floored at
            1e-6) that multiplies each of the `candidates` best clusters' score, the best product chosen
            (the stage then also reads /audio); 0 = off, the best-scored cluster (the paper).
            bench_first_step, one source over 2.1 s, tune seeds, a voice / the burst source alone in
            the generated rooms / the bursts alone at paper-b's start pose, g = 0.5 / 1 / 2 / 3: 35/37/26,
            35/38/34, 35/38/36, 35/38/35 of 40 (g = 0: 27/36/19; the voice alone was the only measure
            before, and there g = 0.5 to 2 tie).
        anchored_onset_weight: with a voiced anchor, the power g of each other candidate's onset
            correlation (onsets.OnsetEvidence, floored at 1e-6) that multiplies its directness; 0 = off
            (the rule before). bench_first_step, tune seeds, generated rooms / paper-b / the same rooms
            through pyroomacoustics, g = 0 / 0.25 / 0.5 / 1: 72/88/75, 85/85/82, 85/80/85, 88/70/85 %
            (still, 150 windows: 0.25 chosen; bench_turn.py's still rows, both found of 40, tune:
            0.25 34/34/33, 0.75 35/28/34). A turning first step uses `turned_onset_weight`.
        turned_onset_weight: `anchored_onset_weight` when the first step's windows include turned
            ones (the onset evidence then pooled over the headings, stages.onsets). bench_turn.py, the
            same three, both found of 40 each, tune, g = 0.25 / 0.5 / 0.75 / 1 / 2: 37/40/34,
            37/40/36, 37/40/36, 37/40/36, 37/39/36: 0.75, the middle of the best.
        turned_anchor_reach: when the first step turned, the anchor's evidence series is read at the
            candidate cluster nearest it within turned_anchor_reach x threshold (its own source's
            cluster), else at its TDOA (`_anchor_series_centre`); 0 = at its TDOA, as a still first
            step always reads it. bench_turn.py, both found of 40, generated rooms / paper-b / ism, 0
            against 2: tune 37/40/36 both; report 1000s 37/39/40 -> 38/39/40, 2000s 37/40/36 ->
            38/40/37, and a set drawn after the rule was written, 3000s, 37/38/39 -> 39/38/39. Read so
            in a still first step too it cost: still, tune 34/34/33 -> 33/33/31, 1000s 36/32/38 ->
            36/30/38, 2000s rooms / paper-b 34/38 -> 34/34 (without a turn a source's images pile
            up into clusters beside it, and the nearest may be one).
        turn: K >= 2: the turn in place after the still windows (deg each way, module docstring);
            0 = the robot stays still (the paper). bench/bench_turn.py, both found, tune seeds,
            generated rooms / paper-b's start pose: still over 150 windows 85/85 %, still over 300
            82/98 %, turning 20 / 30 / 40 deg 88/95, 90/100, 90/100 % (README, "First step").
        turn_windows: the windows heard while turning (150 = 8.0 s: 15 deg/s at turn = 30).
        straight_onset: a turning first step with zero "exclude": a consistent cluster of the tau = 0
            zone heard in the windows turned 5 deg or more (at least min_frequency of them, and 3/4 as
            often as in the still ones) is a source straight ahead when its onset correlation is at
            least straight_onset x the best other candidate's (module docstring); None = the zone
            always excluded. bench/bench_turn.py, tune seeds, generated rooms, both found (measured
            before the 3/4 test was added; with it, 0.8: the same 37): off 36 of 40, 0.65 36, 0.8 37,
            1.0 37 (the turned-window share 0.3-0.6 and turns of 5 or 10 deg alike); paper-b 40 of 40
            in all.
    """

    sources: int = run_value(1, help="K, the number of sources to find.")
    windows: int = setting(40, paper=40, help="N, the number of windows to cluster (the stage emits after N windows).")
    threshold: float = setting(1.0, paper=1.0, unit="samples", help="Clustering distance (samples at `rate`).")
    rate: float = derived(
        16000.0, source="tdoa", help="The processing rate (Hz) that `threshold` and `zero_width` are counted at."
    )
    min_frequency: float = setting(
        0.4, paper=0.4, help="Smallest fraction of the N windows a cluster must appear in to be consistent."
    )
    rank_weight: float = setting(0.5, paper=0.5, help="W in `score = frequency / (1 + w * mean_rank)`.")
    zero: ZeroPolicy = setting(
        ZeroPolicy.EXCLUDE,
        paper="exclude",
        help="'exclude' (default) never chooses a cluster centred within `zero_width` of tau = 0, the typical artefact.",
    )
    zero_width: float = setting(
        0.25, paper=0.25, unit="samples", help="Half-width (samples at `rate`) of the artefact zone around tau = 0."
    )
    desired: bool = run_value(False, help="Mark the result as desired TDOAs tau* (a recording made at the goal pose).")
    weighting: Weighting = setting(
        Weighting.RANK,
        paper="rank",
        help="'rank' (the paper: frequency / (1 + rank_weight * mean rank)) or 'score' (the sum of the members' GCC-PHAT scores over N, the peaks' confidences).",
    )
    selection: Selection = setting(
        Selection.COACTIVITY,
        paper="best",
        help="'best' (the paper: the K best-scored consistent clusters) or 'coactivity' (K >= 2: the most direct-looking cluster of each group of clusters whose evidence rises and falls together.",
    )
    multi_windows: int | None = setting(
        150,
        paper=None,
        help="N when K >= 2 and selection is 'coactivity' (None: `windows`): the rank correlations need more windows than a single source's clustering (their standard error is about 1 / sqrt(N): 0.16 at N = 40, 0.08 at 150).",
    )
    candidates: int = setting(
        8,
        paper=8,
        help="With selection 'coactivity', how many of the best-scored consistent clusters are candidates (the K chosen are among them.",
    )
    energy_contrast: float = setting(
        0.0,
        paper=0.0,
        help="With selection 'coactivity', the weight w of the energy cue: each pair of chosen clusters multiplies the value by 1 + w |eta_i - eta_j| (module docstring).",
    )
    anchor: Anchor = setting(
        Anchor.HARMONIC,
        paper="none",
        help="'harmonic' (K >= 2: a voiced source's TDOA found in the first step's /audio is one of the K, module docstring) or 'none' (the peaks alone, the paper).",
    )
    min_voicing: float = setting(
        0.4,
        paper=0.4,
        unit="share",
        help="The voicing under which there is no voice to anchor on: the share of the most harmonic frames whose pitch continues the frame before's (noise of any colour 0.07-0.23, a talker next to noise bursts 0.55 or more.",
    )
    anchored_energy_contrast: float = setting(
        1.0,
        paper=0.0,
        help="The energy cue's weight w when a voiced anchor is one of the K (the anchor, the louder source, follows the windows' energy.",
    )
    anchored_onset_weight: float = setting(
        0.25,
        paper=0.0,
        help="With a voiced anchor, the power g of each other candidate's onset correlation (onsets.OnsetEvidence, floored at 1e-6) that multiplies its directness.",
    )
    turned_onset_weight: float = setting(
        0.75,
        paper=0.0,
        help="`anchored_onset_weight` when the first step's windows include turned ones (the onset evidence then pooled over the headings, stages.onsets).",
    )
    turned_anchor_reach: float = setting(
        2.0,
        paper=0.0,
        unit="thresholds",
        help="When the first step turned, the anchor's evidence series is read at the candidate cluster nearest it within turned_anchor_reach x threshold (its own source's cluster), else at its TDOA (`_anchor_series_centre`).",
    )
    onset_weight: float = setting(
        2.0,
        paper=0.0,
        help="One source: the power g of the onset correlation (onsets.OnsetEvidence, floored at 1e-6) that multiplies each of the `candidates` best clusters' score, the best product chosen (the stage then also reads /audio).",
    )
    turn: float = setting(
        30.0,
        paper=0.0,
        unit="deg",
        help="K >= 2: the turn in place after the still windows (deg each way, module docstring).",
    )
    turn_windows: int = setting(
        150, paper=150, help="The windows heard while turning (150 = 8.0 s: 15 deg/s at turn = 30)."
    )
    straight_onset: float | None = setting(
        0.8,
        paper=None,
        help="A turning first step with zero 'exclude': a consistent cluster of the tau = 0 zone heard in the windows turned 5 deg or more (at least min_frequency of them, and 3/4 as often as in the still ones) is a source straight ahead when its onset correlation is at least straight_onset x the best other candidate's (module docstring).",
    )

    def validate(self) -> None:
        if self.sources < 1:
            raise BadInput(f"init-cluster: sources must be at least 1, got {self.sources}")
        if self.windows < 1:
            raise BadInput(f"init-cluster: windows must be at least 1, got {self.windows}")
        if not (self.threshold > 0 and self.rate > 0):
            raise BadInput(f"threshold and rate must be positive, got {self.threshold}, {self.rate}")
        try:
            object.__setattr__(self, "zero", ZeroPolicy(self.zero))
        except ValueError:
            raise BadInput(f"zero must be 'exclude' or 'keep', got {self.zero!r}") from None
        try:
            object.__setattr__(self, "weighting", Weighting(self.weighting))
        except ValueError:
            raise BadInput(f"weighting must be 'rank' or 'score', got {self.weighting!r}") from None
        try:
            object.__setattr__(self, "selection", Selection(self.selection))
        except ValueError:
            raise BadInput(f"selection must be 'best' or 'coactivity', got {self.selection!r}") from None
        if self.multi_windows is not None and self.multi_windows < 1:
            raise BadInput(f"init-cluster: multi_windows must be at least 1, got {self.multi_windows}")
        if self.candidates < 1:
            raise BadInput(f"init-cluster: candidates must be at least 1, got {self.candidates}")
        weights = ("anchored_onset_weight", "turned_onset_weight", "onset_weight")
        for name in ("energy_contrast", "anchored_energy_contrast", *weights):
            if not getattr(self, name) >= 0:  # also refuses NaN
                raise BadInput(f"init-cluster: {name} must be >= 0, got {getattr(self, name)}")
        try:
            object.__setattr__(self, "anchor", Anchor(self.anchor))
        except ValueError:
            raise BadInput(f"anchor must be 'harmonic' or 'none', got {self.anchor!r}") from None
        if not np.isfinite(self.min_voicing):
            raise BadInput(f"init-cluster: min_voicing must be a number, got {self.min_voicing}")
        if not 0 <= self.turned_anchor_reach < np.inf:  # also refuses NaN
            raise BadInput(f"init-cluster: turned_anchor_reach must be >= 0 and finite, got {self.turned_anchor_reach}")
        if self.straight_onset is not None and not self.straight_onset >= 0:
            raise BadInput(f"init-cluster: straight_onset must be >= 0 or None, got {self.straight_onset}")
        if not (0 <= self.turn <= 45 and self.turn_windows >= 0):
            got = f"{self.turn}, {self.turn_windows}"
            raise BadInput(f"init-cluster: turn must be 0-45 deg and turn_windows >= 0, got {got}")

    @property
    def anchored(self) -> bool:
        """Whether the first step looks for a voiced anchor in /audio (K >= 2 and anchor "harmonic")."""
        return self.sources > 1 and self.anchor == "harmonic"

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
        """N, the windows the first step listens to with the robot still: `multi_windows` for K >= 2
        with the co-activity selection (if set), else `windows`."""
        if self.sources > 1 and self.selection == "coactivity" and self.multi_windows is not None:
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
        return self.zero_width / self.rate


@dataclass(frozen=True)
class Cluster:
    """One cluster of peaks (a row of the table the command prints).

    Attributes:
        tdoa: centre, the mean of the members (s).
        frequency: fraction of the windows in which it appears (0..1).
        mean_rank: mean rank of its members (0 = best peak of a window).
        score: frequency / (1 + rank_weight * mean_rank), or the members' summed GCC-PHAT scores / N.
        consistent: frequency >= min_frequency.
        artefact: centred in the tau = 0 zone (excluded unless zero="keep").
    """

    tdoa: float
    frequency: float
    mean_rank: float
    score: float
    consistent: bool
    artefact: bool

    @property
    def eligible(self) -> bool:
        """Can be chosen as a source (under the policy the cluster was made with)."""
        return self.consistent and not self.artefact


Window = TdoaPeaks | TurnedPeaks  # one window's peaks, still or taken to the reference heading


def _flatten(peaks: Sequence[Window]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All peaks as (tau s, rank, window index, GCC-PHAT score), grouped by window in input order."""
    tau = [p.tdoa for p in peaks]
    # a turned window holds each peak under both front/back hypotheses, side by side (stages.turn)
    rank = [np.arange(p.tdoa.size, dtype=np.float64) // getattr(p, "hypotheses", 1) for p in peaks]
    win = [np.full(p.tdoa.size, i) for i, p in enumerate(peaks)]
    score = [np.nan_to_num(np.broadcast_to(p.score, p.tdoa.shape), nan=0.0) for p in peaks]
    if not tau:
        return np.empty(0), np.empty(0), np.empty(0, dtype=int), np.empty(0)
    t, r, w, s = np.concatenate(tau), np.concatenate(rank), np.concatenate(win), np.concatenate(score)
    ok = np.isfinite(t)  # NaN marks a missing peak; it keeps its place in the ranks
    return t[ok], r[ok], w[ok], s[ok]


def _origins(peaks: Sequence[Window]) -> np.ndarray:
    """For each peak of `_flatten`, the index of the peak it was heard as: a turned window's two
    front/back copies of one peak share it (stages.turn)."""
    out, start = [], 0
    for p in peaks:
        copies = getattr(p, "hypotheses", 1)
        out.append(start + np.arange(p.tdoa.size) // copies)
        start += -(-p.tdoa.size // copies)
    if not out:
        return np.empty(0, dtype=int)
    ok = np.isfinite(np.concatenate([p.tdoa for p in peaks]))
    return np.concatenate(out)[ok]


def _members(centres: np.ndarray, tau: np.ndarray, win: np.ndarray, thr: float) -> np.ndarray:
    """Index of the peak nearest each centre, within thr, in each window: (centres, windows), -1 = none.

    Peaks are grouped by window with ranks ascending, so on a tie in distance the better rank wins.
    """
    dist = np.abs(tau[None, :] - centres[:, None])
    dist[dist > thr] = np.inf
    out = np.full((centres.size, int(win.max()) + 1), -1)
    starts = np.flatnonzero(np.r_[True, win[1:] != win[:-1]])
    for s, e in zip(starts, np.r_[starts[1:], win.size], strict=True):
        j = s + np.argmin(dist[:, s:e], axis=1)
        hit = np.isfinite(dist[np.arange(centres.size), j])
        out[hit, win[s]] = j[hit]
    return out


def _score(
    idx: np.ndarray, rank: np.ndarray, gcc: np.ndarray, n_windows: int, config: InitClusterConfig
) -> tuple[np.ndarray, ...]:
    """Frequency, mean rank and score of candidate member sets `idx` (candidates x windows)."""
    hit = idx >= 0
    count = hit.sum(axis=1)
    ranks = np.where(hit, rank[np.maximum(idx, 0)], 0.0).sum(axis=1)
    mean_rank = ranks / np.maximum(count, 1)
    freq = count / n_windows
    if config.weighting == "score":
        return freq, mean_rank, np.where(hit, gcc[np.maximum(idx, 0)], 0.0).sum(axis=1) / n_windows
    return freq, mean_rank, freq / (1.0 + config.rank_weight * mean_rank)


def cluster_peaks(peaks: Sequence[Window], config: InitClusterConfig) -> list[Cluster]:
    """Cluster the peaks of `peaks` (all of them; empty windows count), best score first."""
    tau, rank, win, gcc = _flatten(peaks)
    origin = _origins(peaks)
    n = len(peaks)
    thr = config.threshold_s
    left = np.ones(tau.size, dtype=bool)
    clusters: list[Cluster] = []
    while left.any():
        t, r, w, g = tau[left], rank[left], win[left], gcc[left]
        idx = _members(t, t, w, thr)
        best = int(np.argmax(_score(idx, r, g, n, config)[2]))
        idx, centre = idx[best : best + 1], float(t[best])
        for _ in range(_REFINE):  # mean shift: move to the members' mean until the members stay
            new = float(np.mean(t[idx[0][idx[0] >= 0]]))
            if new == centre:
                break
            centre, idx = new, _members(np.array([new]), t, w, thr)
        freq, mean_rank, score = (float(v[0]) for v in _score(idx, r, g, n, config))
        artefact = config.zero == "exclude" and abs(centre) <= config.zero_width_s
        clusters.append(Cluster(centre, freq, mean_rank, score, freq >= config.min_frequency, artefact))
        # Never empty: some member lies within the threshold of the members' mean, so the loop ends.
        # A peak it takes is taken under both front/back hypotheses of a turn: the other copy would
        # make a mirror cluster as strong as this one (its scores are the same peaks').
        taken = np.flatnonzero(left)[np.abs(t - centre) <= thr]
        left[np.isin(origin, origin[taken])] = False
    return sorted(clusters, key=lambda c: -c.score)


def _turn(window: Window) -> float:
    """A window's turn from the first step's start heading (rad); 0 for a still window."""
    return getattr(window, "delta", 0.0)


STRAIGHT_TURN = np.radians(5.0)  # rad, the turn from which the tau = 0 artefact has left the zone
# a source straight ahead is heard about as often turned as still; the artefact only as often as the
# turned windows' clutter (twice a still window's: every peak under two hypotheses)
STRAIGHT_KEPT = 0.75


def straight_ahead(
    peaks: Sequence[Window], clusters: list[Cluster], config: InitClusterConfig, onsets: OnsetCorrelation | None
) -> list[Cluster]:
    """`clusters` with the tau = 0 zone's clusters that a turn shows to be a source straight ahead made
    eligible (`straight_onset`, module docstring); unchanged without onsets, turned windows or the rule."""
    turned_away = [p for p in peaks if abs(_turn(p)) >= STRAIGHT_TURN]
    if config.straight_onset is None or onsets is None or not turned_away:
        return clusters
    still = [p for p in peaks if _turn(p) == 0.0]
    others = np.array([c.tdoa for c in clusters if c.eligible][: config.candidates])

    def ahead(c: Cluster) -> bool:
        if not (c.artefact and c.consistent):
            return False
        heard_turned = _stats_at(turned_away, c.tdoa, config)[0]
        heard_still = _stats_at(still, c.tdoa, config)[0] if still else 0.0
        if heard_turned < max(config.min_frequency, STRAIGHT_KEPT * heard_still):
            return False
        heard = onsets(np.r_[c.tdoa, others])
        return not others.size or bool(heard[0] >= config.straight_onset * heard[1:].max())

    return [replace(c, artefact=False) if ahead(c) else c for c in clusters]


def evidence(peaks: Sequence[Window], centres: np.ndarray, threshold_s: float) -> np.ndarray:
    """Evidence series (centres, windows): the GCC-PHAT score of the peak nearest each centre (s) within
    `threshold_s` in each window, 0 where there is none (a gated window has none)."""
    tau, _, win, gcc = _flatten(peaks)
    out = np.zeros((centres.size, len(peaks)))
    if tau.size:
        idx = _members(centres, tau, win, threshold_s)
        out[:, : idx.shape[1]] = np.where(idx >= 0, gcc[np.maximum(idx, 0)], 0.0)
    return out


def directness(series: np.ndarray) -> np.ndarray:
    """Directness of each cluster (rows of `evidence`): the mean score of its member peaks, the windows
    without one left out (1 = a pure delay)."""
    return series.sum(axis=1) / np.maximum((series > 0).sum(axis=1), 1)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of each row (0-based), ties given their average rank (as scipy.stats.rankdata)."""
    order = np.argsort(x, axis=1, kind="stable")
    out = np.empty_like(x, dtype=np.float64)
    for r, (row, o) in enumerate(zip(x, order, strict=True)):
        sorted_row = row[o]
        starts = np.flatnonzero(np.r_[True, sorted_row[1:] != sorted_row[:-1]])
        ends = np.r_[starts[1:], row.size]
        avg = np.repeat((starts + ends - 1) / 2.0, ends - starts)
        out[r, o] = avg
    return out


def coactivity(series: np.ndarray) -> np.ndarray:
    """Spearman correlation matrix of the evidence series (rows); a constant series correlates 0."""
    ranks = _ranks(series)
    ranks -= ranks.mean(axis=1, keepdims=True)
    norm = np.sqrt((ranks**2).sum(axis=1))
    ok = norm > 0
    rho = np.zeros((series.shape[0], series.shape[0]))
    rho[np.ix_(ok, ok)] = (ranks[ok] @ ranks[ok].T) / np.outer(norm[ok], norm[ok])
    np.fill_diagonal(rho, 1.0)
    return rho


def _energy_contrast(peaks: Sequence[Window], series: np.ndarray, weight: float) -> np.ndarray:
    """1 + w |eta_i - eta_j| for every pair of rows of `series` (module docstring); ones when w = 0."""
    contrast = np.ones((series.shape[0], series.shape[0]))
    if weight > 0:
        energy = np.array([p.energy for p in peaks], dtype=np.float64)
        eta = coactivity(np.vstack([series, energy]))[-1, :-1]  # each cluster's rank correlation with the energy
        contrast += weight * np.abs(eta[:, None] - eta[None, :])
    return contrast


def _best_set(
    peaks: Sequence[Window],
    centres: np.ndarray,
    k: int,
    fixed: int,
    weight: float,
    thr: float,
    factor: np.ndarray | None = None,
) -> list[int] | None:
    """Indices of the K centres (s) that maximise prod directness x prod (1 - rho) x prod (1 + w |eta_i -
    eta_j|) over their pairs (module docstring), at least 2 x thr apart, the first `fixed` centres always
    among them (their directness a common factor, left out); each directness multiplied by `factor` (one
    per centre) if given. None if no such set. On a tie the earlier (better-scored) set stays."""
    series = evidence(peaks, centres, thr)
    direct, rho, contrast = directness(series), coactivity(series), _energy_contrast(peaks, series, weight)
    if factor is not None:
        direct = direct * factor
    best, chosen = -np.inf, None
    for free in itertools.combinations(range(fixed, centres.size), k - fixed):
        combo = (*range(fixed), *free)
        pairs = list(itertools.combinations(combo, 2))
        if any(abs(centres[i] - centres[j]) <= 2 * thr for i, j in pairs):
            continue
        apart = np.prod([(1.0 - rho[i, j]) * contrast[i, j] for i, j in pairs])
        value = float(np.prod(direct[list(free)]) * apart)
        if value > best:  # strict
            best, chosen = value, list(combo)
    return chosen


def _coactive_choice(peaks: Sequence[Window], candidates: list[Cluster], config: InitClusterConfig) -> list[Cluster]:
    """The K candidates of `_best_set` (w = `energy_contrast`); the K best-scored if no K candidates are
    2 x threshold apart."""
    centres = np.array([c.tdoa for c in candidates])
    chosen = _best_set(peaks, centres, config.sources, 0, config.energy_contrast, config.threshold_s)
    return candidates[: config.sources] if chosen is None else [candidates[i] for i in chosen]


OnsetCorrelation = Callable[[np.ndarray], np.ndarray]  # delays (s) -> onset correlation (onsets.OnsetEvidence)


def _anchored_choice(
    peaks: Sequence[Window],
    anchor: float,
    candidates: list[Cluster],
    config: InitClusterConfig,
    onsets: OnsetCorrelation | None = None,
) -> list[float]:
    """The anchor and the K - 1 candidates of `_best_set` with the anchor fixed (its evidence series taken
    at its TDOA, or over a turn at `_anchor_series_centre` within `turned_anchor_reach`; w =
    `anchored_energy_contrast`; each directness times the onset correlation to the power
    `anchored_onset_weight`, or `turned_onset_weight` over a turn, when `onsets` is given), all more than
    2 x threshold from the anchor and from where its series is read; [] if too few. The anchor's own
    TDOA is returned."""
    thr = config.threshold_s
    turning = any(_turn(p) for p in peaks)
    others = [c.tdoa for c in candidates if abs(c.tdoa - anchor) > 2 * thr]
    reach = config.turned_anchor_reach * thr if turning else 0.0
    centres = np.array([_anchor_series_centre(anchor, candidates, reach), *others])
    factor = None
    power = config.turned_onset_weight if turning else config.anchored_onset_weight
    if onsets is not None and power > 0:
        factor = np.maximum(onsets(centres), 1e-6) ** power  # the anchor's own is a common factor, unused
    chosen = _best_set(peaks, centres, config.sources, 1, config.anchored_energy_contrast, thr, factor)
    return [] if chosen is None else [anchor, *(float(centres[i]) for i in chosen[1:])]


def _anchor_series_centre(anchor: float, candidates: list[Cluster], reach: float) -> float:
    """Where the anchor's evidence series is read (s): at the candidate cluster nearest the anchor within
    `reach` (s; its own source's cluster, set aside as a candidate), else at the anchor's TDOA.

    Why: the harmonic curve's maximum may lie a sample or more from its source's cluster centre (on a
    voice near the microphone axis, or on a noise that leaks into the harmonic bins), and the series
    (`evidence`) takes the peaks within one threshold of its centre: read at the anchor's TDOA it holds
    a part of its source's peaks and strays from a neighbouring cluster, and its co-activity with the
    candidates is noise. Measured (`turned_anchor_reach`): over a turn the tuning rooms are unchanged and the report
    and fresh sets gain 1-2 rooms each; without a turn it costs.
    """
    near = [c.tdoa for c in candidates if abs(c.tdoa - anchor) <= reach]
    return min(near, key=lambda t: abs(t - anchor)) if near else anchor


def _stats_at(peaks: Sequence[Window], tau: float, config: InitClusterConfig) -> tuple[float, float]:
    """Frequency and mean rank of the peaks within the threshold of `tau` (s), one per window."""
    t, rank, win, _ = _flatten(peaks)
    if not t.size:
        return 0.0, 0.0
    idx = _members(np.array([tau]), t, win, config.threshold_s)[0]
    hit = idx[idx >= 0]
    return hit.size / len(peaks), float(rank[hit].mean()) if hit.size else 0.0


class TooFewSources(BadInput):
    """Fewer consistent clusters than sources; `zero_excluded` when one at tau = 0 was set aside."""

    def __init__(self, message: str, *, zero_excluded: bool) -> None:
        super().__init__(message)
        self.zero_excluded = zero_excluded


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


def init_cluster(
    peaks: Sequence[Window],
    config: InitClusterConfig,
    anchor: float | None = None,
    onsets: OnsetCorrelation | None = None,
) -> TdoaInit:
    """The K most probable TDOAs (s, ascending) of a still scene, from the peaks of its windows.

    `anchor`: a voiced source's TDOA (s, from `harmonic.HarmonicEvidence`), one of the K when K >= 2 and
    at least K - 1 eligible clusters lie more than 2 x threshold from it; None (or NaN): the peaks alone.
    `onsets`: the onset correlation at given delays (`onsets.OnsetEvidence.correlation`), a cue of the
    anchored choice (`anchored_onset_weight`) and of one source's (`onset_weight`); None: not used.

    Raises:
        BadInput: no windows; K greater than the number of peaks per window p; fewer than K
            consistent clusters.
    """
    if not peaks:
        raise BadInput("no /tdoa/peaks windows to cluster")
    p = max(int(np.isfinite(pk.tdoa).sum()) // getattr(pk, "hypotheses", 1) for pk in peaks)
    if p == 0:
        raise BadInput(f"all {len(peaks)} windows are empty (gated): no peaks to cluster; is the source playing?")
    if config.sources > p:
        raise BadInput(f"{config.sources} sources is more than the {p} peaks per window in the input")
    clusters = straight_ahead(peaks, cluster_peaks(peaks, config), config, onsets)
    eligible = [c for c in clusters if c.eligible]
    if anchor is not None and np.isfinite(anchor) and config.sources > 1:
        candidates = eligible[: max(config.candidates, config.sources)]
        taus = _anchored_choice(peaks, float(anchor), candidates, config, onsets)
        if taus:
            return _result(peaks, sorted(taus), config)
    if len(eligible) < config.sources:
        raise _not_enough(clusters, len(peaks), config)
    chosen = eligible[: config.sources]
    if config.sources == 1 and onsets is not None and config.onset_weight > 0:
        chosen = [_onset_choice(eligible[: config.candidates], config.onset_weight, onsets)]
    if config.selection == "coactivity" and config.sources > 1:
        chosen = _coactive_choice(peaks, eligible[: max(config.candidates, config.sources)], config)
    chosen.sort(key=lambda c: c.tdoa)
    return TdoaInit(
        stamp=peaks[-1].stamp,
        tdoa=[c.tdoa for c in chosen],
        frequency=[c.frequency for c in chosen],
        mean_rank=[c.mean_rank for c in chosen],
        windows=len(peaks),
        desired=config.desired,
    )


def _onset_choice(candidates: list[Cluster], power: float, onsets: OnsetCorrelation) -> Cluster:
    """One source: the candidate with the largest score x onset correlation ** power (the first of a tie)."""
    strength = np.maximum(onsets(np.array([c.tdoa for c in candidates])), 1e-6) ** power
    return candidates[int(np.argmax(np.array([c.score for c in candidates]) * strength))]


def _result(peaks: Sequence[Window], taus: list[float], config: InitClusterConfig) -> TdoaInit:
    stats = [_stats_at(peaks, t, config) for t in taus]
    return TdoaInit(
        stamp=peaks[-1].stamp,
        tdoa=taus,
        frequency=[f for f, _ in stats],
        mean_rank=[r for _, r in stats],
        windows=len(peaks),
        desired=config.desired,
    )


class VoiceListener:
    """The first step's ear: the `/audio` heard until the first step ends, the voiced anchor found in it
    (harmonic.HarmonicEvidence, K >= 2) and its onset evidence (onsets.OnsetEvidence). Used by the
    init-cluster stage, by servo and by the simulator."""

    def __init__(self, config: InitClusterConfig) -> None:
        self.config = config
        self.rate: int | None = None  # of the /audio heard
        self.evidence: HarmonicEvidence | None = None
        self.onsets: OnsetEvidence | None = None
        self.anchor: HarmonicAnchor | None = None
        self._resampler: StreamingResampler | None = None

    def listen(self, audio: Audio, delta: float = 0.0, still: bool = True) -> None:
        """Add one `/audio` block (any rate, resampled to 16 kHz once; the first block's rate is kept),
        heard with the robot turned by `delta` (rad) from the reference heading; `still`: during the
        first step's still windows (the voiced anchor listens to those only)."""
        if not self.config.listens:
            return
        if self.onsets is None:
            self.rate = audio.rate
            self.onsets = OnsetEvidence()
            self.evidence = HarmonicEvidence(ANCHOR_RATE) if self.config.anchored else None
            if audio.rate != ANCHOR_RATE:
                self._resampler = StreamingResampler(audio.rate, ANCHOR_RATE)
        elif audio.rate != self.rate:
            raise BadInput(f"/audio changes its sample rate from {self.rate} to {audio.rate} Hz")
        x = as_float(audio.samples)
        if self._resampler is not None:
            x = self._resampler.process(x)
        if self.evidence is not None and still:
            self.evidence.push(x)
        self.onsets.push(x, delta)

    def result(self, peaks: Sequence[Window]) -> TdoaInit:
        """init_cluster of `peaks`, anchored on the voice heard if there is one (with the onset cue)."""
        if self.evidence is not None and peaks:
            c = self.config
            self.anchor = self.evidence.anchor(peaks[0].a, c.min_voicing, c.zero_width_s if c.zero == "exclude" else 0)
        tau = self.anchor.tdoa if self.anchor is not None else None
        return init_cluster(peaks, self.config, anchor=tau, onsets=self.onset_correlation(peaks))

    def onset_correlation(self, peaks: Sequence[Window]) -> OnsetCorrelation | None:
        """The onset correlation heard so far, at delays (s) of `peaks`' reference heading; None if no
        onset was heard (or no /audio)."""
        if self.onsets is None or self.onsets.weight <= 0 or not peaks:
            return None
        heard, a = self.onsets, peaks[0].a
        return lambda taus: heard.correlation(taus, a)


class FirstStepHeading:
    """The robot's turn from the heading the first step started at, from `/odom` (the reference of a
    turning first step, `stages.turn`); 0 until an odometry message came (a still recording)."""

    def __init__(self) -> None:
        self.reference: float | None = None
        self.delta = 0.0  # rad, the latest

    def observe(self, odom: Odometry) -> None:
        if self.reference is None:
            self.reference = odom.theta
        self.delta = heading_change(odom.theta, self.reference)


class FirstStep:
    """The first step as its windows come, for the init-cluster stage and for servo's own first step:
    the robot's heading (`/odom`), the audio heard (`VoiceListener`: the voice in the still windows
    only, the onsets at each turn) and each window's peaks taken to the start heading
    (`stages.turn.turned`)."""

    def __init__(self, config: InitClusterConfig) -> None:
        self.config = config
        self.heading = FirstStepHeading()
        self.listener = VoiceListener(config)
        self.windows: list[Window] = []

    def odometry(self, odom: Odometry) -> None:
        self.heading.observe(odom)

    def audio(self, audio: Audio) -> None:
        self.listener.listen(audio, self.heading.delta, len(self.windows) < self.config.still_count)

    def window(self, peaks: TdoaPeaks) -> bool:
        """Add a window; True once the first step has all its windows."""
        self.windows.append(turned(peaks, self.heading.delta))
        return len(self.windows) >= self.config.window_count

    def result(self) -> TdoaInit:
        """init_cluster of the windows so far (see `VoiceListener.result`)."""
        return self.listener.result(self.windows)


class InitClusterStage:
    """Stage: consume `/tdoa/peaks` (and `/audio` for a voiced anchor and the onset cue, `/odom` for
    the turn of a turning first step), emit one `/tdoa/init` after its windows (or at the end of
    input). Offline, a log without /odom is taken as heard with the robot still."""

    name = "init_cluster"
    writes = frozenset({INIT})

    def __init__(self, config: InitClusterConfig) -> None:
        self.config = config
        self.topics = frozenset({PEAKS, AUDIO}) if config.listens else frozenset({PEAKS})
        if config.turning:
            self.topics = self.topics | {ODOM}
        self.first = FirstStep(config)
        self.heading, self.listener = self.first.heading, self.first.listener  # for the command's report
        self._last_time = 0
        self.result: TdoaInit | None = None
        self.clusters: list[Cluster] = []

    def process(self, msg: Message) -> list[Message]:
        if self.result is not None:
            return []
        if isinstance(msg.record, Odometry):
            self.first.odometry(msg.record)
        elif isinstance(msg.record, Audio):
            self.first.audio(msg.record)
        elif isinstance(msg.record, TdoaPeaks):
            self._last_time = msg.log_time
            return self._emit() if self.first.window(msg.record) else []
        return []

    def finish(self) -> list[Message]:
        return self._emit() if self.result is None else []

    def _emit(self) -> list[Message]:
        # Clusters are kept for the table the command prints, also when init_cluster refuses.
        windows = self.first.windows
        if windows:
            onsets = self.listener.onset_correlation(windows)
            self.clusters = straight_ahead(windows, cluster_peaks(windows, self.config), self.config, onsets)
        self.topics = frozenset({PEAKS})  # done listening: the rest of a long log's /audio is not decoded
        self.result = self.first.result()
        return [Message(INIT, self._last_time, self.result)]

    def parameters(self) -> dict[str, Any]:
        return config_dict(self.config)
