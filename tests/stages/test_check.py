"""The check's sound-card verdicts on synthetic captures: a good rig passes, each fault fails its line."""

from __future__ import annotations

import numpy as np
import pytest

from soundservo.stages._pair import agreement, densest
from soundservo.stages.check import onsets, sound_verdicts

RATE, C, A = 48000, 343.0, 0.31 / 343.0


def _rig(delay: int = 20, seconds: float = 2.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(quiet, prompt) int16: a diffuse-ish background, then a source on the left (right lags by `delay`)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    common = rng.standard_normal(n + delay)
    quiet = 300 * (0.7 * np.stack([common[:n], common[delay : n + delay]], 1) + 0.3 * rng.standard_normal((n, 2)))
    s = rng.standard_normal(n + delay)
    prompt = 3000 * np.stack([s[delay:], s[:n]], axis=1) + 30 * rng.standard_normal((n, 2))
    return quiet.astype(np.int16), prompt.astype(np.int16)


def _by_item(verdicts):
    return {v.item: v for v in verdicts}


def test_a_good_rig_passes_every_line():
    quiet, prompt = _rig()
    verdicts = sound_verdicts(quiet, prompt, RATE, a=A, c=C)
    assert [v.item for v in verdicts if v.status != "ok"] == []
    assert "+417 us" in _by_item(verdicts)["channels: order"].value  # 20 samples at 48 kHz


def test_a_swapped_pair_fails_the_order_with_the_fix():
    quiet, prompt = _rig()
    v = _by_item(sound_verdicts(quiet[:, ::-1], prompt[:, ::-1], RATE, a=A, c=C))["channels: order"]
    assert v.status == "fail" and "--channels 1,0" in v.fix


@pytest.mark.parametrize("channel", [0, 1])
def test_a_dead_channel_fails(channel):
    quiet, prompt = _rig()
    rng = np.random.default_rng(5)
    quiet[:, channel] = rng.integers(-1, 2, len(quiet))
    prompt[:, channel] = rng.integers(-1, 2, len(prompt))
    verdicts = _by_item(sound_verdicts(quiet, prompt, RATE, a=A, c=C))
    name = ["left (0)", "right (1)"][channel]
    assert verdicts[f"{name}: signal"].status == "fail"
    assert verdicts["channels: order"].status != "ok"


def test_a_clipping_channel_fails_and_the_other_does_not():
    quiet, prompt = _rig()
    prompt[:, 0] = np.clip(prompt[:, 0].astype(np.int32) * 30, -32768, 32767).astype(np.int16)
    verdicts = _by_item(sound_verdicts(quiet, prompt, RATE, a=A, c=C))
    assert verdicts["left (0): clipping"].status == "fail"
    assert verdicts["right (1): clipping"].status == "ok"


def test_identical_channels_and_a_dc_offset_are_flagged():
    quiet, prompt = _rig()
    mono_q, mono_p = np.repeat(quiet[:, :1], 2, 1), np.repeat(prompt[:, :1], 2, 1)
    verdicts = _by_item(sound_verdicts(mono_q, mono_p, RATE, a=A, c=C))
    assert verdicts["channels: distinct"].status == "fail"
    offset = (prompt.astype(np.int32) + 1000).astype(np.int16)
    assert _by_item(sound_verdicts(quiet + 1000, offset, RATE, a=A, c=C))["left (0): DC offset"].status == "warning"


def _claps(delay: int, seconds: float = 4.0, seed: int = 1) -> np.ndarray:
    """int16 (n, 2): claps every 0.5 s from a source on the left (the right channel `delay` samples late),
    each followed by a 0.3 s incoherent tail (the room) and under a fan coherent at tau = 0 that is louder
    in RMS than the claps: the loud windows' best peaks are the fan's, the onsets' the claps'."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    fan = rng.standard_normal(n)
    x = 600 * np.stack([fan, fan], axis=1) + 20 * rng.standard_normal((n, 2))
    m = int(0.3 * RATE)
    decay = np.exp(-np.arange(m) / (0.06 * RATE))
    for start in range(int(0.2 * RATE), n - m - delay, int(0.5 * RATE)):
        burst = rng.standard_normal(240) * np.exp(-np.arange(240) / 60)
        x[start : start + 240, 0] += 8000 * burst
        x[start + delay : start + delay + 240, 1] += 8000 * burst
        x[start : start + m] += 1500 * decay[:, None] * rng.standard_normal((m, 2))
    return np.clip(x, -32768, 32767).astype(np.int16)


def test_claps_under_a_louder_steady_noise_give_the_order_from_their_onsets():
    quiet, _ = _rig()
    prompt = _claps(15)
    order = _by_item(sound_verdicts(quiet, prompt, RATE, a=A, c=C))["channels: order"]
    assert order.status == "ok" and "tau = +313 us" in order.value and "onsets agree" in order.value  # 15 samples
    swapped = _by_item(sound_verdicts(quiet[:, ::-1], prompt[:, ::-1], RATE, a=A, c=C))["channels: order"]
    assert swapped.status == "fail" and "tau = -313 us" in swapped.value


def test_onsets_are_the_starts_of_the_claps_once_each():
    prompt = _claps(15)
    found = onsets(prompt, RATE) / RATE
    starts = 0.2 + 0.5 * np.arange(len(found))
    assert len(found) == 7 and np.all(np.abs(found - starts) <= 0.005)  # within one onset frame
    steady = np.random.default_rng(0).normal(0, 3000, (4 * RATE, 2)).astype(np.int16)
    assert len(onsets(steady, RATE)) == 0


def test_claps_that_clip_briefly_fail_and_one_knock_only_warns():
    quiet, prompt = _rig()
    prompt[:, 0] //= 10
    for k in range(5):  # five claps, 30 samples at full scale each: 0.02 % of the samples
        prompt[10000 * (k + 1) : 10000 * (k + 1) + 30, 0] = 32767
    assert _by_item(sound_verdicts(quiet, prompt, RATE, a=A, c=C))["left (0): clipping"].status == "fail"
    prompt[:, 0] = np.clip(prompt[:, 0], -32000, 32000)
    prompt[10000:10030, 0] = 32767  # one knock on the robot
    assert _by_item(sound_verdicts(quiet, prompt, RATE, a=A, c=C))["left (0): clipping"].status == "warning"


def test_a_channel_far_below_a_clipping_one_is_not_called_dead():
    quiet, prompt = _rig()
    loud = np.clip(prompt[:, 1].astype(np.int64) * 100, -32768, 32767)
    quiet[:, 0] //= 30
    prompt[:, 0] //= 30  # 30 dB quiet, the other 40 dB loud: the gains, not a dead microphone
    prompt[:, 1] = loud.astype(np.int16)
    verdicts = _by_item(sound_verdicts(quiet, prompt, RATE, a=A, c=C))
    assert verdicts["right (1): clipping"].status == "fail"
    assert verdicts["left (0): signal"].status != "fail" if "left (0): signal" in verdicts else True
    assert "left (0): level" in verdicts


def test_densest_finds_the_source_among_reflections_that_pull_the_median_off():
    rng = np.random.default_rng(4)
    taus = np.concatenate([rng.normal(5e-4, 5e-6, 10), rng.uniform(-2e-3, 2e-4, 14)])  # most reflections on one side
    tau, share = densest(taus)
    assert tau == pytest.approx(5e-4, abs=1e-5) and share == pytest.approx(10 / 24, abs=0.05)
    assert agreement(taus)[1] < share  # the median-centred share loses part of the group
