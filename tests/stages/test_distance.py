"""The distance stage (issue 17): the CDR estimator against its signal model, streaming, and the DRR
of synthetic direct + diffuse sound with a known ratio."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.log.records import Audio, Message
from soundservo.log.topics import AUDIO, DISTANCE
from soundservo.stages.distance import DistanceConfig, DistanceStage, direct_share, distance_of_signal

RATE = 48000


@settings(max_examples=200, deadline=None)
@given(cdr=st.floats(0.01, 100.0), phase=st.floats(-math.pi, math.pi), gn=st.floats(-0.2, 0.9))
def test_estimator_recovers_the_cdr_of_its_signal_model(cdr, phase, gn):
    """Gx = (CDR e^(j phi) + Gn) / (CDR + 1): a direct wave from any direction plus a diffuse field."""
    gamma = np.array([(cdr * np.exp(1j * phase) + gn) / (cdr + 1.0)])
    share = direct_share(gamma, np.array([gn]))[0]
    if abs(1 - gn * math.cos(phase)) > 0.05:  # where the wave's coherence is not the diffuse one
        assert share == pytest.approx(cdr / (1 + cdr), rel=1e-6, abs=1e-6)


def test_pure_fields():
    f = np.linspace(300, 8000, 50)
    gn = np.sinc(2 * f * 0.31 / 343)
    assert np.allclose(direct_share(gn.astype(complex), gn), 0.0, atol=1e-6)  # diffuse only
    assert np.all(direct_share(np.exp(1j * f * 1e-4), gn) > 0.999)  # one plane wave


def _direct_plus_diffuse(drr_db: float, seconds: float, seed: int) -> np.ndarray:
    """White direct sound (delayed 3 samples on the right) plus a diffuse noise with coherence sinc(2 f d / c)
    (drawn per bin as the simulator's tail is), at a direct-to-diffuse power ratio drr_db."""
    rng = np.random.default_rng(seed)
    n = round(seconds * RATE)
    s = rng.standard_normal(n + 3)
    direct = np.column_stack([s[3:], s[:-3]])
    f = np.fft.rfftfreq(n, 1 / RATE)
    g = np.sinc(2 * f * 0.31 / 343)
    w = rng.standard_normal((2, f.size)) + 1j * rng.standard_normal((2, f.size))
    spec = np.stack([w[0], g * w[0] + np.sqrt(1 - g**2) * w[1]])
    diffuse = np.fft.irfft(spec, n, axis=-1).T
    diffuse *= math.sqrt(np.mean(direct**2) / np.mean(diffuse**2)) * 10 ** (-drr_db / 20)
    return 0.05 * (direct + diffuse)


def test_drr_follows_the_true_ratio_of_synthetic_sound():
    estimates = []
    for drr in (-9.0, -6.0, -3.0, 0.0, 3.0, 6.0):
        recs = distance_of_signal(_direct_plus_diffuse(drr, 3.0, 1), RATE, DistanceConfig(smoothing=0.5))
        estimates.append(np.mean([r.drr for r in recs if r.stamp > 1.5e9]))
    assert np.all(np.diff(estimates) > 1.5)  # monotone, about dB for dB
    assert estimates == pytest.approx([-9.0, -6.0, -3.0, 0.0, 3.0, 6.0], abs=2.0)


def test_streaming_equals_one_block_and_windows_follow_the_sample_clock():
    x = _direct_plus_diffuse(0.0, 1.2, 2)
    pcm = np.clip(np.rint(x * 32768), -32768, 32767).astype(np.int16)
    whole = distance_of_signal(x, RATE)
    stage = DistanceStage()
    rng = np.random.default_rng(0)
    got, i, stamp0 = [], 0, 5_000_000_000
    while i < len(pcm):
        n = int(rng.integers(1, 700))
        stamp = stamp0 + i * 1_000_000_000 // RATE
        got += stage.process(Message(AUDIO, stamp, Audio(stamp, RATE, pcm[i : i + n])))
        i += n
    assert [m.topic for m in got] == [DISTANCE] * len(whole)
    assert [m.record.value for m in got] == pytest.approx([r.value for r in whole], abs=1e-9)
    ends = [(k + 1) * 2550 for k in range(len(whole))]  # 850 samples at 16 kHz = 2550 at 48 kHz
    assert [m.record.stamp - stamp0 for m in got] == [e * 1_000_000_000 // RATE for e in ends]
    assert len(whole) == len(pcm) // 2550


def test_level_follows_the_gain():
    x = _direct_plus_diffuse(0.0, 2.0, 3)
    loud, quiet = (distance_of_signal(g * x, RATE)[-1] for g in (1.0, 0.5))
    assert loud.level - quiet.level == pytest.approx(20 * math.log10(2), abs=0.05)
    assert loud.drr == pytest.approx(quiet.drr, abs=0.05)  # a ratio: the gain does not matter


def test_feature_choice_and_bad_input():
    x = _direct_plus_diffuse(0.0, 1.0, 4)
    r = distance_of_signal(x, RATE, DistanceConfig(feature="level"))[-1]
    assert r.value == r.level and r.direct < r.level
    with pytest.raises(BadInput, match="feature must be 'drr' or 'level' or 'direct', got 'loudness'"):
        DistanceConfig(feature="loudness")
    with pytest.raises(ValueError, match="band"):
        DistanceConfig(band=(4000.0, 300.0))
    with pytest.raises(BadInput, match="holds no bin"):
        distance_of_signal(x, RATE, DistanceConfig(band=(30000.0, 40000.0)))
    stage = DistanceStage()
    mono = Audio(0, RATE, np.zeros((256, 1), np.int16))
    with pytest.raises(BadInput, match="2 \\(left, right\\)"):
        stage.process(Message(AUDIO, 0, mono))
