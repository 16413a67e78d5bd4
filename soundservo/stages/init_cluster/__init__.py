"""The tracker's first step (init-cluster): the K true TDOAs among the GCC-PHAT peaks of a still scene.

Paper section III-B: the peaks of N windows are clustered by their distance in tau and each cluster is
scored by how often and how high it appears; the K best are the sources' TDOAs tau_i(t_0) (or tau_i^*
on a recording made at the goal pose). Beyond the paper, in a reverberant room: other ways of choosing
(selection.py), what they read (a voice's pitch harmonics, onsets, co-activity), and a turn in place
that splits a source's images from its direct path (turn.py, gather.py). docs/design.md, "The first step".

Layout: config.py (settings), constants.py (fixed numbers), clusters.py (the paper's clustering),
cues.py (co-activity, directness, energy), gather.py (`Evidence`), selection.py (`Selection` and its
ways), choice.py (the result, `init_cluster`), harmonic.py (the voice), onsets.py, turn.py, listen.py
(the first step as windows come), stage.py (`InitClusterStage`).
"""

from __future__ import annotations

from soundservo.stages.init_cluster.choice import TooFewSources, choose, init_cluster, result
from soundservo.stages.init_cluster.clusters import Cluster, Heard, Window, cluster_peaks
from soundservo.stages.init_cluster.config import InitClusterConfig, SelectionName, Weighting, ZeroPolicy
from soundservo.stages.init_cluster.cues import coactivity, directness, evidence
from soundservo.stages.init_cluster.gather import Evidence, gather, straight_ahead
from soundservo.stages.init_cluster.listen import FirstStep, FirstStepHeading, VoiceListener
from soundservo.stages.init_cluster.selection import (
    Anchored,
    Best,
    Coactivity,
    OnsetRanked,
    Selection,
    best_set,
    selection_for,
)
from soundservo.stages.init_cluster.stage import InitClusterStage

__all__ = [
    "Anchored",
    "Best",
    "Cluster",
    "Coactivity",
    "Evidence",
    "FirstStep",
    "FirstStepHeading",
    "Heard",
    "InitClusterConfig",
    "InitClusterStage",
    "OnsetRanked",
    "Selection",
    "SelectionName",
    "TooFewSources",
    "VoiceListener",
    "Weighting",
    "Window",
    "ZeroPolicy",
    "best_set",
    "choose",
    "cluster_peaks",
    "coactivity",
    "directness",
    "evidence",
    "gather",
    "init_cluster",
    "result",
    "selection_for",
    "straight_ahead",
]
