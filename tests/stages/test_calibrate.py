"""The calibration's maths: the pair's TDOA estimator, the exact turn geometry against the simulator's,
the fit of d, the channel order and D_x, and its refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soundservo.log.records import Audio, Message, Odometry
from soundservo.sim.geometry import exact_tdoa
from soundservo.stages._pair import agreement, frames_of, pair_correlation, pair_tdoa
from soundservo.stages.calibrate import (
    CalibrateStage,
    CalibrationRefused,
    TurnPlan,
    exact_tau,
    fit_turn,
    follow_curve,
)

C = 343.0
RATE = 48000


def _delayed_noise(delay_samples: float, n: int = 8192, seed: int = 0) -> np.ndarray:
    """White noise, the right channel delayed by a fractional number of samples (frequency domain)."""
    x = np.random.default_rng(seed).standard_normal(n)
    f = np.fft.rfftfreq(n)
    right = np.fft.irfft(np.fft.rfft(x) * np.exp(-2j * np.pi * f * delay_samples), n)
    return np.stack([x, right], axis=1)[1024:-1024]


@pytest.mark.parametrize("delay", [-17.3, -2.5, 0.0, 0.4, 11.75])
def test_pair_tdoa_finds_a_fractional_delay(delay):
    est = pair_tdoa(frames_of(0.1 * _delayed_noise(delay)), RATE, 1.0 / C)
    assert est.tau * RATE == pytest.approx(delay, abs=0.03)  # right lags left: tau > 0 for delay > 0
    assert est.score > 0.5


def test_windows_of_independent_noise_do_not_agree_and_of_a_source_do():
    rng = np.random.default_rng(1)
    noise = [pair_tdoa(frames_of(rng.standard_normal((4096, 2))), RATE, 1.0 / C).tau for _ in range(40)]
    assert agreement(np.array(noise))[1] < 0.15  # calibrate's HEARD_MIN is 0.25
    source = [pair_tdoa(frames_of(_delayed_noise(3.2, seed=s)), RATE, 1.0 / C).tau for s in range(10)]
    tau, share = agreement(np.array(source))
    assert share == 1.0 and tau * RATE == pytest.approx(3.2, abs=0.05)
    assert pair_correlation(frames_of(np.zeros((4096, 2))), RATE, 1.0 / C).max() == 0.0


def test_exact_tau_is_the_simulators_geometry():
    theta = np.linspace(0, 2 * np.pi, 37)
    dist, beta0, d, d_x, dz = 1.7, 0.4, 0.27, 0.12, 0.3
    ours = exact_tau(theta, d=d, beta0=beta0, d_x=d_x, distance=dist, dz=dz, c=C)
    poses = np.stack([np.zeros_like(theta), np.zeros_like(theta), theta], axis=1)
    src = np.array([dist * math.cos(beta0), dist * math.sin(beta0)])
    theirs = exact_tdoa(poses, src, d_x, d, C, dz=dz)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)


def _turn(d=0.25, d_x=0.1, dist=1.5, beta0=0.3, dz=0.0, n=300, noise=3e-6, outliers=0.2, turn=2 * np.pi, seed=0):
    rng = np.random.default_rng(seed)
    theta = np.linspace(0, turn, n) + 1.0  # any origin
    tau = exact_tau(theta - 1.0, d=d, beta0=beta0, d_x=d_x, distance=dist, dz=dz, c=C) + rng.normal(0, noise, n)
    bad = rng.random(n) < outliers  # reflections: anywhere in the physical range
    tau[bad] = rng.uniform(-d / C, d / C, bad.sum())
    return theta, tau


def test_fit_recovers_d_and_the_bearing_from_a_noisy_turn():
    theta, tau = _turn()
    fit = fit_turn(theta, tau, c=C, d_x=0.1)
    assert fit.d == pytest.approx(0.25, rel=0.003)
    assert not fit.swapped and fit.bearing == pytest.approx(0.3, abs=0.01)
    assert fit.d_x is None and fit.near_field == pytest.approx(0.1 / 1.5, abs=0.01)  # D_x / l, l unknown
    assert fit.inliers >= 0.75 * fit.windows and fit.residual < 5e-6


def test_swapped_channels_are_found_and_d_is_unchanged():
    theta, tau = _turn(beta0=-0.5)
    fit = fit_turn(theta, -tau, c=C, d_x=0.1)
    assert fit.swapped and fit.d == pytest.approx(0.25, rel=0.003)
    assert fit.bearing == pytest.approx(-0.5, abs=0.01)  # in the true channel order


def test_with_the_distance_and_height_d_x_and_the_elevation_are_fitted():
    theta, tau = _turn(d=0.31, d_x=0.07, dist=1.2, dz=0.3)
    fit = fit_turn(theta, tau, c=C, d_x=0.1, distance=1.2, dz=0.3)
    assert fit.exact and fit.d == pytest.approx(0.31, rel=0.002)
    assert fit.d_x == pytest.approx(0.07, abs=0.005)
    # ignoring the height, the turn measures A cos(elevation): d about 3 % small here
    assumed = fit_turn(theta, tau, c=C, d_x=0.1)
    assert assumed.d == pytest.approx(0.31 * math.cos(math.atan2(0.3, 1.2)), rel=0.01)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"turn": math.radians(120)}, "turned only 120 deg"),
        ({"outliers": 0.7}, "windows fit one source|scatter"),
        ({"noise": 60e-6, "outliers": 0.0}, "scatter"),
    ],
)
def test_a_poor_turn_is_refused(kwargs, message):
    theta, tau = _turn(**kwargs)
    with pytest.raises(CalibrationRefused, match=message):
        fit_turn(theta, tau, c=C, d_x=0.1)


def test_follow_curve_finds_the_source_under_stronger_clutter():
    """Each window's GCC: a weak peak on the source's curve, a stronger one elsewhere in half of them."""
    rng = np.random.default_rng(3)
    theta = np.linspace(0, 2 * np.pi, 200)
    lag_step = 1.0 / (RATE * 8)
    reach = int(np.ceil(1.0 / C / lag_step))
    lags = np.arange(-reach, reach + 1)
    truth = 0.2 / C * np.sin(0.7 - theta)
    corr = rng.normal(0, 0.02, (200, lags.size))
    for k, t in enumerate(truth):
        corr[k] += 0.3 * np.exp(-0.5 * ((lags - t / lag_step) / 6) ** 2)
        if k % 2:
            corr[k] += 0.6 * np.exp(-0.5 * ((lags - rng.uniform(-reach, reach)) / 6) ** 2)
    picks = follow_curve(theta, corr, lag_step)
    ok = np.isfinite(picks)
    assert ok.mean() > 0.9
    assert np.median(np.abs(picks[ok] - truth[ok])) < 2e-6


def test_the_stage_listens_then_turns_then_stops_and_refuses_silence():
    stage = CalibrateStage(TurnPlan(rate=math.radians(30), settle=1.0))
    rng = np.random.default_rng(0)
    t = 0
    with pytest.raises(CalibrationRefused, match="no steady source"):
        for _ in range(400):
            samples = (rng.standard_normal((2400, 2)) * 300).astype(np.int16)  # independent noise: no source
            out = stage.process(Message("/audio", t, Audio(t, RATE, samples)))
            assert all(m.record.omega == 0 for m in out if m.topic == "/cmd_vel")  # never a turn
            stage.odometry(Odometry(t, 0, 0, 0), t)
            t += 50_000_000
    assert stage.phase == "settle"


def test_the_stage_refuses_a_robot_that_does_not_turn():
    stage = CalibrateStage(TurnPlan(rate=math.radians(45), settle=0.5))
    x = _delayed_noise(5.0, n=2400 * 400 + 2048)
    t, commanded = 0, []
    with pytest.raises(CalibrationRefused, match="did not turn"):
        for k in range(400):
            samples = (x[k * 2400 : (k + 1) * 2400] * 3000).astype(np.int16)
            out = stage.process(Message("/audio", t, Audio(t, RATE, samples)))
            commanded += [m.record.omega for m in out if m.topic == "/cmd_vel"]
            stage.odometry(Odometry(t, 0, 0, 0), t)  # the odometry never moves
            t += 50_000_000
    assert max(commanded) == pytest.approx(math.radians(45))


def _shifted(spec, f, delay, n):
    return np.fft.irfft(spec * np.exp(-2j * np.pi * f * delay), n)


def _two_path_rows(theta, d, lowpass_hz, seed=0):
    """Each window's GCC of a source at bearing 0.4 rad plus its floor reflection (0.7 of the
    amplitude, 3 ms later, TDOA 0.8 of the direct one), as `pair_correlation` gives it."""
    rng = np.random.default_rng(seed)
    n = 4096 + 512
    f = np.fft.rfftfreq(n, 1.0 / RATE)
    rows = []
    for th in theta:
        tau = d / C * math.sin(0.4 - th)
        spec = np.fft.rfft(rng.standard_normal(n)) * (f <= lowpass_hz)
        left = _shifted(spec, f, 0.0, n) + 0.7 * _shifted(spec, f, 3e-3, n)
        right = _shifted(spec, f, tau, n) + 0.7 * _shifted(spec, f, 3e-3 + 0.8 * tau, n)
        x = np.stack([left, right], axis=1)[256:-256]
        rows.append(pair_correlation(frames_of(x), RATE, 1.0 / C))
    return np.array(rows)


def test_a_floor_reflection_gives_the_right_d_with_noise_and_a_refusal_with_a_narrow_band():
    """The trap: a reflection at the same bearing and a smaller TDOA. Broadband, the direct peak stands
    apart (d right); band-limited like speech the two merge, and the width test refuses."""
    from soundservo.stages.calibrate import peak_width, width_max

    theta = np.linspace(0, 2 * np.pi, 120)
    lag_step = 1.0 / (RATE * 8)
    wide = _two_path_rows(theta, 0.15, 20000.0)
    tau = follow_curve(theta, wide, lag_step)
    assert peak_width(wide, tau, lag_step) < width_max(RATE)
    fit = fit_turn(theta, tau, c=C, d_x=0.0, distance=1e3)
    assert fit.d == pytest.approx(0.15, rel=0.01)
    narrow = _two_path_rows(theta, 0.15, 4000.0)
    assert peak_width(narrow, follow_curve(theta, narrow, lag_step), lag_step) > width_max(RATE)


def _band_rows(theta, d, lowpass_hz, rate, seed=0):
    """Each window's GCC at `rate` Hz of noise low-passed at `lowpass_hz`, from bearing 0.4 rad."""
    rng = np.random.default_rng(seed)
    n = round(0.085 * rate) + 512
    f = np.fft.rfftfreq(n, 1.0 / rate)
    rows = []
    for th in theta:
        spec = np.fft.rfft(rng.standard_normal(n)) * (f <= lowpass_hz)
        x = np.stack([_shifted(spec, f, 0.0, n), _shifted(spec, f, d / C * math.sin(0.4 - th), n)], axis=1)
        rows.append(pair_correlation(frames_of(x[256:-256]), rate, 1.0 / C))
    return np.array(rows)


