"""The window presence and confidence that `tdoa` writes into every /tdoa/peaks record: low on the
silent stretch of a real recording, high where its loudspeaker plays and from the first window of a
talker heard from the first sample; the presence's modulation kernel; the tracker's gate reads the
record's confidence and computes it only for a record without one."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.records import TdoaPeaks
from soundservo.stages.confidence import PRESENCE_THRESHOLD, Modulation, window_confidence, window_presence
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal, window_modulation_db, window_snr_db
from tests.stages.trackers.streams import HOP_NS, A, Tracker, config

DATA = Path(__file__).resolve().parents[2] / "data"
# ReSpeaker channels 1 (left) and 0 (right) of data/multi_ssl: 45.7 mm apart (data/multi_ssl/README.md)
PAIR, D = (1, 0), 0.0457


def _peaks(path: Path) -> list[TdoaPeaks]:
    x, rate = sf.read(path)
    return tdoa_of_signal(x[:, list(PAIR)], rate, dataclasses.replace(TdoaConfig(), d=D))


@pytest.fixture(scope="module")
def talker() -> tuple[np.ndarray, int]:
    """2 s of a recorded talker (data/speech) from his first loud sample on, reaching the right
    microphone 2 samples after the left, with sensor noise 54 dB below the peak."""
    s, rate = sf.read(DATA / "speech" / "cmu_arctic_us_axb_a0004.wav")
    start = int(np.argmax(np.abs(s) > 0.1 * np.abs(s).max()))  # skip the recording's leading silence
    s = 0.5 * s[start : start + 2 * rate] / np.abs(s).max()
    noise = 1e-3 * np.random.default_rng(3).standard_normal((s.size, 2))
    return np.stack([s, np.r_[0.0, 0.0, s[:-2]]], axis=1) + noise, rate


def test_presence_is_low_before_the_loudspeaker_and_high_while_it_plays() -> None:
    """The recording's first 0.35 s are the room alone (the loudspeaker starts after 0.4 s: its level
    rises 15 dB there), then speech plays for about 4 s."""
    peaks = _peaks(DATA / "multi_ssl" / "a180e20_50cm.wav")
    t = np.array([p.stamp for p in peaks]) * 1e-9
    presence = np.array([p.presence for p in peaks])
    level = 10 * np.log10([p.energy for p in peaks])
    silent = t <= 0.35
    loud = (t > 0.6) & (t < 4.0) & (level > np.mean(level[silent]) + 10.0)  # speech, not its pauses
    assert silent.sum() >= 5 and np.all(presence[silent] < PRESENCE_THRESHOLD)
    assert loud.sum() >= 20 and np.mean(presence[loud] >= PRESENCE_THRESHOLD) >= 0.95
    assert np.all((presence >= 0) & (presence <= 1))


def test_a_talker_heard_from_the_first_sample_is_present_from_the_first_window(talker) -> None:
    """The running floor of the first windows is the speech itself (dB over it: about 0); the
    modulation needs no floor, so the speech windows are present from the first on, and the same
    sensor noise alone stays below the threshold everywhere."""
    x, rate = talker
    peaks = tdoa_of_signal(x, rate)
    presence = np.array([p.presence for p in peaks])
    level = 10 * np.log10([p.energy for p in peaks])
    speech = level > level.max() - 25.0  # the talker's windows (his pauses hold reverberation-free noise)
    assert speech[0] and speech.sum() >= 30
    assert presence[0] >= PRESENCE_THRESHOLD  # the floor knows nothing yet: 0 dB over it
    assert np.mean(presence[speech] >= PRESENCE_THRESHOLD) >= 0.95
    alone = tdoa_of_signal(1e-3 * np.random.default_rng(4).standard_normal((rate, 2)), rate)
    assert all(p.presence < PRESENCE_THRESHOLD for p in alone)


def test_the_fields_are_the_models_of_the_windows_own_peaks() -> None:
    """Each record's confidence and presence are stages.confidence's models of its scores, its energy
    over the running floor and its samples' modulation (an independent recomputation)."""
    x, rate = sf.read(DATA / "multi_ssl" / "a180e20_250cm.wav")
    cfg = dataclasses.replace(TdoaConfig(), d=D)
    peaks = tdoa_of_signal(x[:, list(PAIR)], rate, cfg)
    score = np.full((len(peaks), 5), np.nan)
    for i, p in enumerate(peaks):
        score[i, : p.score.size] = p.score
    snr = window_snr_db(np.array([p.energy for p in peaks]), cfg)
    modulation = window_modulation_db(x[:, list(PAIR)], cfg)
    np.testing.assert_array_equal([p.confidence for p in peaks], window_confidence(score, snr))
    np.testing.assert_array_equal([p.presence for p in peaks], window_presence(score, snr, modulation))


