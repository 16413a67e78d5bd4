"""Acoustics: image sources against pyroomacoustics, RT60, the block join, TDOA, SNR, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pyroomacoustics as pra
import pytest
from scipy.signal import butter, fftconvolve, sosfiltfilt

from soundservo.errors import BadInput
from soundservo.sim.acoustics import Emitter, Renderer, RenderOptions, RoomModel, image_sources
from soundservo.sim.geometry import exact_tdoa, mic_positions
from soundservo.sim.signals import LoopedSignal, fan_noise, noise_bursts, white_noise

FS = 16000
D, D_X, MIC_Z, SRC_Z = 0.31, 0.1, 0.5, 1.2
SIZE = (6.0, 5.0, 3.0)
POSE = (3.0, 2.0, 0.3)
SOURCE = (3.0, 3.5)
EXACT = RenderOptions(sensor_noise=False, steady_state=False)


def _renderer(room: RoomModel, signal: LoopedSignal, *, noise: bool = False, **opts) -> Renderer:
    fan = Emitter(fan_noise(FS, 9), -20.0, 0.3, (-0.1, 0.0), attached=True, target=False)
    noises = [fan] if noise else []
    return Renderer(
        room, [Emitter(signal, height=SRC_Z)], noises, d_x=D_X, d=D, mic_height=MIC_Z, rate=FS, seed=4,
        options=replace(EXACT, **opts),
    )  # fmt: skip


def _render(r: Renderer, sizes, pose=POSE, source=SOURCE) -> np.ndarray:
    out, n0 = [], 0
    for n in sizes:
        out.append(r.render(n0, n, pose, [source]))
        n0 += n
    return np.concatenate(out)


def _gcc_phat_tdoa(x: np.ndarray, rate: int, up: int = 64) -> float:
    """tau = t_right - t_left (s) from the GCC-PHAT peak, interpolated by zero padding x `up`."""
    n = 2 * x.shape[0]
    cross = np.conj(np.fft.rfft(x[:, 0], n)) * np.fft.rfft(x[:, 1], n)
    cc = np.fft.irfft(cross / np.maximum(np.abs(cross), 1e-30), n * up)
    lag = int(np.argmax(np.concatenate([cc[-up * 40 :], cc[: up * 40]]))) - up * 40
    return lag / (rate * up)


# ------------------------------------------------------------------------------ image sources


def test_image_sources_match_pyroomacoustics() -> None:
    room = RoomModel(SIZE, 0.4, 20.0, air_absorption=False)
    src = np.array([1.3, 3.1, 1.2])
    pr = pra.ShoeBox(list(SIZE), fs=FS, materials=pra.Material(room.absorption[0]), max_order=4)
    pr.add_source(src)
    pr.add_microphone(np.array([3.0, 2.0, 0.5]))
    pr.image_source_model()
    theirs = pr.sources[0]
    ours, order = image_sources(SIZE, src, reach=40.0)
    ours, order = ours[order <= 4], order[order <= 4]
    key = lambda p: np.lexsort(np.round(p, 3).T)  # noqa: E731 (pyroomacoustics works in float32)
    np.testing.assert_allclose(ours[key(ours)], theirs.images.T[key(theirs.images.T)], atol=1e-5)
    np.testing.assert_array_equal(np.sort(order), np.sort(theirs.orders))
    damping = np.sort(room.reflection**order)
    np.testing.assert_allclose(damping, np.sort(theirs.damping[0]), rtol=1e-6)


def test_early_response_matches_pyroomacoustics_in_band() -> None:
    """First 20 ms of our response against pyroomacoustics' RIR (order 10: every image that arrives
    within 20 ms). Pyroomacoustics drops the 1/(4 pi) and high-passes its RIR, so compare 300-3000 Hz
    after scaling."""
    room = RoomModel(SIZE, 0.4, 20.0, air_absorption=False)
    r = _renderer(room, white_noise(FS, 0))
    ours = 4 * np.pi * r.impulse_response(POSE, [SOURCE])
    pr = pra.ShoeBox(list(SIZE), fs=FS, materials=pra.Material(room.absorption[0]), max_order=10)
    pr.add_source([*SOURCE, SRC_Z])
    m = mic_positions(POSE, D_X, D)
    pr.add_microphone_array(np.array([[m[0, 0], m[1, 0]], [m[0, 1], m[1, 1]], [MIC_Z, MIC_Z]]))
    pr.compute_rir()
    off = pra.constants.get("frac_delay_length") // 2
    n = int(0.02 * FS)
    theirs = np.array([pr.rir[i][0][off : off + 2 * n] for i in range(2)])
    sos = butter(4, [300, 3000], "bandpass", fs=FS, output="sos")
    a, b = sosfiltfilt(sos, ours[:, : 2 * n])[:, :n], sosfiltfilt(sos, theirs)[:, :n]
    assert np.sum((a - b) ** 2) / np.sum(b**2) < 1e-3


def _pra_rir(room: RoomModel, pose, source, order: int) -> np.ndarray:
    pr = pra.ShoeBox(list(room.size), fs=FS, materials=pra.Material(room.absorption[0]), max_order=order)
    pr.add_source([*source, SRC_Z])
    m = mic_positions(pose, D_X, D)
    pr.add_microphone_array(np.array([[m[0, 0], m[1, 0]], [m[0, 1], m[1, 1]], [MIC_Z, MIC_Z]]))
    pr.compute_rir()
    off = pra.constants.get("frac_delay_length") // 2
    n = min(len(pr.rir[0][0]), len(pr.rir[1][0]))
    return np.array([pr.rir[i][0][off:n] for i in range(2)])


@pytest.mark.parametrize("rt60", [0.35, 0.58])
@pytest.mark.parametrize(("pose", "source"), [(POSE, SOURCE), ((1.5, 1.2, 2.0), (4.5, 4.0))])
def test_statistical_tail_continues_the_image_sources_at_their_level(rt60, pose, source) -> None:
    """Energy at 60-120 ms (our statistical tail) relative to 30-45 ms (image sources in both), against
    pyroomacoustics' order-40 image sources: within 2 dB (measured 0.1-1.1 dB)."""
    room = RoomModel(SIZE, rt60, 20.0, air_absorption=False)
    ours = _renderer(room, white_noise(FS, 0)).impulse_response(pose, [source])
    theirs = _pra_rir(room, pose, source, 40)

    def late_over_early(h: np.ndarray) -> float:
        e = lambda a, b: np.sum(h[:, int(a * FS) : int(b * FS)] ** 2)  # noqa: E731
        return 10 * np.log10(e(0.06, 0.12) / e(0.03, 0.045))

    assert abs(late_over_early(ours) - late_over_early(theirs)) < 2.0


