"""TDOA stage on real recordings with known geometry (data/multi_ssl, data/brir + data/speech)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from scipy.signal import correlate, fftconvolve, resample

from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

h5py = pytest.importorskip("h5py")

DATA = Path(__file__).resolve().parents[2] / "data"
C = 343.0
# ReSpeaker 4-mic array (data/multi_ssl/README.md), metres, channel order of the files.
MICS = np.array(
    [
        [0.02285, 0.02285, 0.005],
        [-0.02285, 0.02285, 0.005],
        [-0.02285, -0.02285, 0.005],
        [0.02285, -0.02285, 0.005],
    ]
)
# (left, right) channel pairs: four 45.7 mm sides and two 64.6 mm diagonals, both orders.
PAIRS = [(1, 0), (2, 3), (1, 2), (0, 3), (2, 0), (3, 1)]


def _multi_ssl_truth(distance: float, left: int, right: int, az_deg: float = 180.0, el_deg: float = 20.0) -> float:
    """t_right - t_left (s) from the exact source-to-microphone distances (near field included)."""
    az, el = np.radians(az_deg), np.radians(el_deg)
    source = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    t = np.linalg.norm(source + np.array([0, 0, 0.005]) - MICS, axis=1) / C
    return float(t[right] - t[left])


def _multi_ssl_errors(
    name: str, distance: float, pooling: str, gate_floor_db: float | None, gate_score: float | None = None
) -> np.ndarray:
    """|best peak - truth| (s) of every non-gated window of every pair of one recording."""
    x, rate = sf.read(DATA / "multi_ssl" / name)
    errors = []
    for left, right in PAIRS:
        cfg = TdoaConfig(
            d=float(np.linalg.norm(MICS[left] - MICS[right])),
            pooling=pooling,
            gate_floor_db=gate_floor_db,
            gate_score=gate_score,
        )
        truth = _multi_ssl_truth(distance, left, right)
        errors += [abs(p.tdoa[0] - truth) for p in tdoa_of_signal(x[:, [left, right]], rate, cfg) if p.tdoa.size]
    return np.array(errors)


def test_multi_ssl_truth_matches_the_readme_check() -> None:
    # data README: source at azimuth 180, elevation 20: t(ch0) - t(ch2) = +125.2 us far field.
    assert _multi_ssl_truth(100.0, 2, 0) == pytest.approx(125.2e-6, abs=0.1e-6)


@pytest.mark.parametrize("pooling", ["max", "sum"])
@pytest.mark.parametrize(("name", "distance"), [("a180e20_50cm.wav", 0.5), ("a180e20_250cm.wav", 2.5)])
def test_multi_ssl_windows_agree_with_the_geometry(name: str, distance: float, pooling: str) -> None:
    """Per 53 ms window (the paper's front end), windows 10 dB above the running noise floor.

    Bounds from the physics of this set-up: one sample at 16 kHz is 62.5 us and the pairs span only
    +-133 us (+-188 us for the diagonals). The truth itself is uncertain by up to ~15 us: c from 338 to
    347 m/s (15-30 degC) moves 125 us by +-2 us, and a hand-placed loudspeaker a few degrees off
    (+-5 deg) moves a broadside pair's TDOA by 133 sin(5 deg) = 12 us. The background noise of the
    recordings is loud (-28 dBFS, only 10-20 dB below the source), so some 5 ms frames are noise-led.
    Hence: median under 20 us (a third of a sample, barely above the geometric uncertainty), 90th
    percentile under 100 us (1.6 samples; a chance estimator over the aperture gives 120-240 us),
    and at least 3/4 of the windows within one sample.
    """
    errors = _multi_ssl_errors(name, distance, pooling, gate_floor_db=10.0)
    median, p90 = np.percentile(errors, [50, 90]) * 1e6
    within = float(np.mean(errors < 62.5e-6))
    assert errors.size > 100
    assert median < 20, f"median {median:.1f} us"
    assert p90 < 100, f"p90 {p90:.1f} us"
    assert within > 0.75, f"{within:.2f} within one sample"


def test_multi_ssl_gate_removes_outliers() -> None:
    # Without gating, noise-only windows give peaks anywhere in the aperture (p90 near 200 us).
    ungated = _multi_ssl_errors("a180e20_50cm.wav", 0.5, "max", gate_floor_db=None, gate_score=None)
    floor = _multi_ssl_errors("a180e20_50cm.wav", 0.5, "max", gate_floor_db=10.0, gate_score=None)
    confidence = _multi_ssl_errors("a180e20_50cm.wav", 0.5, "max", gate_floor_db=None, gate_score=0.42)
    assert np.percentile(floor, 90) < 0.5 * np.percentile(ungated, 90)
    assert np.percentile(confidence, 90) < 0.5 * np.percentile(ungated, 90)
    assert confidence.size > 0.3 * ungated.size


def _brir(name: str) -> tuple[np.ndarray, np.ndarray]:
    with h5py.File(DATA / "brir" / name, "r") as f:
        ir = f["Data.IR"][:]
        az = f["SourcePosition"][:, 0]
    return ir, np.where(az > 180, az - 360, az)


def _ir_tdoa(ir: np.ndarray) -> float:
    """t_right - t_left (s) of one response pair by cross-correlation over every lag at 32x the rate.

    Channel 1 is the side of positive azimuth (data/brir/README.md), so it is the left microphone. The
    correlation goes by FFT: np.correlate's direct sum gives the same lag for all 37 anechoic pairs at
    about 250x the cost.
    """
    up, rate = 32, 16000
    left = resample(np.r_[ir[1], np.zeros(256)], (ir.shape[1] + 256) * up)
    right = resample(np.r_[ir[0], np.zeros(256)], (ir.shape[1] + 256) * up)
    lag = np.argmax(correlate(right, left, "full", method="fft")) - (len(left) - 1)
    return lag / (up * rate)


@pytest.fixture(scope="module")
def woodworth_radius() -> float:
    """Head radius r (m) of tau = (r / c)(theta + sin theta), least squares on the anechoic responses."""
    ir, az = _brir("UniS_Anechoic_BRIR_16k.sofa")
    g = np.radians(az) + np.sin(np.radians(az))
    tau = np.array([_ir_tdoa(h) for h in ir])
    return float(C * np.sum(tau * g) / np.sum(g * g))


@pytest.mark.parametrize("room", ["UniS_Anechoic_BRIR_16k.sofa", "UniS_Room_A_BRIR_16k.sofa"])
def test_brir_speech_bearing_sign_and_whole_utterance_error(room: str, woodworth_radius: float) -> None:
    """Real speech through real measured head responses: sign at every azimuth, error a few degrees.

    The Woodworth model itself misfits this head by up to ~40 us near +-90 deg (residuals of the
    anechoic responses), i.e. up to ~4 deg; the bounds (mean 3 deg, worst 6 deg) leave 1-2 deg to the
    estimator.
    """
    speech, rate = sf.read(DATA / "speech" / "librispeech_198-209-0000.ogg")
    speech = speech[: 4 * rate]
    ir, az = _brir(room)
    theta = np.radians(np.linspace(-90, 90, 18001))
    tau_of_theta = woodworth_radius / C * (theta + np.sin(theta))
    errors = []
    for h, azimuth in zip(ir, az, strict=True):
        x = np.stack([fftconvolve(speech, h[1]), fftconvolve(speech, h[0])], axis=1)
        best = [p.tdoa[0] for p in tdoa_of_signal(x, rate) if p.tdoa.size]
        tau = float(np.median(best))  # the whole utterance: median of its windows' best peaks
        if azimuth != 0:
            assert np.sign(tau) == np.sign(azimuth), f"azimuth {azimuth}: tau {tau * 1e6:.1f} us"
        errors.append(np.degrees(np.interp(tau, tau_of_theta, theta)) - azimuth)
    errors = np.abs(errors)
    assert errors.mean() < 3.0 and errors.max() < 6.0, np.round(errors, 1)


def test_brir_room_a_windows_the_defaults_beat_one_plain_window() -> None:
    """Issue 11 on measured responses (room A, RT60 0.32 s, real speech): the share of 53 ms windows
    whose best peak is within one sample of the direct sound's TDOA (brute-force correlation of the
    anechoic responses at the same azimuth). bench_perception measured 1.00 for the defaults and 0.81
    for one plain 850-sample GCC-PHAT window over 13 azimuths x 2 speakers; here 4 of those azimuths,
    3 s of one speaker, the windows within 10 dB of the median energy."""
    speech, rate = sf.read(DATA / "speech" / "librispeech_198-209-0000.ogg")
    speech = speech[: 3 * rate]
    room, az = _brir("UniS_Room_A_BRIR_16k.sofa")
    anechoic, _ = _brir("UniS_Anechoic_BRIR_16k.sofa")
    plain = TdoaConfig(
        frames=1, frame_length=850 / 16000, taper="rect", pooling="sum", analysis_frame=None, context=1,
        frame_overlap=0.0, weighting="phat", onset_frames=0, context_decay=1.0,
    )  # fmt: skip
    hits: dict[str, list[bool]] = {"default": [], "plain": []}
    for i in (3, 12, 24, 33):  # -75, -30, +30, +75 deg
        truth = _ir_tdoa(anechoic[i])
        x = np.stack([fftconvolve(speech, room[i][1]), fftconvolve(speech, room[i][0])], axis=1)[: len(speech)]
        for name, cfg in (("default", TdoaConfig()), ("plain", plain)):
            peaks = tdoa_of_signal(x, rate, cfg)[3:]  # once the default's 3-window context is full
            loud = np.median([p.energy for p in peaks]) / 10  # the speech, not its pauses
            hits[name] += [abs(p.tdoa[0] - truth) <= 1 / 16000 for p in peaks if p.energy > loud]
    default, one_window = np.mean(hits["default"]), np.mean(hits["plain"])
    # the target is "better than the plain window"; measured here 1.00 against 0.90
    assert default > 0.95 and default > one_window + 0.05, (default, one_window, az[[3, 12, 24, 33]])
