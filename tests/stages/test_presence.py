"""The window presence and confidence that `tdoa` writes into every /tdoa/peaks record: low on the
silent stretch of a real recording, high where its loudspeaker plays; the tracker's gate reads the
record's confidence and computes it only for a record without one."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import soundfile as sf

from soundservo.log.records import TdoaPeaks
from soundservo.stages.confidence import PRESENCE_THRESHOLD, window_confidence, window_presence
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal, window_snr_db
from tests.stages.trackers.streams import HOP_NS, A, Tracker, config

DATA = Path(__file__).resolve().parents[2] / "data"
# ReSpeaker channels 1 (left) and 0 (right) of data/multi_ssl: 45.7 mm apart (data/multi_ssl/README.md)
PAIR, D = (1, 0), 0.0457


def _peaks(path: Path) -> list[TdoaPeaks]:
    x, rate = sf.read(path)
    return tdoa_of_signal(x[:, list(PAIR)], rate, dataclasses.replace(TdoaConfig(), d=D))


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


def test_the_fields_are_the_models_of_the_windows_own_peaks() -> None:
    """Each record's confidence and presence are stages.confidence's models of its scores and its energy
    over the running floor (an independent recomputation from the records alone)."""
    peaks = _peaks(DATA / "multi_ssl" / "a180e20_250cm.wav")
    score = np.full((len(peaks), 5), np.nan)
    for i, p in enumerate(peaks):
        score[i, : p.score.size] = p.score
    snr = window_snr_db(np.array([p.energy for p in peaks]), dataclasses.replace(TdoaConfig(), d=D))
    np.testing.assert_array_equal([p.confidence for p in peaks], window_confidence(score, snr))
    np.testing.assert_array_equal([p.presence for p in peaks], window_presence(score, snr))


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
