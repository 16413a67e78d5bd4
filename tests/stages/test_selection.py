"""The first step's ways of choosing its sources, each on a scene where it is right, behind one interface;
and its settings: bounds in the declarations, one-line help, the paper's values."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_init_cluster import SAMPLE, drowned_voice, reverberant_pair, still_scene

from soundservo.errors import BadInput
from soundservo.log.records import TdoaPeaks
from soundservo.settings import declarations, paper_values
from soundservo.stages.init_cluster import (
    Anchored,
    Best,
    Coactivity,
    Heard,
    InitClusterConfig,
    OnsetRanked,
    gather,
    result,
    selection_for,
)

A = 0.31 / 343.0
ONE = InitClusterConfig(sources=1)
TWO = InitClusterConfig(sources=2)
ANCHORED = Anchored(8, 1.0, 0.25, 0.75, 2.0, fallback=Coactivity(8, 0.0))
WAYS = {"best": Best(), "onsets": OnsetRanked(2.0, 8), "coactivity": Coactivity(8, 0.0), "anchored": ANCHORED}


def _taus(chosen) -> list[float]:
    return sorted(s.tdoa for s in chosen)


def test_best_is_right_in_a_dry_room() -> None:
    """Two sources among random peaks and the tau = 0 artefact, no reflection: the K best-scored."""
    truth = [-5.3 * SAMPLE, 7.6 * SAMPLE]
    chosen = Best().choose(gather(still_scene(40, truth), TWO), 2)
    np.testing.assert_allclose(_taus(chosen), truth, atol=0.15 * SAMPLE)


def test_coactivity_is_right_beside_a_reflection() -> None:
    """A reflection of S1 outscores S2; it rises and falls with S1, S2 does not: Best takes the
    reflection, Coactivity S2."""
    peaks, where = reverberant_pair(60, 0)
    evidence = gather(peaks, TWO)
    wrong = sorted([where["s1"], where["reflection"]])
    np.testing.assert_allclose(_taus(Best().choose(evidence, 2)), wrong, atol=0.3 * SAMPLE)
    chosen = Coactivity(8, 0.0).choose(evidence, 2)
    np.testing.assert_allclose(_taus(chosen), sorted([where["s1"], where["s2"]]), atol=0.3 * SAMPLE)


def test_anchored_is_right_beside_a_drowned_voice_and_falls_back_without_one() -> None:
    """A voice in no window's peaks: only its anchor finds it, the other source by co-activity; its
    frequency and mean rank are those of the peaks near the anchor. No voice heard: the fallback's."""
    peaks, where = drowned_voice(150, 0)
    heard = gather(peaks, TWO, anchor=where["voice"])
    chosen = ANCHORED.choose(heard, 2)
    np.testing.assert_allclose(_taus(chosen), sorted([where["voice"], where["s1"]]), atol=0.3 * SAMPLE)
    assert all(type(s) is Heard for s in chosen)
    assert not np.any(np.abs(np.array(_taus(Coactivity(8, 0.0).choose(heard, 2))) - where["voice"]) <= 2 * SAMPLE)
    silent = gather(peaks, TWO, anchor=float("nan"))
    assert silent.anchor is None
    assert ANCHORED.choose(silent, 2) == Coactivity(8, 0.0).choose(silent, 2)


def _direct_behind_a_reflection(n: int = 60, seed: int = 0) -> tuple[list[TdoaPeaks], float, float]:
    """One source at +4 samples whose reflection at -7 is heard more often and higher (rank 0 in 95 %
    of the windows, the direct path rank 1 in 80 %), two random peaks each."""
    rng = np.random.default_rng(seed)
    direct, echo = 4 * SAMPLE, -7 * SAMPLE
    out = []
    for i in range(n):
        taus = ([echo] if rng.random() < 0.95 else []) + ([direct] if rng.random() < 0.8 else [])
        taus += list(rng.uniform(-A, A, 2))
        out.append(TdoaPeaks((i + 1) * 53_125_000, taus, np.linspace(1.0, 0.4, len(taus)), A, 1e-3))
    return out, direct, echo


def test_onset_ranked_is_right_when_the_direct_sound_leads() -> None:
    """One source: Best takes the louder reflection; the onsets heard at the direct path's delay give it
    back (precedence); at power 0, or with no onset heard, it is Best."""
    peaks, direct, echo = _direct_behind_a_reflection()

    def onsets(taus: np.ndarray) -> np.ndarray:
        return np.where(np.abs(taus - direct) < 0.5 * SAMPLE, 0.4, 0.05)

    assert _taus(Best().choose(gather(peaks, ONE), 1)) == pytest.approx([echo], abs=0.3 * SAMPLE)
    reranked = OnsetRanked(2.0, 8).choose(gather(peaks, ONE, onsets=onsets), 1)
    assert _taus(reranked) == pytest.approx([direct], abs=0.3 * SAMPLE)
    off, deaf = (OnsetRanked(0.0, 8), gather(peaks, ONE, onsets=onsets)), (OnsetRanked(2.0, 8), gather(peaks, ONE))
    for way, heard in (off, deaf):
        assert way.choose(heard, 1) == Best().choose(heard, 1)


