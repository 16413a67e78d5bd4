"""bench/rooms.py's pyroomacoustics rendering of a still room (the first-step bench's "ism" condition)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bench import rooms
from bench.cache import ENV, cache_dir


@pytest.fixture
def room(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV, str(tmp_path))
    # a dry room, both sources within reach of their direct sound: the TDOAs must be the geometry's
    return dataclasses.replace(rooms.still(3, 2.0), rt60=0.3, snr_db=30.0)


def _gcc_phat_peaks(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Lags (samples, right relative to left) of the local maxima of the whole-signal GCC-PHAT, best first."""
    n = 2 * x.shape[0]
    cross = np.fft.rfft(x[:, 1], n) * np.conj(np.fft.rfft(x[:, 0], n))
    cc = np.fft.irfft(cross / np.maximum(np.abs(cross), 1e-20), 16 * n)  # 1/16-sample grid
    lags = np.arange(-16 * max_lag, 16 * max_lag + 1)
    v = cc[lags % cc.size]
    peaks = [i for i in range(1, v.size - 1) if v[i] >= v[i - 1] and v[i] >= v[i + 1]]
    return lags[sorted(peaks, key=lambda i: -v[i])] / 16.0


def test_ism_render_hears_each_source_at_its_true_tdoa(room):
    """The broadband bursts own the whole-signal GCC-PHAT; heard alone, the speech owns it (its peak
    is pulled by the bursts' side lobes when both play). Left/right and the mirror sign are checked too."""
    speech, bursts = rooms.truth(room)[0] * rooms.RATE  # samples
    both = rooms.render_ism(room)
    assert both.shape == (round(room.seconds * rooms.RATE), 2)
    assert np.all(np.isfinite(both)) and np.abs(both).max() < 1.0
    assert abs(_gcc_phat_peaks(both.astype(np.float64), 16)[0] - bursts) <= 0.5
    alone = rooms.render_ism(dataclasses.replace(room, bursts_xy=None)).astype(np.float64)
    assert abs(_gcc_phat_peaks(alone, 16)[0] - speech) <= 0.5


def test_ism_render_is_cached_and_repeatable(room):
    first = rooms.render_ism(room)
    assert list(cache_dir(rooms.ISM_AUDIO).glob("ism-*.npy"))
    np.testing.assert_array_equal(rooms.render_ism(room), first)


def test_ism_render_with_a_second_talker(room):
    """--condition talkers: the burst source plays another speaker's recording (not the bursts, not the
    first voice), cached apart from the bursts' render."""
    bursts, talker = rooms.render_ism(room), rooms.render_ism(room, talker=True)
    assert talker.shape == bursts.shape and np.all(np.isfinite(talker))
    assert len(list(cache_dir(rooms.ISM_AUDIO).glob("ism-*.npy"))) == 2 and not np.allclose(talker, bursts)
    first, second = rooms._speech(room), rooms.second_talker(room)
    assert first.name != second.name


def test_a_room_with_the_speech_silent_is_the_bursts_alone(room):
    """--condition bursts: `speaks=False` renders the same room without the voice, cached apart. With the
    voice silent, the whole-signal GCC-PHAT of the simulator's render peaks at the bursts' TDOA, and the
    voiced anchor hears no voice in it (it does in the room with the voice); the same through
    pyroomacoustics."""
    from soundservo.stages.init_cluster.harmonic import HarmonicEvidence

    _, bursts = rooms.truth(room)[0] * rooms.RATE
    silent = dataclasses.replace(room, speaks=False)
    assert silent.key() != room.key()
    both, alone = rooms.render(room).astype(np.float64), rooms.render(silent).astype(np.float64)
    assert len(list(cache_dir(rooms.SIM_AUDIO).glob("audio-*.npy"))) == 2
    assert alone.shape == both.shape and np.all(np.isfinite(alone))
    assert abs(_gcc_phat_peaks(alone, 16)[0] - bursts) <= 0.5
    ism = rooms.render_ism(silent).astype(np.float64)  # pyroomacoustics leaves the speech out too
    assert abs(_gcc_phat_peaks(ism, 16)[0] - bursts) <= 0.5
    heard = []
    for x in (both, alone, ism):
        evidence = HarmonicEvidence(rooms.RATE, rooms.D / rooms.C)
        evidence.push(x)
        heard.append(bool(np.isfinite(evidence.anchor(rooms.D / rooms.C, 0.4, 0.0).tdoa)))
    assert heard == [True, False, False]


