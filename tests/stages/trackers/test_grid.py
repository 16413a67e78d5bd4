"""The grid tracker (grid.py): a moving source through clutter, labels, the robot's own turn, the own rate,
the confidence gate (one source, and each source on its own peaks)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.records import CmdVel, TdoaPeaks
from soundservo.stages.confidence import window_confidence
from soundservo.stages.tdoa import GATE_FLOOR_WINDOW, TdoaConfig, tdoa_of_signal
from soundservo.stages.track import window_dt
from soundservo.stages.trackers import base
from soundservo.stages.trackers.grid import RATE_PRIOR
from tests.stages.trackers.streams import (
    DT,
    HOP_NS,
    SAMPLE,
    A,
    Tracker,
    TrackerConfig,
    clutter_stream,
    config,
    constant_rate,
    exact_tdoa,
    run,
    stream,
    turning_rms,
    within,
)


def test_grid_smooths_the_jitter_of_the_nearest_peak() -> None:
    assert turning_rms(TrackerConfig(filter="grid")) < 0.8 * turning_rms(TrackerConfig())


def test_grid_filter_follows_a_moving_source_through_clutter_where_kalman_is_dragged_off() -> None:
    """The source in 40 % of the windows, five spurious peaks in each: the Kalman filter takes
    whatever its gate holds and, once a spurious peak has moved it, may follow the clutter (measured,
    seeds 0-3: 0.61, 0.93, 0.81, 0.25 of the windows within one sample); the grid filter, which lets
    the evidence pile up over the windows, stays on the source (0.90, 0.93, 0.91, 0.79). (A persistent
    echo as frequent as the source, 2 samples away, defeats both: nothing tells them apart.)"""
    n = 150
    truth = (np.r_[np.full(20, -6.0), np.linspace(-6, 6, n - 20)] * SAMPLE)[:, None]  # ~0.09 sample/window
    grid, kalman = [], []
    for seed in range(4):
        peaks = clutter_stream(truth, seed)
        grid.append(within(run(Tracker([truth[0, 0]], TrackerConfig(filter="grid")), peaks), truth, 1.0)[:, 0].mean())
        kalman.append(
            within(run(Tracker([truth[0, 0]], TrackerConfig(filter="kalman")), peaks), truth, 1.0)[:, 0].mean()
        )
    assert min(grid) >= 0.75 and np.mean(grid) >= 0.85, grid
    assert min(kalman) < 0.5 and np.mean(kalman) < np.mean(grid) - 0.15, (grid, kalman)


def test_grid_filter_estimates_the_sources_own_rate() -> None:
    """A source at a constant 3 samples/s (robot still): source_rate() within 1 sample/s of it (the cell is
    1 sample/s), with the posterior's spread narrower than its prior's, RATE_PRIOR."""
    truth, peaks = constant_rate(3.0)
    tracker = Tracker([truth[0, 0]], TrackerConfig(filter="grid"))
    assert np.isinf(tracker.source_motion()[1]).all()  # no posterior before the first window
    run(tracker, peaks)
    assert abs(tracker.source_rate()[0] / SAMPLE - 3.0) < 1.0, tracker.source_rate() / SAMPLE
    assert not tracker.predicted()[0]
    rate, sigma, predicted = tracker.source_motion()  # what the moving-target term reads
    assert rate[0] == tracker.rate[0] and predicted[0] == 0
    assert 0 < sigma[0] < RATE_PRIOR * SAMPLE, sigma / SAMPLE


def test_grid_filter_two_sources_keep_their_labels_and_do_not_merge() -> None:
    n = 160
    s = np.linspace(0, 1, n)
    gap = 3.0 + 5.0 * np.abs(2 * s - 1)  # samples: 8 -> 3 at mid-run -> 8
    centre = 5.0 + 3.0 * s
    truth = np.column_stack([centre - gap / 2, centre + gap / 2]) * SAMPLE
    tracks = run(Tracker(truth[0], TrackerConfig(filter="grid")), stream(truth, echo=None, spurious=3, seed=4))
    tdoa = np.array([t.tdoa for t in tracks])
    assert np.all(tdoa[:, 0] < tdoa[:, 1])
    assert within(tracks, truth, 1.0).all(axis=1).mean() >= 0.95


def test_grid_filter_follows_the_robots_own_turn() -> None:
    """A still source, the robot turning at 0.3 rad/s with no peak at all for 20 windows: the grid
    posterior is carried by equation 21 like the Kalman prediction (same TDOA within 0.3 sample)."""
    d_x, omega, n = 0.1, 0.3, 60
    source = np.array([d_x + 2.0, 0.4])
    truth = np.array([exact_tdoa(source, 0, 0, omega * DT * (i + 1), d_x) for i in range(n)])[:, None]
    peaks = stream(truth, jitter=0.1, spurious=0, echo=None, zero=False, dropouts=(range(30, 50),), seed=2)
    cmd = CmdVel(0.0, omega)
    grid = np.array(
        [t.tdoa[0] for t in run(Tracker([truth[0, 0]], TrackerConfig(filter="grid", l_hat=2.0)), peaks, cmd)]
    )
    paper = np.array([t.tdoa[0] for t in run(Tracker([truth[0, 0]], TrackerConfig(l_hat=2.0)), peaks, cmd)])
    assert np.max(np.abs(grid[30:50] - paper[30:50])) < 0.3 * SAMPLE
    assert np.max(np.abs(grid - truth[:, 0])) < 1.0 * SAMPLE


# --- the confidence gate -----------------------------------------------------------------------------


def test_grid_confidence_gate_ignores_unreliable_windows_only() -> None:
    """With gate_confidence, a window whose confidence (stages.confidence: best score, its margin over
    the second peak, dB over the noise floor) is below it is no evidence: the track is predicted as if
    the window were empty; confident windows are taken as without the gate."""
    cfg = TrackerConfig(filter="grid", grid={"gate_confidence": 0.5})
    off = TrackerConfig(filter="grid")
    gated, plain, empty = Tracker([0.0], cfg), Tracker([0.0], off), Tracker([0.0], off)
    quiet = TdoaPeaks(stamp=HOP_NS, tdoa=[1e-5], score=[0.9], a=A, energy=1e-3)  # sets the noise floor
    for t in (gated, plain, empty):
        t.step(quiet, None, 0.053)
    # an ambiguous window: two peaks above min_score of nearly the same score, 10 dB over the floor
    ambiguous = TdoaPeaks(stamp=2 * HOP_NS, tdoa=[2e-4, -1e-4], score=[0.4, 0.39], a=A, energy=1e-2)
    assert window_confidence(np.array([[0.4, 0.39]]), np.array([10.0]))[0] < 0.5
    none = TdoaPeaks(stamp=2 * HOP_NS, tdoa=[], score=[], a=A, energy=1e-2)
    g, p, e = gated.step(ambiguous, None, 0.053), plain.step(ambiguous, None, 0.053), empty.step(none, None, 0.053)
    assert g.tdoa[0] == e.tdoa[0] and not g.measured[0]  # ignored: exactly the empty window's prediction
    assert p.tdoa[0] != e.tdoa[0]  # without the gate the same window moves the track
    # a clear window: one strong peak far over the floor passes the gate and is taken
    clear = TdoaPeaks(stamp=3 * HOP_NS, tdoa=[2e-5], score=[0.95], a=A, energy=1e-2)
    assert window_confidence(np.array([[0.95, np.nan]]), np.array([10.0]))[0] >= 0.5
    g, p = gated.step(clear, None, 0.053), plain.step(clear, None, 0.053)
    assert g.measured[0] and p.measured[0]


@pytest.mark.parametrize("threshold", [0.3, 0.5])
def test_tracker_confidence_gate_keeps_the_windows_the_tdoa_stage_gate_keeps(threshold: float) -> None:
    """The tracker's gate at T takes exactly the windows that the TDOA stage's own `gate_confidence` T
    keeps (same features, same 3 s noise floor: 56 windows), so the stage's keep share and precision
    (bench/fit_confidence.py's table) are the tracker's gate's: the tracker gated at T on the ungated
    stream gives the very track of the ungated tracker on the stream the stage gated at T."""
    from tests.stages.test_tdoa import tdoa_delayed_pair  # a test module: imported where it is used

    rng = np.random.default_rng(11)
    n = 120 * 850
    x = 0.1 * rng.standard_normal((n, 2))  # diffuse noise alone between the two spurts
    tau = 3 / 16000
    x[20 * 850 : 50 * 850] += tdoa_delayed_pair(30 * 850, 16000, tau, 15, seed=20)  # a clean spurt
    # then the source and an equal one at -5 samples, both in their own noise: ambiguous windows
    x[70 * 850 : 100 * 850] += tdoa_delayed_pair(30 * 850, 16000, tau, -5, seed=70)
    x[70 * 850 : 100 * 850] += tdoa_delayed_pair(30 * 850, 16000, -5 / 16000, -5, seed=71)
    cfg = TdoaConfig()
    assert round(GATE_FLOOR_WINDOW * cfg.rate / cfg.plan().hop) == base.noise_floor_windows(cfg.plan().hop / cfg.rate)
    ungated = tdoa_of_signal(x, 16000, cfg)
    gated = tdoa_of_signal(x, 16000, dataclasses.replace(cfg, gate_confidence=threshold))
    dropped = sum(u.tdoa.size > 0 and g.tdoa.size == 0 for u, g in zip(ungated, gated, strict=True))
    assert 10 < dropped < len(ungated) - 25  # the gate acted, and kept the clean spurt

    def track(peaks: list[TdoaPeaks], gate: float | None) -> tuple[np.ndarray, np.ndarray]:
        """TDOA (s) and measured flag of each window, the default tracker (the grid filter), one source."""
        tracker, previous, out = Tracker([tau], config("default", grid={"gate_confidence": gate})), None, []
        for p in peaks:
            t = tracker.step(p, None, window_dt(previous, p.stamp))
            out.append((t.tdoa[0], t.measured[0]))
            previous = p.stamp
        return np.array([o[0] for o in out]), np.array([o[1] for o in out])

    for a, b in zip(track(ungated, threshold), track(gated, None), strict=True):
        np.testing.assert_array_equal(a, b)
    # and the gate matters: windows of the source the ungated tracker takes are predicted over
    assert np.sum(track(ungated, None)[1] & ~track(ungated, threshold)[1]) >= 3


def test_per_source_confidence_gate_weighs_each_source_on_its_own_peaks() -> None:
    """gate_per_source (K >= 2): a source's confidence is that of the peaks outside the other sources'
    gates, so the other source is no rival peak (a window the window's own confidence would gate keeps
    both), while a source whose own neighbourhood holds two near-equal peaks is predicted over and the
    other source still takes its peak."""
    each = config("default", grid={"gate_confidence": 0.5, "gate_per_source": True})
    off = config("default", grid={"gate_confidence": 0.5})  # K = 2: no confidence gate
    init = [-3e-4, 3e-4]
    gated, plain, alone = (Tracker(init, c) for c in (each, off, off))
    quiet = TdoaPeaks(stamp=HOP_NS, tdoa=init, score=[0.9, 0.9], a=A, energy=1e-3)  # the noise floor
    for t in (gated, plain, alone):
        t.step(quiet, None, DT)
    # both sources clean, of about the same score, 10 dB over the floor
    two = TdoaPeaks(stamp=2 * HOP_NS, tdoa=init, score=[0.5, 0.49], a=A, energy=1e-2)
    assert window_confidence(np.array([[0.5, 0.49]]), np.array([10.0]))[0] < 0.5  # the window's own: low
    assert window_confidence(np.array([[0.49, np.nan]]), np.array([10.0]))[0] >= 0.5  # each source's
    for t in (gated, plain, alone):
        assert t.step(two, None, DT).measured.tolist() == [True, True]
    # source 1's neighbourhood: two near-equal peaks 1 sample apart (a reflection as strong as it)
    tdoa, score = [-3e-4, 3e-4, 3e-4 + SAMPLE], [0.9, 0.45, 0.44]
    assert window_confidence(np.array([[0.45, 0.44]]), np.array([10.0]))[0] < 0.5
    ambiguous = TdoaPeaks(stamp=3 * HOP_NS, tdoa=tdoa, score=score, a=A, energy=1e-2)
    g, p = gated.step(ambiguous, None, DT), plain.step(ambiguous, None, DT)
    only0 = alone.step(TdoaPeaks(stamp=3 * HOP_NS, tdoa=tdoa[:1], score=score[:1], a=A, energy=1e-2), None, DT)
    assert g.measured.tolist() == [True, False] and p.measured.tolist() == [True, True]
    np.testing.assert_array_equal(g.tdoa, only0.tdoa)  # source 1 ignored its peaks: as if they were not there


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_per_source_gate_with_one_source_is_the_window_gate(seed: int) -> None:
    """With K = 1 every peak is the source's own: gate_per_source changes nothing, bit for bit."""
    rng = np.random.default_rng(seed)
    peaks = []
    for i in range(40):
        n = int(rng.integers(0, 6))
        peaks.append(
            TdoaPeaks(
                stamp=(i + 1) * HOP_NS,
                tdoa=rng.uniform(-A, A, n),
                score=np.sort(rng.uniform(0, 1, n))[::-1],
                a=A,
                energy=float(10 ** rng.uniform(-5, -2)),
            )
        )
    tracks = []
    for per_source in (False, True):
        t = Tracker([0.0], config("default", grid={"gate_confidence": 0.4, "gate_per_source": per_source}))
        tracks.append([(s.tdoa[0], s.measured[0]) for s in (t.step(p, None, DT) for p in peaks)])
    assert tracks[0] == tracks[1]


def test_grid_rate_jump_spreads_that_share_of_the_rate_over_every_rate_cell() -> None:
    """With no random walks, one prediction keeps each rate row's mass but for the jumps of a Poisson
    process of rate lambda: P(jump in dt) = 1 - exp(-lambda dt), spread alike over the rate cells."""
    from soundservo.stages.trackers.grid import GridConfig, _Grid

    lam = 2.0
    c = GridConfig(rate_jump=lam, diffusion=0.0, rate_diffusion=0.0)
    g = _Grid(0.0, A, c, 1.0 / SAMPLE)
    g.p = np.zeros_like(g.p)
    row, col = g.v.size // 2 + 3, g.t.size // 2  # 3 samples/s, tau = 0: every row stays inside [-A, A]
    g.p[row, col] = 1.0
    g.predict(np.zeros(g.t.size), DT)
    jump = 1.0 - np.exp(-lam * DT)
    expected = np.full(g.v.size, jump / g.v.size)
    expected[row] += 1.0 - jump
    np.testing.assert_allclose(g.p.sum(axis=1), expected, rtol=1e-12)
    # the mass moved by the rate it had over dt (3 samples/s; a jump changes the rate from then on)
    means = (g.p * g.t[None, :]).sum(axis=1) / g.p.sum(axis=1)
    np.testing.assert_allclose(means, g.v[row] * DT, atol=1e-12)


def test_grid_rate_jump_takes_up_a_source_that_starts_fast_sooner() -> None:
    """A source still at 0 for 2 s that then moves at 10 samples/s (a walker at 40 deg/s, 1.5 m away), the
    fan's peak at 0 in every window: with jumps of the rate the track follows it within one sample sooner
    and more often than with the random walk alone."""
    n, start = 100, 38
    k = np.arange(n)
    truth = (np.maximum(k - start, 0) * DT * 10.0 * SAMPLE)[:, None]
    truth = np.minimum(truth, 0.9 * A)
    peaks = stream(truth, spurious=2, echo=None, jitter=0.2, seed=4)
    share = {}
    for lam in (0.0, 1.0):
        cfg = config("default", grid={"max_rate": 16.0, "rate_jump": lam, "gate_confidence": None})
        ok = within(run(Tracker([0.0], cfg), peaks), truth, 1.0)[start:, 0]
        share[lam] = float(ok.mean())
    assert share[1.0] > share[0.0] + 0.15, share  # measured 0.94 against 0.66
    assert share[1.0] > 0.9, share