@pytest.mark.parametrize("name", sorted(WAYS))
def test_every_way_chooses_k_sources_or_says_it_cannot(name: str) -> None:
    """The one interface: choose(evidence, k) gives k sources (tdoa, frequency, mean rank) from which the
    one result builder makes the /tdoa/init, ascending; None when fewer than k clusters can be chosen."""
    way = WAYS[name]
    peaks, where = reverberant_pair(60, 1)
    heard = gather(peaks, TWO, anchor=where["s1"] if name == "anchored" else None)
    for k in (1, 2):
        chosen = way.choose(heard, k)
        assert chosen is not None and len(chosen) == k
        assert all(0 < s.frequency <= 1 and s.mean_rank >= 0 for s in chosen)
        init = result(peaks, chosen, desired=False)
        assert list(init.tdoa) == _taus(chosen) and init.windows == 60 and init.stamp == peaks[-1].stamp
    one = gather(still_scene(40, [3.0 * SAMPLE], zero_artefact=False), TWO)
    assert way.choose(one, 2) is None  # one consistent cluster (and no anchor) for two sources


def test_the_setting_names_the_way() -> None:
    """One source: the onset-ranked clusters whatever `selection` (co-activity and an anchor need two);
    two: the selection's, built from the config's own weights."""
    for selection in ("best", "coactivity", "anchored"):
        assert selection_for(InitClusterConfig(sources=1, selection=selection)) == OnsetRanked(2.0, 8)  # type: ignore[arg-type]
    assert selection_for(InitClusterConfig(sources=2, selection="best")) == Best()  # type: ignore[arg-type]
    config = InitClusterConfig(sources=3, selection="coactivity", candidates=5, energy_contrast=0.5)  # type: ignore[arg-type]
    assert selection_for(config) == Coactivity(5, 0.5)
    assert selection_for(TWO) == ANCHORED  # the default
    assert selection_for(dataclasses.replace(TWO, turned_anchor_reach=0.0)).turned_reach == 0.0


def _outside(decl) -> list[float]:
    """Values just outside each declared bound."""
    out = [decl.ge - 1 if decl.ge is not None else None, decl.gt, decl.le + 1 if decl.le is not None else None]
    return [v for v in (*out, decl.lt) if v is not None]


BOUNDED = [(n, d) for n, d in declarations(InitClusterConfig).items() if _outside(d)]


@pytest.mark.parametrize(("name", "decl"), BOUNDED, ids=[n for n, _ in BOUNDED])
def test_bounds_are_refused_in_one_line(name: str, decl) -> None:
    """Every bound is in the declaration: a value outside it (or a non-finite float) is one line naming
    the setting, its bounds and the value; the bound itself is accepted."""
    kind = type(decl.default) if decl.default is not None else float
    for value in _outside(decl):
        bad = kind(value)
        with pytest.raises(BadInput) as err:
            InitClusterConfig(**{name: bad})
        assert str(err.value) == f"{name} must be {decl.requirement()}, got {bad!r}"
    for edge in (decl.ge, decl.le):
        if edge is not None:
            InitClusterConfig(**{name: kind(edge)})
    if kind is float:
        with pytest.raises(BadInput, match=rf"^{name} must be finite, got nan$"):
            InitClusterConfig(**{name: math.nan})


def test_every_setting_has_one_short_line_of_help() -> None:
    for name, decl in declarations(InitClusterConfig).items():
        assert decl.help and "\n" not in decl.help and len(decl.help) <= 100, name
        assert "issue" not in decl.help.lower() and "SPEC" not in decl.help, name


def test_the_paper_preset_is_the_papers_first_step() -> None:
    """The paper's clustering (N = 40, 1 sample, 0.4, the K best-scored), every cue beyond it off."""
    assert paper_values(InitClusterConfig) == {
        "windows": 40,
        "threshold": 1.0,
        "min_frequency": 0.4,
        "zero": "exclude",
        "weighting": "rank",
        "selection": "best",
        "multi_windows": None,
        "candidates": 8,
        "energy_contrast": 0.0,
        "anchored_energy_contrast": 0.0,
        "anchored_onset_weight": 0.0,
        "turned_onset_weight": 0.0,
        "turned_anchor_reach": 0.0,
        "onset_weight": 0.0,
        "turn": 0.0,
        "turn_windows": 150,
        "straight_onset": None,
    }