def test_a_rooms_name_in_the_cache_changes_with_each_field_and_with_the_code(monkeypatch, tmp_path):
    """Every field of the room, and the content of each file it is made by (this module, the simulator,
    the recordings), names its audio; the same room drawn again has the same name."""
    room = rooms.still(5, 2.0)
    before = room.key()
    assert rooms.still(5, 2.0).key() == before
    changed = {
        "seed": 6, "rt60": room.rt60 + 0.01, "snr_db": room.snr_db + 1, "speech": room.speech + 1,
        "speech_start": room.speech_start + 0.1, "bursts_db": None, "bursts_xy": None, "seconds": 3.0,
        "speaks": False, "size": (6.0, 5.0, 3.0), "robot": (1.0, 1.0, 0.0), "heights": (1.2, 1.2),
        "speech_path": ((2.0, 2.0),),
    }  # fmt: skip
    assert set(changed) == {f.name for f in dataclasses.fields(room)}
    keys = {dataclasses.replace(room, **{name: value}).key() for name, value in changed.items()}
    assert len(keys) == len(changed) and before not in keys
    copy = tmp_path / "acoustics.py"  # the simulator's code edited: a new name
    copy.write_text(Path(rooms.MADE_BY[1]).read_text() + "\n# edited\n")
    monkeypatch.setattr(rooms, "MADE_BY", (rooms.MADE_BY[0], str(copy), *rooms.MADE_BY[2:]))
    assert rooms.still(5, 2.0).key() not in {before, *keys}


@pytest.mark.parametrize(
    ("render", "still_render", "cached"),
    [(rooms.render_turning, None, "turning-*.npy"), (rooms.render_ism_turning, rooms.render_ism, "ism-turning-*.npy")],
    ids=["simulator", "pyroomacoustics"],
)
def test_a_turning_render_hears_the_bursts_at_each_headings_tdoa(room, render, still_render, cached):
    """bench_turn's rooms: still for the first second, then the robot turned by 30 deg (a step, to see
    it): the bursts' whole-signal GCC-PHAT peak is at the start heading's TDOA before and at the turned
    heading's after; cached by the headings. Through pyroomacoustics (the responses recomputed per
    heading, each sample through its block's) a render that never turns is `render_ism` exactly."""
    import math

    silent = dataclasses.replace(room, speaks=False)
    turned = render(silent, 1.0, lambda t: math.radians(30.0)).astype(np.float64)
    assert turned.shape == (round(room.seconds * rooms.RATE), 2) and np.all(np.isfinite(turned))
    x, y, th = room.robot
    after = dataclasses.replace(silent, robot=(x, y, th + math.radians(30.0)))
    start, end = rooms.truth(silent)[0][1] * rooms.RATE, rooms.truth(after)[0][1] * rooms.RATE
    assert abs(start - end) > 2.0  # the turn moves the bursts' TDOA by more than the test's tolerance
    assert abs(_gcc_phat_peaks(turned[:16000], 16)[0] - start) <= 0.5
    assert abs(_gcc_phat_peaks(turned[16000 + 800 :], 16)[0] - end) <= 0.5
    still = render(silent, 1.0, lambda t: 0.0)
    folder = rooms.SIM_AUDIO if render is rooms.render_turning else rooms.ISM_AUDIO
    assert len(list(cache_dir(folder).glob(cached))) == 2
    np.testing.assert_array_equal(render(silent, 1.0, lambda t: 0.0), still)
    if still_render is not None:
        np.testing.assert_allclose(still, still_render(silent), atol=1e-6)
