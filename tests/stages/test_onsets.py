"""The onset evidence of the first step: precedence (a direct sound over its echo), stationary noise,
streaming, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_harmonic import delayed

from soundservo.errors import BadInput
from soundservo.stages.init_cluster.onsets import OnsetEvidence

RATE = 16000
SAMPLE = 1.0 / RATE
GRID = np.arange(-14.5, 14.51, 0.25) * SAMPLE


def bursts(seconds: float, seed: int = 0, on: float = 0.025, off: float = 0.025) -> np.ndarray:
    """The paper's second source: white noise for `on` s, silence for `off` s, looped."""
    rng = np.random.default_rng(seed)
    n = round(seconds * RATE)
    period = round((on + off) * RATE)
    gate = (np.arange(n) % period) < round(on * RATE)
    return rng.standard_normal(n) * gate


def direct_and_echo(x: np.ndarray, tau_direct: float, tau_echo: float, lag: float, gain: float) -> np.ndarray:
    """x arriving with inter-microphone delay tau_direct, and an echo `lag` s later with tau_echo."""
    shift = round(lag * RATE)
    echo = np.r_[np.zeros(shift), x[:-shift]] * gain
    return delayed(x, tau_direct) + delayed(echo, tau_echo)


def plain_correlation(x: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The same 8 ms frames' PHAT correlation at `taus` WITHOUT onset weights (500 Hz-8 kHz): an
    independent computation of what the echo and the direct sound share when onsets are ignored."""
    n, hop = 128, 64
    starts = np.arange(0, x.shape[0] - n + 1, hop)
    spec = np.fft.rfft(x[starts[:, None] + np.arange(n)] * np.hanning(n)[None, :, None], axis=1)
    f = np.fft.rfftfreq(n, SAMPLE)
    band = (f >= 500) & (f <= 8000)
    cross = spec[:, band, 1] * np.conj(spec[:, band, 0])
    phat = (cross / np.maximum(np.abs(cross), 1e-20)).mean(axis=0)
    return np.real(np.exp(2j * np.pi * f[band][None, :] * taus[:, None]) @ phat) / band.sum()


def test_a_pure_delay_peaks_at_its_delay() -> None:
    ev = OnsetEvidence()
    ev.push(delayed(bursts(3.0), 5.3 * SAMPLE))
    c = ev.correlation(GRID)
    assert GRID[np.argmax(c)] == pytest.approx(5.3 * SAMPLE, abs=0.25 * SAMPLE)
    assert c.max() > 0.8  # every onset frame is the same pure delay


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_direct_sound_leads_its_echo(seed: int) -> None:
    """An echo as loud as the direct sound, 6 ms later, from another direction: over all frames the two
    delays are heard alike, in the frames where the power rises the direct one is twice as strong."""
    x = direct_and_echo(bursts(4.0, seed), -9.0 * SAMPLE, 7.0 * SAMPLE, lag=0.006, gain=1.0)
    taus = np.array([-9.0, 7.0]) * SAMPLE
    plain = plain_correlation(x, taus)
    assert plain[0] == pytest.approx(plain[1], rel=0.3)
    ev = OnsetEvidence()
    ev.push(x)
    direct, echo = ev.correlation(taus)
    assert direct > 2 * echo > 0


def test_a_stationary_noise_has_few_onsets() -> None:
    """Summed over the band, a white noise's frame power hardly rises: its onset weight per frame is a
    small fraction of the bursts'."""
    rng = np.random.default_rng(3)
    noise, burst = OnsetEvidence(), OnsetEvidence()
    noise.push(delayed(rng.standard_normal(3 * RATE), 2 * SAMPLE))
    burst.push(delayed(bursts(3.0), 2 * SAMPLE))
    assert noise.frames == burst.frames
    assert noise.weight < burst.weight / 3  # measured: 0.22


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=3000), min_size=1, max_size=12))
def test_streaming_equals_one_block(cuts: list[int]) -> None:
    x = direct_and_echo(bursts(1.5, 4), 3.0 * SAMPLE, -5.0 * SAMPLE, lag=0.004, gain=0.7)
    whole = OnsetEvidence()
    whole.push(x)
    parts = OnsetEvidence()
    edges = np.unique(np.clip(np.cumsum(cuts), 0, x.shape[0]))
    for block in np.split(x, edges):
        parts.push(block)
    assert parts.frames == whole.frames
    np.testing.assert_allclose(parts.correlation(GRID), whole.correlation(GRID), atol=1e-12)


def test_silence_and_no_audio_give_zeros() -> None:
    ev = OnsetEvidence()
    assert ev.weight == 0 and np.all(ev.correlation(GRID) == 0)
    ev.push(np.zeros((RATE, 2)))
    assert ev.frames > 0 and ev.weight == 0 and np.all(ev.correlation(GRID) == 0)


def test_bad_audio_is_refused() -> None:
    ev = OnsetEvidence()
    with pytest.raises(BadInput, match="2 channels"):
        ev.push(np.zeros((100, 3)))
    x = np.zeros((100, 2))
    x[5, 1] = np.nan
    with pytest.raises(BadInput, match="NaN"):
        ev.push(x)