@pytest.mark.parametrize(("rate", "lowpass"), [(16000, 4000.0), (44100, 8000.0), (48000, 8000.0)])
def test_the_width_test_scales_with_the_rate_noise_passes_and_a_narrow_band_does_not(rate, lowpass):
    from soundservo.stages._pair import UPSAMPLE
    from soundservo.stages.calibrate import flat_band_width, peak_width, width_max

    theta = np.linspace(0, 2 * np.pi, 60)
    step = 1.0 / (rate * UPSAMPLE)
    white = _band_rows(theta, 0.2, rate, rate)
    narrow = _band_rows(theta, 0.2, lowpass, rate)
    measured = peak_width(white, follow_curve(theta, white, step), step)
    assert measured == pytest.approx(flat_band_width(rate), rel=0.06) and measured < width_max(rate)
    assert peak_width(narrow, follow_curve(theta, narrow, step), step) > width_max(rate)


def test_flat_band_width_is_the_rms_frequencys():
    from soundservo.stages.calibrate import flat_band_width

    f = np.linspace(200.0, 8000.0, 200001)  # the band at 16 kHz: 200 Hz to Nyquist
    assert flat_band_width(16000) == pytest.approx(1 / (2 * np.pi * np.sqrt(np.mean(f**2))), rel=1e-4)
    assert flat_band_width(44100) == flat_band_width(48000)  # the band tops at 20 kHz