def _modulation_by_hand(x: np.ndarray, window: int, memory: int) -> np.ndarray:
    """The modulation written out with numpy's own std and median over each window's span, frame by frame."""
    frame, step, nfft, width = 340, 170, 512, 32  # 21 ms frames, 1 kHz bands at 16 kHz
    taper = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(frame) / frame)
    levels = []
    for k in range(x.shape[0] // window):
        own = x[k * window : (k + 1) * window]
        rows = []
        for j in range(0, window - frame + 1, step):
            spec = np.fft.rfft(own[j : j + frame].T * taper, nfft)
            power = (np.abs(spec) ** 2).sum(axis=0)[: 8 * width]
            rows.append(10 * np.log10(power.reshape(8, width).sum(axis=1)))
        levels.append(rows)
    levels = np.array(levels)  # (W, frames, bands)
    spans = [levels[max(0, k - memory + 1) : k + 1].reshape(-1, 8) for k in range(len(levels))]
    return np.array([np.median(span.std(axis=0)) for span in spans])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cuts=st.lists(st.integers(1, 9), min_size=1, max_size=6),
       gain=st.floats(1e-3, 1e3), memory=st.integers(1, 6))  # fmt: skip
def test_the_modulation_is_the_same_in_any_batch_and_at_any_gain(
    seed: int, cuts: list[int], gain: float, memory: int
) -> None:
    """Window by window or in batches the bits are the same, the values are numpy's std and median
    written out, and a gain changes nothing (levels in dB: only their differences count)."""
    window, count = 850, 12
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((window * count, 2)) * np.repeat(rng.uniform(0.1, 1.0, count), window)[:, None]
    own = x.reshape(count, window, 2).transpose(0, 2, 1)
    whole = Modulation(16000, window, memory).of_windows(own)
    streamed, k = Modulation(16000, window, memory), 0
    parts = []
    for n in cuts * count:
        if k >= count:
            break
        parts.append(streamed.of_windows(own[k : k + n]))
        k += n
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    np.testing.assert_allclose(whole, _modulation_by_hand(x, window, memory), atol=1e-5)  # dB: single precision
    np.testing.assert_allclose(Modulation(16000, window, memory).of_windows(own * gain), whole, atol=1e-5)


def test_a_gated_window_has_zero_confidence_and_presence() -> None:
    x = np.zeros((16000, 2))  # digital silence: below the energy gate
    peaks = tdoa_of_signal(x, 16000, TdoaConfig())
    assert all(p.tdoa.size == 0 and p.confidence == 0.0 and p.presence == 0.0 for p in peaks)


def test_the_trackers_gate_reads_the_records_confidence() -> None:
    """A window whose peaks alone would pass the gate (computed: high) is predicted over when its record
    says confidence 0, and taken when it says 1 although its peaks alone would fail; a record without
    the field (NaN, an old log) is computed from its peaks as before."""
    cfg = config("default", grid={"gate_confidence": 0.5})
    quiet = TdoaPeaks(stamp=HOP_NS, tdoa=[1e-5], score=[0.9], a=A, energy=1e-3)  # sets the noise floor
    clear = dict(stamp=2 * HOP_NS, tdoa=[2e-5], score=[0.95], a=A, energy=1e-2)
    ambiguous = dict(stamp=2 * HOP_NS, tdoa=[2e-4, -1e-4], score=[0.4, 0.39], a=A, energy=1e-2)
    assert window_confidence(np.array([[0.95, np.nan]]), np.array([10.0]))[0] >= 0.5
    assert window_confidence(np.array([[0.4, 0.39]]), np.array([10.0]))[0] < 0.5

    def measured(fields: dict, confidence: float) -> bool:
        tracker = Tracker([0.0], cfg)
        tracker.step(quiet, None, 0.053)
        return bool(tracker.step(TdoaPeaks(**fields, confidence=confidence), None, 0.053).measured[0])

    assert measured(clear, math.nan) and not measured(clear, 0.0)
    assert not measured(ambiguous, math.nan) and measured(ambiguous, 1.0)


def test_the_stage_reads_the_front_ends_frames_when_they_are_the_modulations(talker, monkeypatch) -> None:
    """The default front end's last 4 frames of a window are the modulation's frames (same length, step,
    transform and taper): the stage takes their power from it instead of transforming again, and the
    presence is the same to the bit as the modulation's own transform of the samples gives. The paper's
    rectangular frames are not the modulation's: then it transforms the samples itself."""
    from soundservo.stages import tdoa

    x, rate = talker
    plan = TdoaConfig().plan()
    assert tdoa._shares_frames(plan, tdoa._modulation(plan)) == 4
    paper = dataclasses.replace(TdoaConfig(), taper="rect").plan()
    assert tdoa._shares_frames(paper, tdoa._modulation(paper)) == 0
    shared = [p.presence for p in tdoa_of_signal(x, rate)]
    monkeypatch.setattr(tdoa, "_shares_frames", lambda plan, modulation: 0)
    assert [p.presence for p in tdoa_of_signal(x, rate)] == shared
    assert len(shared) >= 30 and any(p >= PRESENCE_THRESHOLD for p in shared)
