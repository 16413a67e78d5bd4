"""The voiced anchor of the first step: a synthetic voice next to louder noise, no voice, streaming."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.stages.init_cluster import constants, harmonic
from soundservo.stages.init_cluster.harmonic import HarmonicEvidence
from soundservo.stages.tdoa import StreamingResampler

RATE = 16000
SAMPLE = 1.0 / RATE
A = 0.31 / 343.0


def delayed(x: np.ndarray, tau: float, rate: int = RATE) -> np.ndarray:
    """Two channels (n, 2): x on the left, x delayed by tau (s) on the right (exact, circular)."""
    f = np.fft.rfftfreq(x.size, 1.0 / rate)
    right = np.fft.irfft(np.fft.rfft(x) * np.exp(-2j * np.pi * f * tau), x.size)
    return np.stack([x, right], axis=1)


def voice(seconds: float, rate: int = RATE, seed: int = 0) -> np.ndarray:
    """A voice-like signal: harmonics of a gliding f0 (110-190 Hz) up to 4 kHz, amplitude 1/k, in
    syllables of 150-300 ms separated by 50-150 ms pauses (so it has onsets)."""
    rng = np.random.default_rng(seed)
    n = round(seconds * rate)
    t = np.arange(n) / rate
    f0 = 150 + 40 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / rate
    x = sum(np.sin(k * phase + rng.uniform(0, 2 * np.pi)) / k for k in range(1, 26))
    env = np.zeros(n)
    i = 0
    while i < n:
        on = int(rng.uniform(0.15, 0.3) * rate)
        env[i : i + on] = np.hanning(on)[: n - i] if i + on > n else np.hanning(on)
        i += on + int(rng.uniform(0.05, 0.15) * rate)
    return x * env * (f0 * 26 < rate / 2)


def scene(seconds: float = 6.0, tau_voice: float = 6.0 * SAMPLE, tau_noise: float = -9.0 * SAMPLE,
          noise_db: float = 3.0, rate: int = RATE, seed: int = 0) -> np.ndarray:  # fmt: skip
    """A voice and a white-noise source `noise_db` louder (mean powers), each its own pure delay."""
    rng = np.random.default_rng(seed + 100)
    v = voice(seconds, rate, seed)
    w = rng.standard_normal(v.size)
    w *= np.sqrt(np.mean(v**2) / np.mean(w**2) * 10 ** (noise_db / 10))
    x = delayed(v, tau_voice, rate) + delayed(w, tau_noise, rate)
    return np.round(x / np.abs(x).max() * 0.5 * 32767).astype(np.int16)


def plain_gcc_best(x: np.ndarray) -> float:
    """The best lag (s) of one GCC-PHAT over the whole signal (an independent computation)."""
    n = 2 * x.shape[0]
    cs = np.fft.rfft(x[:, 1].astype(float), n) * np.conj(np.fft.rfft(x[:, 0].astype(float), n))
    r = np.fft.irfft(cs / np.maximum(np.abs(cs), 1e-12), 16 * n)
    lags = np.arange(-16 * 16, 16 * 16 + 1)
    return float(lags[np.argmax(r[lags % r.size])] / (16 * RATE))


@pytest.mark.parametrize(("noise_db", "bound"), [(0.0, 0.25), (3.0, 0.5)])
def test_the_voice_is_found_next_to_louder_broadband_noise(noise_db: float, bound: float) -> None:
    """The plain GCC-PHAT hears only the noise; the anchor finds the voice. The contrast term (half the
    all-bin curve subtracted) pulls the anchor away from the noise's TDOA by a fraction of a sample
    (measured: 0.07 / 0.17 / 0.34 samples at -6 / 0 / +3 dB), hence the bounds."""
    x = scene(noise_db=noise_db)
    assert plain_gcc_best(x) == pytest.approx(-9.0 * SAMPLE, abs=0.1 * SAMPLE)  # PHAT hears the noise
    ev = HarmonicEvidence(RATE, A)
    ev.push(x)
    anchor = ev.anchor(A, min_voicing=0.4)
    assert anchor.found and anchor.voicing > 0.5
    assert anchor.tdoa == pytest.approx(6.0 * SAMPLE, abs=bound * SAMPLE)
    assert anchor.frames == (x.shape[0] - constants.VOICE_FRAME) // constants.VOICE_HOP + 1


@pytest.mark.parametrize("colour", [0.0, 1.0, 2.0])
def test_noise_of_any_colour_is_no_voice(colour: float) -> None:
    """White, pink and brown noise from one direction: the voicing stays under the threshold."""
    rng = np.random.default_rng(int(colour))
    n = 6 * RATE
    f = np.fft.rfftfreq(n, 1.0 / RATE)
    f[0] = f[1]
    w = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) / f ** (colour / 2), n)
    x = delayed(w / np.abs(w).max() * 0.3, 4.0 * SAMPLE)
    ev = HarmonicEvidence(RATE, A)
    ev.push(np.round(x * 32767).astype(np.int16))
    anchor = ev.anchor(A, min_voicing=0.4)
    assert not anchor.found and anchor.voicing < 0.3


def test_no_audio_or_silence_is_no_voice() -> None:
    anchor = HarmonicEvidence(RATE, A).anchor(A, min_voicing=0.4)
    assert not anchor.found and anchor.frames == 0
    ev = HarmonicEvidence(RATE, A)
    ev.push(np.zeros((3 * RATE, 2), dtype=np.int16))  # a muted card: flat, every frame "continues"
    anchor = ev.anchor(A, min_voicing=0.4)
    assert not anchor.found and anchor.voicing == 0.0 and anchor.frames > 0


def test_bad_audio_is_refused_with_a_message() -> None:
    ev = HarmonicEvidence(RATE, A)
    with pytest.raises(BadInput, match="2 channels, got shape"):
        ev.push(np.zeros((100, 4), dtype=np.int16))
    bad = np.zeros((100, 2))
    bad[5, 1] = np.nan
    with pytest.raises(BadInput, match="NaN"):
        ev.push(bad)


def test_48_khz_audio_gives_the_same_anchor() -> None:
    x = scene(rate=48000)
    ev = HarmonicEvidence(48000, A)
    ev.push(x)
    assert ev.anchor(A, min_voicing=0.4).tdoa == pytest.approx(6.0 * SAMPLE, abs=0.25 * SAMPLE)


def test_the_zero_zone_and_the_aperture_bound_the_anchor() -> None:
    """A voice at tau = 0 (straight ahead) is found, and not taken when the tau = 0 zone is excluded;
    the anchor stays within the aperture plus one sample."""
    x = scene(tau_voice=0.0, tau_noise=9.0 * SAMPLE)
    ev = HarmonicEvidence(RATE, A)
    ev.push(x)
    assert abs(ev.anchor(A, 0.4).tdoa) <= 0.25 * SAMPLE  # (pulled off 0 by the contrast, see above)
    kept = ev.anchor(A, 0.4, exclude=0.25 * SAMPLE).tdoa
    assert abs(kept) > 0.25 * SAMPLE and abs(kept) <= A + SAMPLE


@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(1, 9000), min_size=1, max_size=12))
def test_streaming_equals_batch(cuts: list[int]) -> None:
    x = scene(seconds=2.0)
    whole = HarmonicEvidence(RATE, A)
    whole.push(x)
    parts = HarmonicEvidence(RATE, A)
    edges = np.unique(np.clip(np.cumsum(cuts), 0, x.shape[0]))
    for a, b in zip(np.r_[0, edges], np.r_[edges, x.shape[0]], strict=True):
        parts.push(x[a:b])
    assert parts.frames == whole.frames
    np.testing.assert_allclose(parts.curve()[1], whole.curve()[1], rtol=1e-9, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    power=st.lists(st.floats(1e-6, 1e3), min_size=8 * 3, max_size=8 * 12).map(
        lambda v: np.array(v[: len(v) // 3 * 3]).reshape(-1, 3)
    ),
    split=st.integers(0, 12),
)
def test_onset_weight_is_the_new_share_of_each_bins_power(power: np.ndarray, split: int) -> None:
    """Brute force: 1 - mean(power of the ONSET frames before) / power, clipped to [0, 1], frame 0 = 1,
    the same when the frames arrive in two batches."""
    ev = HarmonicEvidence(RATE, A)
    ev._recent = np.zeros((0, power.shape[1]))  # three bins instead of a frame's 257
    split = min(split, power.shape[0])
    got = np.vstack([ev._onset(power[:split]), ev._onset(power[split:])])
    want = np.empty_like(power)
    for t in range(power.shape[0]):
        before = power[max(t - constants.VOICE_ONSET, 0) : t]
        mean = before.mean(axis=0) if t else np.zeros(power.shape[1])
        want[t] = np.clip(1 - mean / power[t], 0, 1)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)  # (running sums: rounding ~1e-10)


@settings(max_examples=30, deadline=None)
@given(values=st.lists(st.floats(-50, 50), min_size=1, max_size=40), width=st.sampled_from([1, 3, 9]))
def test_moving_average_against_a_convolution(values: list[float], width: int) -> None:
    p = np.array(values)[None, :]
    half = width // 2
    want = np.convolve(np.pad(p[0], half, mode="edge"), np.ones(width) / width, mode="valid")
    np.testing.assert_allclose(harmonic._moving_average(p, width)[0], want, rtol=1e-9, atol=1e-9)


def test_a_pure_harmonic_comb_gives_its_pitch() -> None:
    """One frame of harmonics of 150 Hz: the harmonicity is highest at f0 = 150 Hz (+-2 Hz grid)."""
    t = np.arange(constants.VOICE_FRAME * 8) / RATE
    x = sum(np.sin(2 * np.pi * 150 * k * t) / k for k in range(1, 26))
    ev = HarmonicEvidence(RATE, A)
    frames = np.stack([x[: constants.VOICE_FRAME]] * 2, axis=1)[None] * ev._window[None, :, None]
    spec = np.fft.rfft(frames, axis=1)
    logp = np.log(np.abs(spec[..., 0]) ** 2 * 2 + 1e-20)
    white = logp - harmonic._moving_average(logp, constants.SMOOTH)
    hs = (white[:, ev._table] * ev._valid).sum(axis=-1) / ev._valid.sum(axis=-1)
    assert abs(constants.F0[int(np.argmax(hs[0]))] - 150) <= 2


def test_the_resampler_is_the_tdoa_stages() -> None:
    """48 kHz input goes through the same polyphase filter as the TDOA stage's (no new resampler)."""
    ev = HarmonicEvidence(48000, A)
    assert isinstance(ev._resampler, StreamingResampler) and HarmonicEvidence(RATE, A)._resampler is None