def test_the_correlation_factor_of_ar1_residuals():
    from soundservo.stages.calibrate import correlation_factor

    rng = np.random.default_rng(2)
    e = rng.standard_normal(20000)
    x = np.zeros_like(e)
    for k in range(1, len(e)):
        x[k] = 0.8 * x[k - 1] + e[k]
    assert correlation_factor(x) == pytest.approx(3.0, rel=0.05)  # sqrt(1.8 / 0.2)
    assert correlation_factor(e) == pytest.approx(1.0, abs=0.02)


def test_d_x_off_the_robot_is_not_claimed_and_says_why():
    theta, tau = _turn(d=0.3, d_x=0.6, dist=3.0, outliers=0.0)  # a midpoint 0.6 m ahead of the axle
    fit = fit_turn(theta, tau, c=C, d_x=0.1, distance=3.0)
    assert fit.d_x is None and "off the robot" in fit.d_x_why


def test_d_x_under_a_smooth_bias_is_not_claimed():
    """A bias that varies slowly along the turn (a reflection's) looks like the near field: the residuals'
    correlation widens D_x's sigma past the claim."""
    theta, tau = _turn(d=0.25, d_x=0.1, beta0=0.3, noise=2e-6, outliers=0.0)
    t = theta - 1.0
    biased = tau + 3e-5 * np.sin(2 * (0.3 - t)) * np.sin(t / 2) ** 2
    fit = fit_turn(theta, biased, c=C, d_x=0.1, distance=1.5)
    assert fit.d_x is None and "uncertain" in fit.d_x_why
    assert fit_turn(theta, tau, c=C, d_x=0.1, distance=1.5).d_x == pytest.approx(0.1, abs=0.005)


