"""TDOA stage: resampler, GCC-PHAT kernel against brute force, accuracy on exact delays, streaming."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.signal import get_window, resample_poly

from soundservo.config import build_config, config_dict
from soundservo.errors import BadInput
from soundservo.log.records import Audio, Message, TdoaPeaks
from soundservo.pipeline import preset_config
from soundservo.stages._gcc import gcc_windows, pick_peaks
from soundservo.stages.base import run_stage
from soundservo.stages.tdoa import (
    MIN_SEPARATION,
    PEAKS_TOPIC,
    StreamingResampler,
    TdoaConfig,
    TdoaStage,
    tdoa_of_signal,
)

FS = 16000
# The paper's frames (85 contiguous samples, one window, PHAT) with this module's pooling and taper.
PAPER_FRAMES = {
    "analysis_frame": None,
    "frame_overlap": 0.0,
    "context": 1,
    "weighting": "phat",
    "pooling": "max",
    "onset_frames": 0,
    "context_decay": 1.0,
    "gate_score": None,
}


def paper_frames(**values: object) -> TdoaConfig:
    """TdoaConfig with the paper's frames (the kernel tests below check the paper's equations)."""
    return TdoaConfig(**{**PAPER_FRAMES, **values})  # type: ignore[arg-type]


def tdoa_delayed_pair(n: int, rate: int, tau: float, snr_db: float, seed: int) -> np.ndarray:
    """White noise at the left microphone and the same delayed by tau (s) at the right, plus noise.

    The delay is exact for the periodic band-limited signal (a phase ramp on its whole-signal DFT), so
    the truth is known to machine precision at any fractional delay.
    """
    rng = np.random.default_rng(seed)
    s = rng.standard_normal(n)
    f = np.fft.rfftfreq(n, 1.0 / rate)
    right = np.fft.irfft(np.fft.rfft(s) * np.exp(-2j * np.pi * f * tau), n)
    x = 0.1 * np.stack([s, right], axis=1)
    return x + 0.1 * 10 ** (-snr_db / 20) * rng.standard_normal((n, 2))


def tdoa_audio_messages(x: np.ndarray, rate: int, blocks: list[int]) -> list[Message]:
    """int16 /audio messages of x cut into the given block sizes (cycled), stamps on the sample clock."""
    xi = np.round(np.clip(x, -1, 1) * 32767).astype(np.int16)
    msgs, i, b = [], 0, 0
    while i < len(xi):
        n = blocks[b % len(blocks)]
        a = Audio(round(i * 1e9 / rate), rate, xi[i : i + n])
        msgs.append(Message("/audio", a.stamp, a))
        i, b = i + n, b + 1
    return msgs


# ---------------------------------------------------------------- configuration


def test_config_at_the_paper_preset_is_the_papers_and_the_defaults_keep_its_window() -> None:
    cfg = preset_config(TdoaConfig, "paper")
    assert (cfg.taper, cfg.weighting, cfg.context, cfg.gate_score) == ("rect", "phat", 1, None)
    plan = cfg.plan()
    assert (cfg.rate, cfg.frames, cfg.pooling, cfg.d, cfg.c) == (16000, 10, "max", 0.31, 343.0)
    assert plan.frame == 85 and plan.window == 850 and plan.hop == 850  # 256 samples at 48 kHz
    assert plan.frames == 10 and plan.step == 85  # ten contiguous frames per window
    assert cfg.a == pytest.approx(0.00090379, abs=1e-8)
    assert plan.nfft >= plan.frame + cfg.a * FS  # no circular wrap-around inside the searched lags
    # the defaults (issue 11): the same window, 340-sample frames every 170 samples over 3 windows
    plan = TdoaConfig().plan()
    assert (plan.window, plan.hop, plan.frame, plan.step, plan.frames) == (850, 850, 340, 170, 15)
    assert plan.nfft >= plan.frame + TdoaConfig().a * FS and plan.weighting == "msc"


@settings(max_examples=30, deadline=None)
@given(
    st.fixed_dictionaries(
        {
            "frames": st.integers(1, 20),
            "pooling": st.sampled_from(["max", "sum"]),
            "padding": st.integers(1, 16),
            "hop": st.none() | st.floats(1e-3, 0.2),
            "band": st.none() | st.tuples(st.floats(0, 3000), st.floats(3500, 8000)),
            "gate_dbfs": st.none() | st.floats(-120, 0),
            "taper": st.sampled_from(["hann", "rect"]),
            "onset_frames": st.integers(0, 4),
        }
    )
)
def test_config_round_trips_through_a_mapping(values: dict) -> None:
    cfg = TdoaConfig(**values)
    assert build_config(TdoaConfig, ("log", config_dict(cfg))) == cfg


def test_config_from_toml_style_keys() -> None:
    cfg = build_config(TdoaConfig, ("t.toml [tdoa]", {"pooling": "sum", "gate-dbfs": -40, "padding": 8, "d": 0.2}))
    assert (cfg.pooling, cfg.gate_dbfs, cfg.padding, cfg.d) == ("sum", -40.0, 8, 0.2)


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"poolng": "max"}, "unknown setting 'poolng'"),
        ({"pooling": "mean"}, "pooling: expected one of 'max', 'sum', got 'mean'"),
        ({"rate": 4000}, "rate must be >= 8000"),
        ({"padding": 2.5}, "padding: expected an integer, got 2.5"),
        ({"d": "far"}, "d: expected a number, got 'far'"),
        ({"nfft": 64, "analysis_frame": None}, "nfft 64 < frame 85"),
        ({"band": [9000, 10000]}, "holds no FFT bin"),
        ({"onset_frames": -1}, "onset_frames must be >= 0"),
    ],
)
def test_config_rejects_bad_values(values: dict, match: str) -> None:
    with pytest.raises(BadInput, match=match):
        build_config(TdoaConfig, ("t.toml [tdoa]", values)).plan()


# ---------------------------------------------------------------- resampler


@pytest.mark.parametrize("rate_in", [8000, 22050, 32000, 44100, 48000, 96000])
def test_resampler_equals_scipy_resample_poly_on_the_whole_signal(rate_in: int) -> None:
    # 20003 samples: several of the decimating resampler's GEMM blocks (1408 outputs each at 48 kHz)
    x = np.random.default_rng(3).standard_normal((20003, 2))
    r = StreamingResampler(rate_in, FS)
    y = np.concatenate([r.process(x), r.flush()])
    ref = resample_poly(x, r.up, r.down, axis=0)
    assert y.shape == ref.shape
    # float32 arithmetic over ~60-600 taps: a few 1e-7 of the signal's scale (~4 here); a wrong tap,
    # phase or alignment is off by more than 1e-2.
    np.testing.assert_allclose(y, ref, rtol=0, atol=2e-6 * np.abs(ref).max())


@settings(max_examples=25, deadline=None)
@given(
    rate_in=st.sampled_from([8000, 11025, 44100, 48000]),
    cuts=st.lists(st.integers(0, 3000), min_size=1, max_size=8),
)
def test_resampler_streaming_is_block_size_independent(rate_in: int, cuts: list[int]) -> None:
    x = np.random.default_rng(4).standard_normal((3000, 2))
    whole = StreamingResampler(rate_in, FS)
    ref = np.concatenate([whole.process(x), whole.flush()])
    part = StreamingResampler(rate_in, FS)
    edges = [0, *sorted(cuts), len(x)]
    y = np.concatenate([part.process(x[a:b]) for a, b in itertools.pairwise(edges)] + [part.flush()])
    assert np.array_equal(y, ref)  # exactly: each output is the same fixed-order sum


@settings(max_examples=25, deadline=None)
@given(
    rate_in=st.sampled_from([32000, 48000, 96000]),
    cuts=st.lists(st.integers(0, 20000), min_size=1, max_size=12),
)
@example(rate_in=48000, cuts=list(range(0, 20000, 256)))  # a live capture's 256-sample messages
def test_resampler_decimation_over_many_blocks_is_cut_independent_and_immediate(rate_in: int, cuts: list[int]) -> None:
    """Integer decimation (GEMMs over fixed blocks of rows): the same bits however the input is cut,
    across block boundaries, and every output comes out in the call that brings its last input."""
    x = np.random.default_rng(5).standard_normal((20000, 2)).astype(np.float32)
    whole = StreamingResampler(rate_in, FS)
    ref = np.concatenate([whole.process(x), whole.flush()])
    part = StreamingResampler(rate_in, FS)
    edges, out = [0, *sorted(cuts), len(x)], []
    for a, b in itertools.pairwise(edges):
        out.append(part.process(x[a:b]))
        # output j needs inputs up to (j + offset) * down: all of them have arrived, the next has not
        complete = max(0, (b - 1) // part.down - part._offset + 1)
        assert sum(len(y) for y in out) == complete
    y = np.concatenate([*out, part.flush()])
    assert np.array_equal(y, ref)


def test_resampler_scale_is_exact_for_int16() -> None:
    """int16 samples with scale 1 / 32768 give the same bits as the float samples x / 32768."""
    x = np.random.default_rng(6).integers(-32768, 32768, (9000, 2), dtype=np.int16)
    for rate_in in (16000, 44100, 48000):
        a, b = StreamingResampler(rate_in, FS), StreamingResampler(rate_in, FS)
        ya = np.concatenate([a.process(x, 1.0 / 32768.0), a.flush()])
        yb = np.concatenate([b.process(x / 32768.0), b.flush()])
        assert np.array_equal(ya, yb)


def test_resampler_rejects_low_rates() -> None:
    with pytest.raises(BadInput, match="below the minimum of 8000 Hz"):
        StreamingResampler(7999, FS)


# ---------------------------------------------------------------- kernel against brute force


def _brute_force_gcc(window: np.ndarray, cfg: TdoaConfig, lags: np.ndarray) -> np.ndarray:
    """Paper eq. 17-19 written out bin by bin (full complex DFT, loops), evaluated at any lags (samples)."""
    plan = cfg.plan()
    taper = get_window("hann", plan.frame)
    frames = window.reshape(plan.frames, plan.frame, 2) * taper[None, :, None]
    xl = np.fft.fft(frames[:, :, 0], plan.nfft)
    xr = np.fft.fft(frames[:, :, 1], plan.nfft)
    cross = xr * xl.conj()  # tau = t_right - t_left
    half = plan.nfft // 2
    phi = np.empty(half + 1, complex)
    for b in range(half + 1):
        phi[b] = cross[:, b].mean() if cfg.pooling == "sum" else cross[np.argmax(np.abs(cross[:, b])), b]
    g = phi / np.abs(phi)
    lags = np.asarray(lags, dtype=np.float64)
    total = g[0].real + g[half].real * np.cos(np.pi * lags)
    for b in range(1, half):
        total = total + 2 * (g[b] * np.exp(2j * np.pi * b * lags / plan.nfft)).real
    return total / plan.nfft


@pytest.mark.parametrize("pooling", ["max", "sum"])
def test_correlation_matches_brute_force(pooling: str) -> None:
    cfg = paper_frames(pooling=pooling)
    plan = cfg.plan()
    x = tdoa_delayed_pair(plan.window, FS, 3.3 / FS, 10, seed=5)
    _, corr = gcc_windows(x, plan)
    grid = np.arange(-plan.max_lag, plan.max_lag + 1) / plan.padding
    # The kernel works in single precision (stages/_gcc.py SPECTRAL): ~1e-7 of the correlation's scale of 1;
    # a wrong formula is off by far more.
    np.testing.assert_allclose(corr[0], _brute_force_gcc(x, cfg, grid), rtol=0, atol=1e-6)


def test_refined_best_peak_is_the_dense_maximum() -> None:
    # The parabola through three grid points (step 1/4 sample) against a dense brute-force search.
    cfg = paper_frames()
    plan = cfg.plan()
    for seed, delay in enumerate([-11.37, -2.5, 0.21, 6.83, 13.9]):
        x = tdoa_delayed_pair(plan.window, FS, delay / FS, 20, seed=seed)
        tdoa, _ = pick_peaks(gcc_windows(x, plan)[1], plan)
        dense = np.arange(-15, 15, 1 / 512)
        best = dense[np.argmax(_brute_force_gcc(x, cfg, dense))]
        assert tdoa[0, 0] * FS == pytest.approx(best, abs=0.03)


def test_peaks_are_best_first_separated_and_within_a() -> None:
    cfg = TdoaConfig(gate_dbfs=None)
    x = tdoa_delayed_pair(20 * 850, FS, 0.0005, 0, seed=6)
    x[:, 1] += 0.3 * np.roll(x[:, 0], 3)  # a second, weaker coherent path
    for p in tdoa_of_signal(x, FS, cfg):
        assert 1 <= p.tdoa.size <= cfg.peaks
        assert np.all(np.diff(p.score) <= 0)
        assert np.all(np.abs(p.tdoa) <= cfg.a)
        gaps = np.abs(p.tdoa[:, None] - p.tdoa[None, :])[np.triu_indices(p.tdoa.size, 1)]
        assert np.all(gaps >= MIN_SEPARATION * 0.5)  # grid separation, minus parabola shifts <= 1/2 step


# ---------------------------------------------------------------- accuracy and sign


def test_sign_convention_source_on_the_left_gives_positive_tau() -> None:
    # Left microphone hears first (right is delayed): SPEC section 1 says tau = t_right - t_left > 0.
    x = tdoa_delayed_pair(8000, FS, 0.0, 30, seed=7)
    x[:, 1] = np.roll(x[:, 0], 5)
    peaks = tdoa_of_signal(x, FS)
    assert all(p.tdoa[0] == pytest.approx(5 / FS, abs=0.05 / FS) for p in peaks)
    assert all(p.tdoa[0] < 0 for p in tdoa_of_signal(x[:, ::-1], FS))


@pytest.mark.parametrize("pooling", ["max", "sum"])
@pytest.mark.parametrize("rate", [16000, 48000])
def test_exact_delays_at_20_db_rms_below_005_sample(pooling: str, rate: int) -> None:
    cfg = TdoaConfig(pooling=pooling)
    errors = []
    for i, beta in enumerate(np.radians(np.linspace(-90, 90, 37))):
        tau = cfg.a * np.sin(beta)
        peaks = tdoa_of_signal(tdoa_delayed_pair(rate, rate, tau, 20, seed=i), rate, cfg)
        assert len(peaks) == 18 and all(p.tdoa.size for p in peaks)
        errors += [(p.tdoa[0] - tau) * FS for p in peaks]
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert rms < 0.05, f"RMS error {rms:.4f} samples"


# ---------------------------------------------------------------- stage: streaming, stamps, gate


def test_kernel_gives_the_same_numbers_for_one_window_or_many() -> None:
    plan = paper_frames().plan()
    x = tdoa_delayed_pair(40 * plan.window, FS, 0.0002, 10, seed=12)
    energy, corr = gcc_windows(x, plan)
    for i in [0, 1, 17, 39]:
        e1, c1 = gcc_windows(x[i * plan.window : (i + 1) * plan.window], plan)
        assert np.array_equal(e1, energy[i : i + 1]) and np.array_equal(c1, corr[i : i + 1])


def test_kernel_with_onset_weights_gives_the_same_numbers_for_one_window_or_many() -> None:
    plan = paper_frames(onset_frames=3).plan()
    assert plan.lead == 3 * plan.frame and plan.onset_band == 8  # 1 kHz bands of the 128-point frames
    x = tdoa_delayed_pair(plan.lead + 40 * plan.window, FS, 0.0002, 10, seed=12)
    x[: 10 * plan.window] *= (np.arange(10 * plan.window) % 800 < 400)[:, None]  # onsets
    energy, corr = gcc_windows(x, plan)
    assert energy.size == 40
    for i in [0, 1, 17, 39]:
        e1, c1 = gcc_windows(x[i * plan.window : (i + 1) * plan.window + plan.lead], plan)
        assert np.array_equal(e1, energy[i : i + 1]) and np.array_equal(c1, corr[i : i + 1])
    # the weights matter: the same windows without them differ
    assert not np.allclose(corr, gcc_windows(x[plan.lead :], paper_frames().plan())[1])


@settings(max_examples=15, deadline=None)
@example(blocks=[1], pooling="max", onset=0).via("one sample per message")
@example(blocks=[256], pooling="sum", onset=0).via("the capture's default frame")
@example(blocks=[1], pooling="max", onset=3).via("one sample per message, onset weights")
@example(blocks=[256], pooling="sum", onset=1).via("the capture's default frame, onset weights")
@given(
    blocks=st.lists(st.integers(1, 3000), min_size=1, max_size=6),
    pooling=st.sampled_from(["max", "sum"]),
    onset=st.sampled_from([0, 1, 3]),
)
def test_stage_block_by_block_equals_the_batch_path(blocks: list[int], pooling: str, onset: int) -> None:
    rate = 48000
    blocks = [b if b > 40 or i % 2 else b + 40 for i, b in enumerate(blocks)]  # tiny blocks, not only tiny
    cfg = TdoaConfig(pooling=pooling, gate_floor_db=3.0, onset_frames=onset)
    x = tdoa_delayed_pair(rate // 2, rate, 0.0004, 10, seed=8)
    x[: rate // 8] *= 0.01  # quiet start so the gates act on some windows
    msgs = tdoa_audio_messages(x, rate, blocks)
    out = list(run_stage(TdoaStage(cfg), msgs))
    xi = np.concatenate([m.record.samples for m in msgs]) / 32768.0
    ref = tdoa_of_signal(xi, rate, cfg)
    assert [m.record for m in out] == ref  # bit-identical, not merely close
    assert all(m.topic == PEAKS_TOPIC and m.log_time == m.record.stamp for m in out)


@pytest.mark.parametrize("hop", [400, 1300])
def test_onset_weights_stream_with_overlapping_and_spaced_windows(hop: int) -> None:
    rate = 48000
    cfg = TdoaConfig(hop=hop / FS, onset_frames=2)
    x = tdoa_delayed_pair(rate // 2, rate, -0.0003, 10, seed=5)
    msgs = tdoa_audio_messages(x, rate, [256, 1000, 7])
    out = [m.record for m in run_stage(TdoaStage(cfg), msgs)]
    ref = tdoa_of_signal(np.concatenate([m.record.samples for m in msgs]) / 32768.0, rate, cfg)
    assert len(out) > 5 and out == ref
    # the first window's lead is silence; the windows (and their stamps) are those of the paper's path
    plain = tdoa_of_signal(np.concatenate([m.record.samples for m in msgs]) / 32768.0, rate, TdoaConfig(hop=hop / FS))
    assert [p.stamp for p in out] == [p.stamp for p in plain]
    assert [p.energy for p in out] == [p.energy for p in plain]


def burst_pair_with_late_reflection(n: int, seed: int) -> np.ndarray:
    """25 ms white-noise bursts with 25 ms pauses at 16 kHz, heard directly at tau = +6 samples and,
    12.5 ms later, through a reflection 1.3 times stronger at tau = -5 samples (so the reflection's
    frames outweigh the direct sound's in every window), plus independent noise 20 dB down."""
    rng = np.random.default_rng(seed)
    s = rng.standard_normal(n) * (np.arange(n) % 800 < 400)

    def delayed(k: int) -> np.ndarray:
        return np.concatenate([np.zeros(k), s[: n - k]])

    left = delayed(20) + 1.3 * delayed(220)
    right = delayed(26) + 1.3 * delayed(215)
    return 0.05 * np.stack([left, right], axis=1) + 0.005 * rng.standard_normal((n, 2))


@pytest.mark.parametrize("pooling", ["max", "sum"])
def test_onset_weights_find_the_direct_sound_before_a_stronger_reflection(pooling: str) -> None:
    x = burst_pair_with_late_reflection(2 * FS, seed=0)

    def best_on(tau: float, onset: int) -> float:
        peaks = tdoa_of_signal(x, FS, paper_frames(pooling=pooling, onset_frames=onset))
        return float(np.mean([abs(p.tdoa[0] * FS - tau) < 0.5 for p in peaks]))

    assert best_on(-5, 0) > 0.95 and best_on(6, 0) < 0.05  # the paper's front end: the reflection
    assert best_on(6, 3) > 0.35  # with onset weights the direct sound is the best peak in many windows


@pytest.mark.parametrize("hop", [400, 850, 1300])
def test_stamps_are_window_ends_on_the_sample_clock(hop: int) -> None:
    cfg = TdoaConfig(hop=hop / FS)
    t0 = 1_700_000_000_000_000_000
    x = tdoa_delayed_pair(16000, FS, 0.0, 20, seed=9)
    peaks = tdoa_of_signal(x, FS, cfg, stamp=t0)
    ends = t0 + np.round((850 + hop * np.arange(len(peaks))) / FS * 1e9).astype(np.int64)
    assert [p.stamp for p in peaks] == ends.tolist()
    assert len(peaks) == (16000 - 850) // hop + 1
    msgs = [
        Message("/audio", t0, Audio(t0, FS, np.round(x * 32767).astype(np.int16)[i : i + 333]))
        for i in range(0, 16000, 333)
    ]
    # Overlapping and gapped windows stream like the file too (stamps follow the first message's).
    streamed = [m.record for m in run_stage(TdoaStage(cfg), msgs)]
    assert streamed == tdoa_of_signal(np.concatenate([m.record.samples for m in msgs]) / 32768.0, FS, cfg, stamp=t0)


def test_silence_gives_empty_peaks_not_noise() -> None:
    x = tdoa_delayed_pair(3 * 850, FS, 0.0003, 20, seed=10)
    x[850:1700] = 0.0  # digital silence
    x[1700:] *= 1e-4  # -100 dBFS hiss
    peaks = tdoa_of_signal(x, FS)
    assert peaks[0].tdoa.size > 0
    for p in peaks[1:]:
        assert p.tdoa.size == 0 and p.score.size == 0 and p.energy < 1e-6
    assert all(p.tdoa.size == 0 for p in tdoa_of_signal(np.zeros((2000, 2)), FS, TdoaConfig(gate_dbfs=None)))


def test_relative_gate_passes_sound_above_the_running_floor() -> None:
    x = tdoa_delayed_pair(16 * 850, FS, 0.0003, 20, seed=11)
    x[: 8 * 850] *= 0.05  # 26 dB quieter: the noise floor
    gated = tdoa_of_signal(x, FS, TdoaConfig(gate_dbfs=None, gate_floor_db=10.0))
    assert [p.tdoa.size > 0 for p in gated] == [False] * 8 + [True] * 8


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("channels", [1, 3])
def test_stage_rejects_other_than_two_channels(channels: int) -> None:
    audio = Audio(0, 48000, np.zeros((256, channels), np.int16))
    with pytest.raises(BadInput, match=f"{channels} channels, expected 2"):
        TdoaStage().process(Message("/audio", 0, audio))


def test_stage_rejects_low_rate_and_rate_change() -> None:
    with pytest.raises(BadInput, match=r"sample rate 4000 Hz is below the lowest accepted, 16000 Hz"):
        TdoaStage().process(Message("/audio", 0, Audio(0, 4000, np.zeros((256, 2), np.int16))))
    stage = TdoaStage()
    stage.process(Message("/audio", 0, Audio(0, 48000, np.zeros((256, 2), np.int16))))
    with pytest.raises(BadInput, match="changed from 48000 to 44100"):
        stage.process(Message("/audio", 1, Audio(1, 44100, np.zeros((256, 2), np.int16))))


def test_stage_rejects_other_records() -> None:
    with pytest.raises(BadInput, match="expected Audio"):
        TdoaStage().process(Message("/audio", 0, TdoaPeaks(0, [], [], 0.001)))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_float_input_with_nan_is_rejected(bad: float) -> None:
    x = np.zeros((2000, 2))
    x[100, 1] = bad
    with pytest.raises(BadInput, match="NaN or infinite"):
        tdoa_of_signal(x, FS)


@pytest.mark.parametrize("shape", [(2000,), (2000, 1), (2000, 3)])
def test_batch_rejects_other_shapes(shape: tuple[int, ...]) -> None:
    with pytest.raises(BadInput, match="shape"):
        tdoa_of_signal(np.zeros(shape), FS)


def test_batch_rejects_integer_samples() -> None:
    with pytest.raises(BadInput, match="float samples"):
        tdoa_of_signal(np.zeros((2000, 2), np.int16), FS)


def test_short_and_empty_input_give_no_windows() -> None:
    energy, corr = gcc_windows(np.zeros((10, 2)), TdoaConfig().plan())
    assert energy.shape == (0,) and corr.shape[0] == 0
    assert tdoa_of_signal(np.zeros((0, 2)), 48000) == []
    assert tdoa_of_signal(np.zeros((100, 2)), 48000) == []
    assert TdoaStage().finish() == []


def test_parameters_are_the_config() -> None:
    cfg = TdoaConfig(pooling="sum", padding=8)
    assert build_config(TdoaConfig, ("log", TdoaStage(cfg).parameters())) == cfg


@given(batch=st.sampled_from([0, 1, 255, 2560, 48000, 10**6]))
@settings(max_examples=6, deadline=None)
def test_batched_input_gives_the_same_peaks(batch: int) -> None:
    rng = np.random.default_rng(4)
    s = rng.standard_normal(48000 + 5) * 0.1
    x = np.clip(np.rint(np.stack([s[5:], s[:-5]], axis=1) * 32768), -32768, 32767).astype(np.int16)
    msgs = [Message("/audio", i * 10**9 // 48000, Audio(i * 10**9 // 48000, 48000, x[i : i + 256]))
            for i in range(0, len(x), 256)]  # fmt: skip
    plain = list(run_stage(TdoaStage(TdoaConfig()), msgs))
    batched = list(run_stage(TdoaStage(TdoaConfig(), batch=batch), msgs))
    assert len(plain) == 18 and [m.record for m in plain] == [m.record for m in batched]


def test_a_gap_in_the_audio_clock_is_counted() -> None:
    x = np.zeros((256, 2), np.int16)
    stage = TdoaStage(TdoaConfig())
    stamps = [0, 5_333_333, 10_666_666, 50_000_000, 55_333_333]  # samples lost before the 4th message
    for t in stamps:
        stage.process(Message("/audio", t, Audio(t, 48000, x)))
    assert stage.clock_gaps == 1