# ------------------------------------------------------------------------------ RT60


def _band(h: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return sosfiltfilt(butter(4, [lo, hi], "bandpass", fs=FS, output="sos"), h, axis=-1)


@pytest.mark.parametrize("rt60", [0.35, 0.58, 0.9])
@pytest.mark.parametrize("air", [False, True])
def test_measured_rt60_is_within_15_percent_of_the_target(rt60, air) -> None:
    """Schroeder integration (pyroomacoustics' measure_rt60, T30); broadband without air absorption,
    in the 1 kHz octave with it (air shortens the high bands, as it should)."""
    r = _renderer(RoomModel(SIZE, rt60, 20.0, air_absorption=air), white_noise(FS, 0))
    h = r.impulse_response(POSE, [SOURCE])
    if air:
        h = _band(h, 707.0, 1414.0)
    for ch in h:
        measured = pra.experimental.measure_rt60(ch, FS, decay_db=30)
        assert abs(measured - rt60) < 0.15 * rt60, (measured, rt60)


def test_air_absorption_shortens_the_high_band_only() -> None:
    dry = _renderer(RoomModel(SIZE, 0.58, 20.0, air_absorption=False), white_noise(FS, 0))
    wet = _renderer(RoomModel(SIZE, 0.58, 20.0, air_absorption=True), white_noise(FS, 0))

    def rt(r: Renderer, lo: float, hi: float) -> float:
        return pra.experimental.measure_rt60(_band(r.impulse_response(POSE, [SOURCE]), lo, hi)[0], FS, 30)

    assert rt(wet, 5000, 7000) < 0.9 * rt(dry, 5000, 7000)
    assert abs(rt(wet, 707, 1414) - rt(dry, 707, 1414)) < 0.03 * rt(dry, 707, 1414)


# ------------------------------------------------------------------------------ the block join


@pytest.mark.parametrize("steady", [False, True])
def test_still_geometry_through_blocks_equals_one_full_convolution(steady) -> None:
    room = RoomModel(SIZE, 0.58, 20.0, air_absorption=True)
    sig = noise_bursts(FS, 3)
    r = _renderer(room, sig, noise=True, steady_state=steady)
    sizes = [853, 1000, 1, 2560, 1707, 3000, 4096, 777] * 2  # odd sizes cross the tail partitions
    y = _render(r, sizes)
    n = y.shape[0]
    ref = np.zeros_like(y)
    pre = r.pre_lags
    for i, e in enumerate(r.emitters):
        h = r.impulse_response(POSE, [SOURCE], emitter=i, acausal=True)  # the fan is 0.3 m from the mics
        lead = h.shape[1] if steady else 0  # steady state: the signal was playing before t = 0
        x = e.gain * e.signal.samples(-lead, n + lead + pre)
        for m in range(2):
            ref[:, m] += fftconvolve(x, h[m])[lead + pre : lead + pre + n]
    ref *= r.output_scale
    assert np.max(np.abs(y - ref)) < 1e-9 * np.max(np.abs(ref))


def _tone(freq: float) -> LoopedSignal:
    return LoopedSignal(np.sqrt(2) * np.sin(2 * np.pi * freq * np.arange(FS) / FS), FS, "tone")


@pytest.mark.parametrize(("xfade", "refresh", "limit"), [(128 / 48000, 0.2, 1e-9), (1 / FS, 1e9, None)])
def test_moving_geometry_joins_blocks_without_clicks(xfade, refresh, limit) -> None:
    """A 300 Hz tone from a source moving 0.5 m/s past a robot turning 45 deg/s, the tail redrawn
    every 0.2 m: with the crossfades, the energy above 2 kHz stays negligible (measured 5e-12);
    with a 1-sample "crossfade" the joins click (measured 1e-7: the test can fail)."""
    room = RoomModel(SIZE, 0.3, 20.0, air_absorption=False)
    r = _renderer(room, _tone(300.0), crossfade=xfade, refresh_distance=refresh)
    block, out = 853, []
    for k in range(30):
        t = k * block / FS
        out.append(r.render(k * block, block, (3.0, 2.0, 0.785 * t), [(2.0 + 0.5 * t, 3.5)]))
    y = np.concatenate(out)[FS // 4 :]
    spec = np.abs(np.fft.rfft(y[:, 0] * np.blackman(y.shape[0]))) ** 2
    f = np.fft.rfftfreq(y.shape[0], 1 / FS)
    ratio = spec[f > 2000].sum() / spec.sum()
    if limit is None:
        assert ratio > 1e-8
    else:
        assert ratio < limit


# ------------------------------------------------------------------------------ TDOA, SNR, seeds


@pytest.mark.parametrize("rate", [16000, 48000])
@pytest.mark.parametrize("beta_deg", [-70.0, -20.0, 0.0, 35.0, 80.0, 150.0])
def test_rendered_direct_path_delay_equals_the_exact_geometry_tdoa(rate, beta_deg) -> None:
    pose = (3.0, 2.2, 0.4)
    b = math.radians(beta_deg) + pose[2]
    m = mic_positions(pose, D_X, D).mean(axis=0)
    src = (m[0] + 1.6 * math.cos(b), m[1] + 1.6 * math.sin(b))
    room = RoomModel(SIZE, 0.3, 30.0, air_absorption=True)
    r = Renderer(room, [Emitter(white_noise(rate, 1), height=SRC_Z)], d_x=D_X, d=D, mic_height=MIC_Z,
                 rate=rate, seed=2)  # fmt: skip
    y = np.concatenate([r.render(k * 4000, 4000, pose, [src]) for k in range(rate // 4000)])
    truth = exact_tdoa(pose, src, D_X, D, dz=SRC_Z - MIC_Z)
    assert abs(_gcc_phat_tdoa(y, rate) - truth) < 3e-6, (beta_deg, truth)


def test_rendered_tdoa_follows_a_turning_robot() -> None:
    """Robot turning at 20 deg/s in front of a still white-noise source: the TDOA of each 0.25 s
    window equals the exact TDOA at the window's middle."""
    room = RoomModel(SIZE, 0.3, 30.0, air_absorption=False)
    r = _renderer(room, white_noise(FS, 5))
    rate, block = math.radians(20.0), 400
    y = np.concatenate([r.render(k * block, block, (3.0, 2.0, -0.6 + rate * (k + 0.5) * block / FS), [SOURCE])
                        for k in range(5 * FS // block)])  # fmt: skip
    win = FS // 4
    for w in range(1, 20):
        t_mid = (w + 0.5) * win / FS
        truth = exact_tdoa((3.0, 2.0, -0.6 + rate * t_mid), SOURCE, D_X, D, dz=SRC_Z - MIC_Z)
        assert abs(_gcc_phat_tdoa(y[w * win : (w + 1) * win], FS) - truth) < 8e-6


def test_sensor_noise_has_the_requested_snr() -> None:
    room = RoomModel(SIZE, 0.5, 15.0, air_absorption=True)
    sizes = [2560] * 12
    clean = _render(_renderer(room, white_noise(FS, 0), steady_state=True), sizes)
    noisy = _render(_renderer(room, white_noise(FS, 0), steady_state=True, sensor_noise=True), sizes)
    snr = 10 * np.log10(np.mean(clean**2) / np.mean((noisy - clean) ** 2))
    assert abs(snr - 15.0) < 0.5
    assert abs(10 * np.log10(np.mean(clean**2)) - -30.0) < 0.5  # the reference lands at -30 dBFS


def test_same_seed_same_audio_and_other_seed_other_noise() -> None:
    room = RoomModel(SIZE, 0.5, 20.0)
    opts = RenderOptions(refresh_distance=0.05)  # redraw the tail during the run too

    def run(seed: int) -> np.ndarray:
        r = Renderer(room, [Emitter(white_noise(FS, 0), height=SRC_Z)], d_x=D_X, d=D, mic_height=MIC_Z,
                     rate=FS, seed=seed, options=opts)  # fmt: skip
        return np.concatenate([r.render(k * 1000, 1000, (3.0, 2.0, 0.1 * k), [(3.0, 3.5 - 0.02 * k)])
                               for k in range(20)])  # fmt: skip

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_render_rejects_gaps_and_wrong_source_counts() -> None:
    r = _renderer(RoomModel(SIZE, 0.5, 20.0), white_noise(FS, 0))
    r.render(0, 100, POSE, [SOURCE])
    with pytest.raises(ValueError, match="consecutive"):
        r.render(200, 100, POSE, [SOURCE])
    with pytest.raises(ValueError, match="source positions"):
        r.render(100, 100, POSE, [SOURCE, SOURCE])


def test_impossible_rt60_is_bad_input() -> None:
    with pytest.raises(BadInput, match="rt60"):
        RoomModel((20.0, 20.0, 10.0), 0.05, 20.0)