@settings(max_examples=50, deadline=None)
@given(d=st.floats(0.01, 2.0), c=st.floats(300.0, 360.0))
def test_the_lag_grid_follows_the_pair(d: float, c: float) -> None:
    """The harmonic curve's lags: a symmetric 1/4-sample grid reaching the anchor's search (A + 1 sample)
    and at most one step past A + LAG_MARGIN samples; the paper's pair has the +-1 ms grid of 64 steps."""
    a = d / c
    lags = harmonic.lag_grid(a)
    np.testing.assert_array_equal(lags, -lags[::-1])
    np.testing.assert_allclose(np.diff(lags), SAMPLE / constants.LAG_STEP, rtol=1e-9)
    assert a + constants.ANCHOR_REACH * SAMPLE <= lags[-1] < a + (constants.LAG_MARGIN + 0.25) * SAMPLE
    assert harmonic.lag_grid(A).size == 129 and harmonic.lag_grid(A)[-1] == 1e-3


def test_a_wider_pair_hears_a_voice_beyond_a_millisecond() -> None:
    """d = 0.5 m (A = 1.46 ms): a voice at 20 samples (1.25 ms, beyond 0.34 m / c = 0.99 ms) next to
    louder noise is found, by the evidence and by the first step's listener built from [model] d and c.
    Evidence built for the paper's pair refuses the wider pair's peaks instead of capping the search."""
    from soundservo.log.records import Audio
    from soundservo.stages.init_cluster import InitClusterConfig, VoiceListener

    wide = 0.5 / 343.0
    x = scene(tau_voice=20.0 * SAMPLE, tau_noise=-9.0 * SAMPLE)
    ev = HarmonicEvidence(RATE, wide)
    ev.push(x)
    anchor = ev.anchor(wide)
    assert anchor.tdoa > 0.34 / 343.0 and anchor.tdoa == pytest.approx(20.0 * SAMPLE, abs=0.5 * SAMPLE)
    listener = VoiceListener(InitClusterConfig(sources=2, d=0.5))
    listener.listen(Audio(0, RATE, x))
    assert listener.evidence is not None and listener.evidence.anchor(wide).tdoa == anchor.tdoa
    narrow = HarmonicEvidence(RATE, A)
    narrow.push(x)
    with pytest.raises(BadInput, match=r"^the peaks' A = 1457.7 us is beyond the A = 903.8 us \(d / c of \[model\]\)"):
        narrow.anchor(wide)