def test_a_turn_whose_halves_disagree_is_refused():
    theta, tau = _turn(d=0.25, outliers=0.0)
    second = theta - 1.0 >= np.pi
    tau[second] *= 1.06  # a reflection's curve over half the turn
    with pytest.raises(CalibrationRefused, match="halves"):
        fit_turn(theta, tau, c=C, d_x=0.1)


def test_follow_curve_keeps_to_a_strongly_bent_curve():
    """A wide pair far ahead of the axle and a near source (d 0.4 m, D_x 0.2 m, 1.2 m: the second harmonic
    8 % of A): the first-harmonic grid alone missed the curve by more than its tolerance over half the turn
    and picked a side peak there, d 8 % high."""
    rng = np.random.default_rng(5)
    theta = np.linspace(0, 2 * np.pi, 240)
    lag_step = 1.0 / (RATE * 8)
    reach = int(np.ceil(1.0 / C / lag_step))
    lags = np.arange(-reach, reach + 1)
    truth = exact_tau(theta, d=0.4, beta0=0.78, d_x=0.2, distance=1.22, dz=0.0, c=C)
    corr = rng.normal(0, 0.03, (240, lags.size))
    for k, t in enumerate(truth):
        corr[k] += 0.45 * np.exp(-0.5 * ((lags - t / lag_step) / 5) ** 2)
        corr[k] += 0.15 * np.exp(-0.5 * ((lags - 1.08 * t / lag_step) / 5) ** 2)  # a weaker curve, a bit wider
    picks = follow_curve(theta, corr, lag_step)
    ok = np.isfinite(picks)
    assert ok.mean() > 0.9 and np.median(np.abs(picks[ok] - truth[ok])) < 2e-6
    fit = fit_turn(theta, picks, c=C, d_x=0.1, distance=1.22)
    assert fit.d == pytest.approx(0.4, rel=0.01)
