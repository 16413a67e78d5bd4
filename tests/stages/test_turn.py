"""The first step's turn in place: the far-field mapping against the exact near-field TDOA, the onset
evidence and the clusters pooled over a turn, and the turn profile."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.records import Message, Odometry, TdoaPeaks
from soundservo.sim.geometry import exact_tdoa
from soundservo.stages.base import run_stage
from soundservo.stages.init_cluster import InitClusterConfig, InitClusterStage, init_cluster
from soundservo.stages.init_cluster.onsets import OnsetEvidence
from soundservo.stages.init_cluster.turn import from_reference, heading_change, to_reference, turn_profile, turned

D, C, D_X = 0.31, 343.0, 0.1
A = D / C
SAMPLE = 1 / 16000
WINDOW_NS = 53_333_333


@settings(max_examples=300, deadline=None)
@given(
    bearing=st.floats(-180, 180),
    r=st.floats(2.0, 4.0),
    dz=st.floats(0.0, 0.3),
    turn=st.floats(-30, 30),
)
def test_a_tdoa_heard_turned_is_taken_back_to_the_reference_heading(bearing, r, dz, turn):
    """The far-field mapping against the simulator's exact near-field TDOA (microphones 0.1 m ahead of the
    axle, the source above them): one of the two hypotheses is the TDOA at the reference heading."""
    src = np.array([r * math.cos(math.radians(bearing)), r * math.sin(math.radians(bearing))])
    delta = math.radians(turn)
    reference = float(exact_tdoa((0.0, 0.0, 0.0), src, D_X, D, C, dz=dz))
    heard = float(exact_tdoa((0.0, 0.0, delta), src, D_X, D, C, dz=dz))
    both = to_reference(np.array([heard]), delta, A)[:, 0]
    bound = 0.4 if dz == 0 else 0.7 if r >= 3 else 1.0  # the far-field model's worst (module docstring)
    assert np.min(np.abs(both - reference)) <= bound * SAMPLE


@settings(max_examples=200, deadline=None)
@given(u=st.floats(-1.0, 1.0), turn=st.floats(-30, 30))
def test_from_reference_inverts_to_reference_hypothesis_by_hypothesis(u, turn):
    delta = math.radians(turn)
    angle = math.asin(u)
    back = from_reference(to_reference(np.array([u * A]), delta, A)[:, 0], delta, A)
    for h, sign in enumerate((1, -1)):
        if abs(angle + sign * delta) <= math.pi / 2:  # no fold over the microphone axis on the way
            assert back[h, h] == pytest.approx(u * A, abs=1e-12)


def test_a_still_window_is_not_copied_and_a_turned_one_keeps_its_ranks():
    p = TdoaPeaks(5, np.array([3e-4, np.nan, -1e-4]), np.array([0.9, 0.0, 0.4]), A, 0.1)
    assert turned(p, 0.0) is p
    t = turned(p, math.radians(10))
    assert t.tdoa.size == 6 and t.hypotheses == 2 and t.stamp == 5
    assert np.isnan(t.tdoa[2:4]).all() and np.isfinite(t.tdoa[[0, 1, 4, 5]]).all()
    assert list(t.score) == [0.9, 0.9, 0.0, 0.0, 0.4, 0.4]
    assert t.tdoa[0] > 3e-4 > t.tdoa[1]  # in front the turn adds, behind it takes away


def test_the_turn_profile_goes_out_both_ways_and_comes_back():
    s = np.linspace(0, 1, 401)[:-1]
    target = np.array([turn_profile(v, 0.3, 8.0)[0] for v in s])
    rate = np.array([turn_profile(v, 0.3, 8.0)[1] for v in s])
    assert target.max() == pytest.approx(0.3) and target.min() == pytest.approx(-0.3, abs=1e-3)
    assert np.allclose(np.abs(rate), 4 * 0.3 / 8.0)
    assert np.allclose(np.diff(target) / (8.0 / 400), rate[:-1], atol=1e-9)  # the rate is the target's slope
    assert turn_profile(1.0, 0.3, 8.0) == (0.0, 0.0) and turn_profile(-0.1, 0.3, 8.0) == (0.0, 0.0)
    assert heading_change(math.pi - 0.1, -math.pi + 0.1) == pytest.approx(-0.2)


def _delayed(x: np.ndarray, tau: float) -> np.ndarray:
    """x delayed by tau (s) at 16 kHz (a fractional delay by the FFT)."""
    f = np.fft.rfftfreq(x.size, SAMPLE)
    return np.fft.irfft(np.fft.rfft(x) * np.exp(-2j * np.pi * f * tau), x.size)


def test_the_onset_correlation_of_a_turn_is_read_at_each_turns_tdoa():
    """Bursts from a source at 40 deg, the robot turning by 0-20 deg block by block: the evidence told
    the turn peaks at the reference TDOA; the same blocks pooled as if still smear it."""
    rng = np.random.default_rng(3)
    turned_ev, blind, ideal = OnsetEvidence(), OnsetEvidence(), OnsetEvidence()
    ref = A * math.sin(math.radians(40))
    block = 1600  # 0.1 s: a burst, then silence
    for k in range(40):
        delta = math.radians(20 * k / 39)
        x = np.zeros(block)
        x[200:600] = rng.standard_normal(400)
        audio = np.column_stack([x, _delayed(x, A * math.sin(math.radians(40) - delta))]) * 0.1
        turned_ev.push(audio, delta)
        blind.push(audio)
        ideal.push(np.column_stack([x, _delayed(x, ref)]) * 0.1)  # the robot still at the reference
    grid = np.linspace(-A, A, 301)
    told = turned_ev.correlation(grid, A)
    assert abs(grid[np.argmax(told)] - ref) <= 0.25 * SAMPLE
    best = ideal.correlation(np.array([ref]))[0]
    assert told.max() > 0.9 * best and blind.correlation(np.array([ref]))[0] < 0.6 * best
    with pytest.raises(ValueError, match="needs a"):
        turned_ev.correlation(grid)
    still = OnsetEvidence()
    still.push(audio, 0.0)
    plain = OnsetEvidence()
    plain.push(audio)
    assert np.array_equal(still.correlation(grid), plain.correlation(grid))  # a still first step is unchanged


def _turning_scene(n_still: int, n_turn: int, turn_deg: float, seed: int) -> tuple[list[Message], list[float]]:
    """Two sources (40 deg left, 25 deg right) and three random peaks per window, the robot still for
    n_still windows and then turning as `turn_profile`; /odom before each window (the window before's
    heading, as the servo has it). Returns the messages and the TDOAs at the start heading."""
    rng = np.random.default_rng(seed)
    bearings = np.radians([40.0, -25.0])
    msgs = []
    period = WINDOW_NS * 1e-9
    heading = 0.0
    for i in range(n_still + n_turn):
        t = (i + 1) * WINDOW_NS
        msgs.append(Message("/odom", t, Odometry(t, 0.0, 0.0, heading)))
        s = (i - n_still + 1) / n_turn
        heading = turn_profile(s, math.radians(turn_deg), n_turn * period)[0] if i >= n_still - 1 else 0.0
        true = A * np.sin(bearings - heading) + rng.normal(0, 0.2 * SAMPLE, 2)
        kept = true[rng.random(2) > 0.25]
        taus = np.concatenate([kept, rng.uniform(-A, A, 3)])
        msgs.append(Message("/tdoa/peaks", t, TdoaPeaks(t, taus, np.linspace(1.0, 0.5, taus.size), A)))
    return msgs, sorted(A * np.sin(bearings))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_stage_pools_a_turn_at_the_heading_it_started_at(seed):
    config = InitClusterConfig(sources=2, selection="coactivity", multi_windows=30, turn=20.0, turn_windows=60)
    msgs, truth = _turning_scene(30, 60, 20.0, seed)
    (out,) = run_stage(InitClusterStage(config), msgs)
    assert out.record.windows == 90
    assert np.allclose(out.record.tdoa, truth, atol=0.5 * SAMPLE)
    assert np.min(out.record.frequency) > 0.65  # the sources' peaks are kept in 75 % of the windows
    # without /odom the same windows are taken as still: the sources' peaks smear over the turn
    blind = [m for m in msgs if m.topic != "/odom"]
    (still,) = run_stage(InitClusterStage(config), blind)
    assert np.min(still.record.frequency) < np.min(out.record.frequency) - 0.15


def test_a_turned_window_counts_its_peaks_once():
    p = TdoaPeaks(1, np.array([1e-4, -2e-4]), np.array([1.0, 0.5]), A)
    with pytest.raises(Exception, match="3 sources is more than the 2 peaks"):
        init_cluster([turned(p, 0.1)] * 5, InitClusterConfig(sources=3, selection="coactivity"))


def test_the_turn_is_two_sources_only_and_validated():
    assert InitClusterConfig(sources=2).turning and InitClusterConfig(sources=2).window_count == 300
    assert not InitClusterConfig(sources=1).turning and InitClusterConfig(sources=1).window_count == 40
    assert InitClusterConfig(sources=2, turn=0.0).window_count == 150
    with pytest.raises(Exception, match=r"^turn must be in \[0, 45\], got 90.0$"):
        InitClusterConfig(sources=2, turn=90.0)


def _zero_zone_windows(ahead: bool, seed: int = 0) -> list:
    """60 still and 120 turned windows (+-20 deg): a source 40 deg left in 90 % of them, another 20 deg
    right in 60 %, and a peak at tau = 0 in every still window that is either a source straight ahead
    (`ahead`: it stays at tau = 0 at the start heading) or the robot-frame artefact (heard at 0 at every
    heading); two random peaks each."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(180):
        heading = 0.0 if i < 60 else math.radians(20.0) * math.sin(2 * math.pi * (i - 60) / 120)
        zero = A * math.sin(-heading) if ahead else 0.0
        taus = [zero]
        for bearing, share in ((40.0, 0.9), (-20.0, 0.6)):
            if rng.random() < share:
                taus.append(A * math.sin(math.radians(bearing) - heading) + rng.normal(0, 0.1 * SAMPLE))
        taus = np.r_[taus, rng.uniform(-A, A, 2)]
        out.append(turned(TdoaPeaks(i, taus, np.linspace(1.0, 0.5, taus.size), A), heading))
    return out


