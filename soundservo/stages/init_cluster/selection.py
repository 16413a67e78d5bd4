"""The ways of choosing the K sources among what the first step gathered, behind one `Selection`.

`selection_for(config)` names the one a run uses: for one source `OnsetRanked` (the paper's
best-scored cluster when its power is 0), for K >= 2 the `selection` setting's: `Best` (the paper),
`Coactivity` or `Anchored` (which falls back to `Coactivity` when no voice was heard). A turn in place
is not a way of choosing but of gathering (gather.py): `Anchored` reads it from the evidence.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from soundservo.stages.init_cluster.clusters import Cluster, Heard, Window, heard_at
from soundservo.stages.init_cluster.config import InitClusterConfig, SelectionName
from soundservo.stages.init_cluster.constants import ONSET_FLOOR, SEPARATION
from soundservo.stages.init_cluster.cues import coactivity, directness, energy_contrast, evidence
from soundservo.stages.init_cluster.gather import Evidence

__all__ = ["SELECTIONS", "Anchored", "Best", "Coactivity", "OnsetRanked", "Selection", "best_set", "selection_for"]


class Selection(Protocol):
    """A way of choosing the sources."""

    def choose(self, evidence: Evidence, k: int) -> Sequence[Heard] | None:
        """The K sources chosen (any order), or None when fewer than K clusters can be chosen."""
        ...


@dataclass(frozen=True)
class Best:
    """The paper's rule: the K best-scored consistent clusters.

    Assumes each source's direct path is heard more often and higher among a window's peaks than any
    reflection, as in a dry room; beside a wall a strong reflection outscores a weaker second source.
    """

    def choose(self, evidence: Evidence, k: int) -> Sequence[Heard] | None:
        eligible = evidence.eligible
        return eligible[:k] if len(eligible) >= k else None


@dataclass(frozen=True)
class OnsetRanked:
    """The `candidates` best-scored clusters reranked by score x onset correlation ** power.

    Assumes precedence: at every onset a source's direct sound arrives before its reflections, so a
    reflection that scores as well as the direct path is heard later. Without onsets, or at power 0,
    it is `Best`. The first of a tie wins.
    """

    power: float
    candidates: int

    def choose(self, evidence: Evidence, k: int) -> Sequence[Heard] | None:
        eligible = evidence.eligible
        if len(eligible) < k:
            return None
        if evidence.onsets is None or self.power <= 0:
            return eligible[:k]
        shown = eligible[: max(self.candidates, k)]
        strength = np.maximum(evidence.onsets(np.array([c.tdoa for c in shown])), ONSET_FLOOR) ** self.power
        order = np.argsort(-(np.array([c.score for c in shown]) * strength), kind="stable")
        return [shown[i] for i in order[:k]]


@dataclass(frozen=True)
class Coactivity:
    """No two of the K chosen clusters rise and fall together; of each such family the most direct.

    Assumes independent sources in a reverberant room: a source's direct path and its reflections
    follow its activity alike (their evidence series correlate), two sources' do not. Of the
    `candidates` best-scored clusters, the K at least SEPARATION thresholds apart that maximise
    prod directness x prod (1 - rho_ij) x prod (1 + energy_contrast |eta_i - eta_j|) (cues.py); the
    K best-scored if no K lie so far apart.
    """

    candidates: int
    energy_contrast: float

    def choose(self, evidence: Evidence, k: int) -> Sequence[Heard] | None:
        eligible = evidence.eligible
        if len(eligible) < k:
            return None
        candidates = eligible[: max(self.candidates, k)]
        centres = np.array([c.tdoa for c in candidates])
        chosen = best_set(evidence.windows, centres, k, 0, self.energy_contrast, evidence.threshold)
        return candidates[:k] if chosen is None else [candidates[i] for i in chosen]


@dataclass(frozen=True)
class Anchored:
    """A voice heard in /audio is one source; the K - 1 others are chosen by co-activity beside it.

    Assumes one source is a talker: next to a broadband source a voice's direct path is often in no
    cluster at all, but its pitch harmonics give its TDOA (harmonic.py). The others are candidates more
    than SEPARATION thresholds from it, chosen as `Coactivity` does with the anchor fixed, with the
    energy cue (the voice drives the energy) and each directness times its onset correlation ** power
    (the direct sound leads at onsets). Over a turn the power is `turned_onset_weight` and the anchor's
    series is read at its own cluster within `turned_reach` thresholds (the harmonic curve's maximum
    may lie beside its source's peaks); the result keeps the anchor's TDOA. No voice, or too few
    candidates beside it: `fallback`.
    """

    candidates: int
    energy_contrast: float
    onset_weight: float
    turned_onset_weight: float
    turned_reach: float  # thresholds
    fallback: Selection

    def choose(self, evidence: Evidence, k: int) -> Sequence[Heard] | None:
        if evidence.anchor is None:
            return self.fallback.choose(evidence, k)
        taus = self._beside(evidence, evidence.anchor, evidence.eligible[: max(self.candidates, k)], k)
        if not taus:
            return self.fallback.choose(evidence, k)
        return [heard_at(evidence.windows, t, evidence.threshold) for t in taus]

    def _beside(self, evidence: Evidence, anchor: float, candidates: list[Cluster], k: int) -> list[float]:
        """The anchor and the K - 1 candidates of `best_set` with the anchor fixed (s); [] if too few."""
        thr, turned = evidence.threshold, evidence.turned
        others = [c.tdoa for c in candidates if abs(c.tdoa - anchor) > SEPARATION * thr]
        reach = self.turned_reach * thr if turned else 0.0
        centres = np.array([_series_centre(anchor, candidates, reach), *others])
        factor = None
        power = self.turned_onset_weight if turned else self.onset_weight
        if evidence.onsets is not None and power > 0:
            factor = np.maximum(evidence.onsets(centres), ONSET_FLOOR) ** power  # the anchor's: a common factor
        chosen = best_set(evidence.windows, centres, k, 1, self.energy_contrast, thr, factor)
        return [] if chosen is None else [anchor, *(float(centres[i]) for i in chosen[1:])]


def _series_centre(anchor: float, candidates: list[Cluster], reach: float) -> float:
    """Where the anchor's evidence series is read (s): at the candidate nearest the anchor within `reach`
    (s; its own source's cluster), else at the anchor. Read at the anchor when the harmonic curve's
    maximum lies a sample off its source's cluster, the series holds part of its source's peaks and
    strays from a neighbour's, and its co-activity with the candidates is noise."""
    near = [c.tdoa for c in candidates if abs(c.tdoa - anchor) <= reach]
    return min(near, key=lambda t: abs(t - anchor)) if near else anchor


def best_set(
    peaks: Sequence[Window],
    centres: np.ndarray,
    k: int,
    fixed: int,
    weight: float,
    thr: float,
    factor: np.ndarray | None = None,
) -> list[int] | None:
    """Indices of the K centres (s) that maximise prod directness x prod (1 - rho) x prod (1 + w |eta_i -
    eta_j|) over their pairs (cues.py), at least SEPARATION x thr apart, the first `fixed` centres always
    among them (their directness a common factor, left out); each directness multiplied by `factor` (one
    per centre) if given. None if no such set. On a tie the earlier (better-scored) set stays."""
    series = evidence(peaks, centres, thr)
    direct, rho, contrast = directness(series), coactivity(series), energy_contrast(peaks, series, weight)
    if factor is not None:
        direct = direct * factor
    best, chosen = -np.inf, None
    for free in itertools.combinations(range(fixed, centres.size), k - fixed):
        combo = (*range(fixed), *free)
        pairs = list(itertools.combinations(combo, 2))
        if any(abs(centres[i] - centres[j]) <= SEPARATION * thr for i, j in pairs):
            continue
        apart = np.prod([(1.0 - rho[i, j]) * contrast[i, j] for i, j in pairs])
        value = float(np.prod(direct[list(free)]) * apart)
        if value > best:  # strict
            best, chosen = value, list(combo)
    return chosen


def _coactivity(config: InitClusterConfig) -> Selection:
    return Coactivity(config.candidates, config.energy_contrast)


def _anchored(config: InitClusterConfig) -> Selection:
    return Anchored(
        config.candidates,
        config.anchored_energy_contrast,
        config.anchored_onset_weight,
        config.turned_onset_weight,
        config.turned_anchor_reach,
        fallback=_coactivity(config),
    )


SELECTIONS: dict[SelectionName, Callable[[InitClusterConfig], Selection]] = {
    SelectionName.BEST: lambda config: Best(),
    SelectionName.COACTIVITY: _coactivity,
    SelectionName.ANCHORED: _anchored,
}


def selection_for(config: InitClusterConfig) -> Selection:
    """The way `config` chooses: one source `OnsetRanked` (co-activity and an anchor need two), else the
    `selection` setting's."""
    if config.sources == 1:
        return OnsetRanked(config.onset_weight, config.candidates)
    return SELECTIONS[config.selection](config)
