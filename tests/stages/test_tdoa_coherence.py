"""TDOA stage, issue 11 front end: overlapping analysis frames, a context of past windows, coherence
weights (MSC, CDR), checked against a brute-force computation and for streaming == batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.signal import get_window

from soundservo.errors import BadInput
from soundservo.stages._gcc import _direct_share, gcc_windows, pick_peaks
from soundservo.stages.base import run_stage
from soundservo.stages.tdoa import TdoaConfig, TdoaStage, tdoa_of_signal
from tests.stages.test_tdoa import tdoa_audio_messages, tdoa_delayed_pair

FS = 16000
PAPER = {"taper": "rect", "pooling": "max", "analysis_frame": None, "frame_overlap": 0.0, "context": 1,
         "weighting": "phat", "onset_frames": 0, "context_decay": 1.0}  # fmt: skip


def _brute_force_window(x: np.ndarray, k: int, cfg: TdoaConfig, lags: np.ndarray) -> np.ndarray:
    """GCC of window k of x (stream from sample 0, silence before) written out from the definitions.

    Frames of F samples every S samples, the last one ending at the window's end (or before it when
    the window hop is not a multiple of S), M of them back in time; full complex DFT per frame; sums
    over frames with loops; MSC and CDR from their textbook formulas; the correlation as a sum of
    cosines at any lag (samples), normalised by the weights' sum.
    """
    plan = cfg.plan()
    f, s, m, lead = plan.frame, plan.step, plan.frames, cfg.onset_frames
    xl = np.concatenate([np.zeros((10 * plan.window, 2)), x])
    off = 10 * plan.window
    end_last = plan.window + ((k * plan.hop) // s) * s  # end of the latest frame
    taper = np.ones(f) if cfg.taper == "rect" else get_window("hann", f)
    spectra = []
    for i in range(-lead, m):  # the onset weights' L reference frames first
        seg = xl[off + end_last - (m - 1 - i) * s - f : off + end_last - (m - 1 - i) * s]
        spectra.append([np.fft.fft(seg[:, 0] * taper, plan.nfft), np.fft.fft(seg[:, 1] * taper, plan.nfft)])
    spectra = np.array(spectra)  # (L + M, 2, nfft)
    onset = np.ones((m, plan.nfft // 2 + 1))  # the onset weight of each of the M frames and bin
    if lead:
        width = round(1000.0 * plan.nfft / FS)  # 1 kHz bands of bins from bin 0
        power = (np.abs(spectra[:, :, : plan.nfft // 2 + 1]) ** 2).sum(axis=1)  # (L + M, bins)
        for i in range(m):
            for b in range(plan.nfft // 2 + 1):
                band = slice(b // width * width, b // width * width + width)
                now = power[lead + i, band].sum()
                ref = np.mean([power[lead + i - j, band].sum() for j in range(1, lead + 1)])
                onset[i, b] = max(0.0, 1.0 - ref / now) if now > 0 else 0.0
        spectra = spectra[lead:]
    # each older window of the context weighs context_decay times the next (frames counted per window)
    age = [(m - 1 - i) // max(1, plan.window // s) for i in range(m)]
    decay = np.array([cfg.context_decay**a for a in age])
    half = plan.nfft // 2
    pooled = spectra[m - plan.pool_frames :]
    pooled_decay = decay[m - plan.pool_frames :]
    phi = np.empty(half + 1, complex)
    weight = np.ones(half + 1)
    pooled_onset = onset[m - plan.pool_frames :]
    for b in range(half + 1):
        cross = pooled[:, 1, b] * pooled[:, 0, b].conj() * pooled_onset[:, b]
        if cfg.pooling == "sum":
            phi[b] = (cross * pooled_decay).sum() / len(cross)
        else:
            phi[b] = cross[np.argmax(np.abs(cross))]  # max pooling ignores the decay
        s_ll = sum(decay[i] * abs(spectra[i, 0, b]) ** 2 for i in range(m))
        s_rr = sum(decay[i] * abs(spectra[i, 1, b]) ** 2 for i in range(m))
        s_rl = sum(decay[i] * spectra[i, 1, b] * spectra[i, 0, b].conj() for i in range(m))
        gamma = s_rl / np.sqrt(s_ll * s_rr)
        if cfg.weighting == "msc":
            weight[b] = abs(gamma) ** 2
        elif cfg.weighting == "cdr":
            gn = np.sinc(2 * b * FS / plan.nfft * cfg.d / cfg.c)
            g2, re = min(abs(gamma) ** 2, 1 - 1e-6), gamma.real
            cdr = (gn * re - g2 - np.sqrt(gn**2 * re**2 - gn**2 * g2 + gn**2 - 2 * gn * re + g2)) / (g2 - 1)
            weight[b] = max(cdr, 0.0) / (1 + max(cdr, 0.0))
    weight = weight**cfg.coherence_power
    g = phi / np.abs(phi) * weight
    total = g[0].real + g[half].real * np.cos(np.pi * lags)
    for b in range(1, half):
        total = total + 2 * (g[b] * np.exp(2j * np.pi * b * lags / plan.nfft)).real
    return total / (weight[0] + weight[half] + 2 * weight[1:half].sum())


@pytest.mark.parametrize(
    "values",
    [
        {"analysis_frame": 256 / FS, "frame_overlap": 0.5, "context": 3, "weighting": "msc"},
        {"analysis_frame": 170 / FS, "frame_overlap": 0.5, "context": 2, "weighting": "cdr", "pooling": "max"},
        {"analysis_frame": 256 / FS, "frame_overlap": 0.5, "context": 3, "weighting": "msc", "pool_context": False},
        {"analysis_frame": 340 / FS, "frame_overlap": 0.75, "context": 1, "weighting": "phat", "hop": 300 / FS},
        {"analysis_frame": 200 / FS, "frame_overlap": 0.3, "context": 3, "weighting": "msc", "coherence_power": 2.0},
        {"analysis_frame": 340 / FS, "frame_overlap": 0.5, "context": 4, "weighting": "msc", "context_decay": 1.0},
        {},  # the defaults (onset weights over 4 frames, decay 0.7)
        {"onset_frames": 2, "pooling": "max", "context": 2},
        {"onset_frames": 3, "weighting": "phat"},
    ],
)
def test_correlation_matches_brute_force(values: dict) -> None:
    cfg = TdoaConfig(**values)
    plan = cfg.plan()
    x = tdoa_delayed_pair(8 * plan.window, FS, 3.3 / FS, 5, seed=9)
    x[: 2 * plan.window] *= np.linspace(0.1, 1, 2 * plan.window)[:, None]
    stream_x = np.concatenate([np.zeros((plan.lead, 2)), x])
    _, corr = gcc_windows(stream_x, plan)
    grid = np.arange(-plan.max_lag, plan.max_lag + 1) / plan.padding
    for k in [0, 1, 3, 5]:
        # single-precision kernel (stages/_gcc.py SPECTRAL): ~1e-7 of the score's scale of 1
        np.testing.assert_allclose(corr[k], _brute_force_window(x, k, cfg, grid), rtol=0, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    cdr=st.floats(0.0, 100.0),
    phase=st.floats(-np.pi, np.pi),
    diffuse=st.floats(-0.2, 0.99),
)
def test_direct_share_recovers_the_cdr_of_the_model(cdr: float, phase: float, diffuse: float) -> None:
    # Schwarz and Kellermann's model: Gamma_x = (CDR Gamma_s + Gamma_n) / (CDR + 1), |Gamma_s| = 1;
    # the DOA-independent estimator is exact on it, so the direct share is CDR / (1 + CDR).
    gamma = (cdr * np.exp(1j * phase) + diffuse) / (cdr + 1)
    share = _direct_share(np.array([[gamma]]), np.array([diffuse]))[0, 0]
    if abs(gamma) ** 2 < 1 - 1e-4:  # the estimator keeps |Gamma| below 1 (a pure plane wave)
        assert share == pytest.approx(cdr / (1 + cdr), abs=1e-6)
    assert 0.0 <= share <= 1.0


def test_diffuse_and_incoherent_fields_weigh_nothing() -> None:
    gn = np.array([0.9, 0.3, 0.0, -0.2])
    assert np.allclose(_direct_share(gn[None, :].astype(complex), gn), 0.0, atol=1e-9)


STREAM_CASES = [
    {"analysis_frame": 256 / FS, "frame_overlap": 0.5, "context": 3, "weighting": "msc", "gate_score": 0.3},
    {"analysis_frame": 170 / FS, "frame_overlap": 0.5, "context": 2, "weighting": "cdr", "onset_frames": 2},
    {"analysis_frame": 256 / FS, "frame_overlap": 0.5, "context": 3, "hop": 400 / FS, "pooling": "max"},
    {"analysis_frame": 128 / FS, "frame_overlap": 0.0, "context": 2, "hop": 1300 / FS, "weighting": "msc"},
]


@settings(max_examples=12, deadline=None)
@example(blocks=[1], case=0).via("one sample per message")
@example(blocks=[256], case=2).via("the capture's default frame, hop not a multiple of the frame step")
@given(
    blocks=st.lists(st.integers(1, 3000), min_size=1, max_size=6),
    case=st.integers(0, len(STREAM_CASES) - 1),
)
def test_stage_block_by_block_equals_the_batch_path(blocks: list[int], case: int) -> None:
    rate = 48000
    blocks = [b if b > 40 or i % 2 else b + 40 for i, b in enumerate(blocks)]
    cfg = TdoaConfig(gate_floor_db=3.0, **STREAM_CASES[case])
    x = tdoa_delayed_pair(rate // 2, rate, 0.0004, 10, seed=8)
    x[: rate // 8] *= 0.01
    msgs = tdoa_audio_messages(x, rate, blocks)
    out = [m.record for m in run_stage(TdoaStage(cfg), msgs)]
    ref = tdoa_of_signal(np.concatenate([m.record.samples for m in msgs]) / 32768.0, rate, cfg)
    assert len(out) > 5 and out == ref  # bit-identical
    # the windows (stamps, energies) are those of the paper's path: only what is inside them changed
    paper = tdoa_of_signal(
        np.concatenate([m.record.samples for m in msgs]) / 32768.0,
        rate,
        dataclasses.replace(cfg, **PAPER),
    )
    assert [p.stamp for p in out] == [p.stamp for p in paper]
    assert [p.energy for p in out] == [p.energy for p in paper]


def test_window_length_is_unchanged_by_the_analysis_frames() -> None:
    # The simulator steps by frames * frame_length: the window must stay 10 x 256 samples at 48 kHz.
    cfg = TdoaConfig(analysis_frame=256 / FS, frame_overlap=0.5, context=3)
    assert cfg.window_length == pytest.approx(2560 / 48000)
    assert cfg.plan().window == TdoaConfig(**PAPER).plan().window == 850
    assert cfg.plan().step == 128 and cfg.plan().frame == 256


def test_defaults_on_exact_delays_rms_below_005_sample() -> None:
    cfg = TdoaConfig()
    errors = []
    for i, beta in enumerate(np.radians(np.linspace(-90, 90, 19))):
        tau = cfg.a * np.sin(beta)
        peaks = tdoa_of_signal(tdoa_delayed_pair(FS, FS, tau, 20, seed=i), FS, cfg)
        errors += [(p.tdoa[0] - tau) * FS for p in peaks[cfg.context :]]  # after the context fills
    assert np.sqrt(np.mean(np.square(errors))) < 0.05


def test_coherence_score_is_near_one_for_a_pure_delay_and_low_for_noise() -> None:
    cfg = TdoaConfig(analysis_frame=256 / FS, frame_overlap=0.5, context=3, weighting="msc")
    plan = cfg.plan()
    x = tdoa_delayed_pair(12 * plan.window, FS, 4 / FS, 40, seed=3)
    _, score = pick_peaks(gcc_windows(np.concatenate([np.zeros((plan.lead, 2)), x]), plan)[1], plan)
    assert np.all(score[3:, 0] > 0.9)
    noise = np.random.default_rng(4).standard_normal((12 * plan.window, 2))
    _, noise_score = pick_peaks(gcc_windows(np.concatenate([np.zeros((plan.lead, 2)), noise]), plan)[1], plan)
    assert np.all(noise_score[3:, 0] < 0.5)


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"frame_overlap": 1.0}, r"frame_overlap must be in \[0, 1\), got 1\.0"),
        ({"context": 0}, "context must be >= 1"),
        ({"weighting": "ml"}, "weighting must be"),
        ({"analysis_frame": 0.0001}, "analysis_frame must be >= 8 samples"),
        ({"coherence_power": 0}, "coherence_power must be > 0"),
        ({"gate_score": -0.1}, "gate_score must be >= 0"),
    ],
)
def test_config_rejects_bad_values(values: dict, match: str) -> None:
    with pytest.raises(BadInput, match=match):
        TdoaConfig(**values)


def test_score_gate_empties_incoherent_windows_only() -> None:
    rng = np.random.default_rng(11)
    n = 40 * 850
    x = tdoa_delayed_pair(n, FS, 5 / FS, 30, seed=2)
    x[n // 2 :] = 0.1 * rng.standard_normal((n - n // 2, 2))  # the second half: incoherent noise
    cfg = TdoaConfig(gate_score=0.5)
    gated, ungated = tdoa_of_signal(x, FS, cfg), tdoa_of_signal(x, FS, dataclasses.replace(cfg, gate_score=None))
    for g, u in zip(gated, ungated, strict=True):
        assert (g.tdoa.size > 0) == (u.score[0] >= 0.5)  # the gate is exactly a floor on the best score
        if g.tdoa.size:
            assert g == u
    half = len(gated) // 2
    assert all(g.tdoa.size for g in gated[3 : half - 1])  # the source (context full, before the noise)
    assert sum(g.tdoa.size > 0 for g in gated[half + 3 :]) <= 1  # noise: next to nothing kept