@settings(max_examples=25, deadline=None)
@given(d=st.floats(0.05, 1.0), frames=st.integers(1, 3), seed=st.integers(0, 2**32 - 1))
def test_the_steering_is_the_whole_matrix_product_to_the_bit(d: float, frames: int, seed: int) -> None:
    """Brute force, on random cross-spectra: each frame's curve is Re(x @ steer.T), the one plain
    product, bit for bit (one frame, the live path's case, is taken in blocks of lags), and it is the sum
    over the bins written out (an independent computation, to rounding)."""
    ev = HarmonicEvidence(RATE, d / 343.0)
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((frames, ev._steer.shape[1])) + 1j * rng.standard_normal((frames, ev._steer.shape[1]))
    x[:, rng.random(x.shape[1]) < 0.7] = 0  # mostly zeros, as a frame's harmonic bins are
    assert ev._steered(x).tobytes() == np.real(x @ ev._steer.T).tobytes()
    for i in range(frames):
        one = x[i : i + 1]
        assert ev._steered(one).tobytes() == np.real(one @ ev._steer.T).tobytes()
        written_out = (one * ev._steer).sum(axis=1).real  # numpy's own sum over the bins, no BLAS
        np.testing.assert_allclose(ev._steered(one)[0], written_out, rtol=0, atol=1e-9 * np.abs(one).sum())


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cuts=st.lists(st.integers(1, 6), min_size=1, max_size=4))
def test_the_analysis_is_the_former_one_to_the_bit(seed: int, cuts: list[int]) -> None:
    """Random two-channel spectra in batches of 1-6 frames (one at a time is the live path): every
    statistic is bit-identical to the former, plain implementation (bench/bench_harmonic.Baseline)."""
    from bench.bench_harmonic import Baseline, identical

    rng = np.random.default_rng(seed)
    bins = constants.VOICE_FRAME // 2 + 1
    spec = (rng.standard_normal((sum(cuts), bins, 2)) + 1j * rng.standard_normal((sum(cuts), bins, 2))) * (
        10.0 ** rng.uniform(-3, 3, (sum(cuts), 1, 1))
    )
    fast, plain = HarmonicEvidence(RATE, A), Baseline(RATE, A)
    for a, b in zip(np.r_[0, np.cumsum(cuts)[:-1]], np.cumsum(cuts), strict=True):
        fast._analyse(spec[a:b])
        plain._analyse(spec[a:b])
    assert identical(fast, plain)
