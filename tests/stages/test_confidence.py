"""The window confidence (stages/confidence.py) and the stage's calibrated gate (gate_confidence)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.stages.base import run_stage
from soundservo.stages.confidence import CONFIDENCE_WEIGHTS, NoiseFloor, window_confidence
from soundservo.stages.tdoa import GATE_FLOOR_WINDOW, TdoaConfig, TdoaStage, tdoa_of_signal, window_snr_db
from tests.stages.test_tdoa import tdoa_audio_messages, tdoa_delayed_pair

FS = 16000

scores = st.lists(st.floats(0.0, 1.0), min_size=0, max_size=5).map(lambda s: sorted(s, reverse=True))


@settings(max_examples=200, deadline=None)
@given(score=scores, snr=st.floats(-50.0, 80.0))
def test_confidence_is_the_logistic_of_the_documented_features(score: list[float], snr: float) -> None:
    padded = np.full((1, 5), np.nan)
    padded[0, : len(score)] = score
    p = float(window_confidence(padded, np.array([snr]))[0])
    if not score:
        assert p == 0.0  # no peak, no confidence
        return
    s1, s2 = score[0], score[1] if len(score) > 1 else 0.0
    b, ws, wm, we = CONFIDENCE_WEIGHTS
    z = b + ws * s1 + wm * (s1 - s2) + we * min(max(snr, 0.0), 30.0) / 10.0
    assert p == pytest.approx(1.0 / (1.0 + math.exp(-z)), abs=1e-12)  # written out independently
    assert 0.0 < p < 1.0


@settings(max_examples=100, deadline=None)
@given(s1=st.floats(0.0, 1.0), gap=st.floats(0.0, 1.0), snr=st.floats(0.0, 30.0), more=st.floats(0.0, 0.5))
def test_confidence_grows_with_the_score_its_margin_and_the_snr(s1: float, gap: float, snr: float, more: float) -> None:
    s2 = s1 * (1 - gap)
    base = window_confidence(np.array([[s1, s2]]), np.array([snr]))[0]
    assert window_confidence(np.array([[s1, s2 * (1 - more)]]), np.array([snr]))[0] >= base  # wider margin
    assert window_confidence(np.array([[s1, s2]]), np.array([snr + 10 * more]))[0] >= base  # louder


def test_snr_is_the_energy_over_the_running_minimum() -> None:
    rng = np.random.default_rng(4)
    energy = 10 ** rng.uniform(-6, -2, 300)
    cfg = TdoaConfig()
    memory = round(GATE_FLOOR_WINDOW * FS / cfg.plan().hop)  # windows in the floor's memory
    floor = np.array([energy[max(0, i - memory + 1) : i + 1].min() for i in range(energy.size)])  # brute force
    np.testing.assert_allclose(window_snr_db(energy, cfg), 10 * np.log10(energy / floor), rtol=1e-12)


def test_the_gate_keeps_a_clean_source_and_drops_its_reverberant_tail_and_the_noise() -> None:
    rng = np.random.default_rng(7)
    n = 60 * 850
    x = 0.02 * rng.standard_normal((n, 2))  # a noise floor everywhere (the first second: noise alone)
    x[n // 3 : 2 * n // 3] += tdoa_delayed_pair(n // 3 - n // 3 % 850, FS, 4 / FS, 30, seed=3)[: n // 3]
    cfg = TdoaConfig(gate_confidence=0.4)
    gated = tdoa_of_signal(x, FS, cfg)
    ungated = tdoa_of_signal(x, FS, dataclasses.replace(cfg, gate_confidence=None))
    third = len(gated) // 3
    source = [g for g in gated[third + 3 : 2 * third - 1]]
    assert all(g.tdoa.size for g in source)  # the source, once the context holds it: every window kept
    assert all(abs(g.tdoa[0] - 4 / FS) < 0.2 / FS for g in source)
    assert sum(g.tdoa.size > 0 for g in gated[: third - 1]) <= 1  # noise alone: next to nothing kept
    for g, u in zip(gated, ungated, strict=True):
        assert g.tdoa.size == 0 or g == u  # a kept window is the ungated one, untouched


def test_the_gated_stream_equals_the_batch_path_for_any_message_size() -> None:
    x = tdoa_delayed_pair(48000, 48000, 0.0002, 5, seed=9)
    x[:12000] *= 0.01
    cfg = TdoaConfig(gate_confidence=0.5)
    samples = np.concatenate([m.record.samples for m in tdoa_audio_messages(x, 48000, [48000])])
    ref = tdoa_of_signal(samples / 32768.0, 48000, cfg)
    for blocks in ([256], [1000, 7]):
        out = [m.record for m in run_stage(TdoaStage(cfg), tdoa_audio_messages(x, 48000, blocks))]
        assert out == ref  # bit for bit
    assert 0 < sum(p.tdoa.size > 0 for p in ref) < len(ref)  # the gate did act


@pytest.mark.parametrize("value", [-0.1, 1.0, 2.0])
def test_gate_confidence_out_of_range_is_refused(value: float) -> None:
    with pytest.raises(BadInput, match="gate_confidence"):
        TdoaConfig(gate_confidence=value)


@settings(max_examples=60, deadline=None)
@given(
    energy=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=300),
    memory=st.integers(1, 60),
    cuts=st.lists(st.integers(1, 40), min_size=1, max_size=20),
)
def test_the_running_floor_is_the_minimum_of_the_last_windows_however_they_come(
    energy: list[float], memory: int, cuts: list[int]
) -> None:
    """NoiseFloor: the smallest of the last `memory` energies, the current one included, the same
    whether the windows come one by one (a loop) or in batches (arrays), cut anywhere."""
    truth = [min(energy[max(0, i - memory + 1) : i + 1]) for i in range(len(energy))]
    floor, got, i, k = NoiseFloor(memory), [], 0, 0
    while i < len(energy):
        n = cuts[k % len(cuts)]
        got.extend(floor.floors(np.array(energy[i : i + n])).tolist())
        i, k = i + n, k + 1
    assert got == truth