def _onsets_peaking_at(tau0: float):
    return lambda taus: 0.3 * np.exp(-(((np.asarray(taus) - tau0) / SAMPLE) ** 2))  # an onset peak at tau0


@pytest.mark.parametrize(
    ("ahead", "onset_at", "straight_onset", "chosen_zero"),
    [
        (True, 0.0, 0.8, True),  # stays at tau = 0 over the turn, the onsets from straight ahead: a source
        (False, 0.0, 0.8, False),  # the artefact turns with the robot: never a source
        (True, A * math.sin(math.radians(40)), 0.8, False),  # no onsets from ahead (a room-fixed noise)
        (True, 0.0, None, False),  # the rule off: the zone excluded as in the paper
    ],
    ids=["source-ahead", "artefact", "no-onsets", "off"],
)
def test_a_turn_tells_a_source_straight_ahead_from_the_tau_0_artefact(ahead, onset_at, straight_onset, chosen_zero):
    config = InitClusterConfig(sources=2, selection="coactivity", turn=20.0, straight_onset=straight_onset)
    windows = _zero_zone_windows(ahead)
    out = init_cluster(windows, config, onsets=_onsets_peaking_at(onset_at))
    left, right = A * math.sin(math.radians(40)), A * math.sin(math.radians(-20))
    expected = [0.0, left] if chosen_zero else [right, left]
    assert np.allclose(out.tdoa, expected, atol=0.5 * SAMPLE), np.array(out.tdoa) / SAMPLE
    # a still recording has no turned windows: the zone stays excluded whatever its onsets
    still = [w for w in windows if getattr(w, "delta", 0.0) == 0.0]
    again = init_cluster(still, config, onsets=_onsets_peaking_at(0.0))
    assert np.allclose(again.tdoa, [right, left], atol=0.5 * SAMPLE)
