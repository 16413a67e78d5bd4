"""The check's sound-card verdicts on synthetic captures: a good rig passes, each fault fails its line."""

from __future__ import annotations

import numpy as np
import pytest

from soundservo.stages.check import sound_verdicts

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
