"""The paper's tracker (nearest.py): the nearest peak to the eq. 21 prediction, joint order-keeping
assignment, loss and the widening gate, weak peaks refused, the motion-consistency test."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.records import CmdVel, Message
from soundservo.stages.trackers import base, nearest
from soundservo.stages.trackers.nearest import assign
from tests.stages.trackers.streams import (
    DT,
    SAMPLE,
    A,
    Tracker,
    TrackerConfig,
    TrackStage,
    init_of,
    jump_stream,
    peaks_of,
    run,
    scored,
    stream,
    within,
)


@pytest.fixture
def no_widening(monkeypatch: pytest.MonkeyPatch) -> None:
    """A gate that never widens: only the motion-consistency test can move a source far."""
    monkeypatch.setattr(base, "WIDEN_RATE", 0.0)


# --- synthetic streams -------------------------------------------------------------------------------


def test_one_moving_source_through_spurious_peaks_echoes_the_artefact_and_dropouts() -> None:
    n = 200
    # 1 to 11 samples, up to 0.16 sample per window; it never reaches the artefact at 0 (see below).
    truth = ((6.0 + 5.0 * np.sin(np.linspace(0, 2 * np.pi, n))) * SAMPLE)[:, None]
    drops = (range(50, 58), range(120, 126))
    tracks = run(Tracker([truth[0, 0]]), stream(truth, dropouts=drops))
    ok = within(tracks, truth, 0.5)[:, 0]
    measured = np.array([t.measured[0] for t in tracks])
    in_drop = np.isin(np.arange(n), np.r_[tuple(drops)])
    # Inside a dropout the prediction (no command) holds the last value and a spurious peak inside
    # the gate may be taken (the paper's tracker has no notion of a peak's plausibility), so the track
    # can wander; it must be back on the source within 5 windows after each dropout.
    settled = ~in_drop & ~np.isin(np.arange(n), np.r_[tuple(range(r.stop, r.stop + 5) for r in drops)])
    assert ok[settled].mean() >= 0.98 and measured[settled].all()
    assert all(ok[r.stop + 5] for r in drops)
    assert ok[~in_drop].mean() >= 0.9, ok[~in_drop].mean()


def test_a_still_artefact_captures_the_papers_tracker_where_the_source_crosses_it() -> None:
    """A source sweeping through tau = 0 where the artefact sits: the nearest-peak tracker stays on
    the artefact (documented limitation, measured here); the constant-velocity filter carries on."""
    n = 100
    truth = (np.linspace(6, -6, n) * SAMPLE)[:, None]  # 0.12 sample per window through 0
    peaks = stream(truth, echo=None, spurious=1, jitter=0.1, seed=11)
    after = slice(60, n)
    paper = within(run(Tracker([truth[0, 0]]), peaks), truth, 0.5)[after, 0].mean()
    kalman = within(run(Tracker([truth[0, 0]], TrackerConfig(filter="kalman")), peaks), truth, 0.5)[after, 0].mean()
    assert paper < 0.5 < kalman, (paper, kalman)


def test_two_sources_coming_close_keep_their_labels() -> None:
    n = 160
    s = np.linspace(0, 1, n)
    gap = 1.6 + 6.0 * np.abs(2 * s - 1)  # samples: 7.6 -> 1.6 at mid-run -> 7.6
    centre = 5.0 + 3.0 * s  # clear of the artefact at 0 (see the test of the artefact)
    truth = np.column_stack([centre - gap / 2, centre + gap / 2]) * SAMPLE
    tracks = run(Tracker(truth[0]), stream(truth, echo=None, spurious=3, jitter=0.15, seed=4))
    tdoa = np.array([t.tdoa for t in tracks])
    assert np.all(tdoa[:, 0] < tdoa[:, 1])  # never swapped, never merged
    ok = within(tracks, truth, 0.5)
    assert ok.all(axis=1).mean() >= 0.95, ok.all(axis=1).mean()


def test_two_sources_crossing_keep_the_order_of_the_init() -> None:
    """Crossing sources: the paper's labels are orders, so label 1 stays the smaller TDOA."""
    n = 160
    s = np.linspace(-1, 1, n)
    truth = np.column_stack([6 * s, -6 * s]) * SAMPLE
    tracks = run(Tracker(np.sort(truth[0])), stream(truth, echo=None, zero=False, spurious=2, seed=5))
    tdoa = np.array([t.tdoa for t in tracks])
    assert np.all(np.diff(tdoa, axis=1) > 0)
    ok = np.abs(tdoa - np.sort(truth, axis=1)) <= 0.5 * SAMPLE
    assert ok.all(axis=1).mean() >= 0.9, ok.all(axis=1).mean()


def test_lost_source_is_reported_and_reacquired_by_the_widening_gate(monkeypatch: pytest.MonkeyPatch) -> None:
    n = 120
    truth = np.full((n, 1), -4.0 * SAMPLE)
    truth[60:] = 5.0 * SAMPLE  # comes back 9 samples away after a 1 s silence (windows 40-59)
    peaks = stream(truth, dropouts=(range(40, 60),), spurious=0, zero=False, echo=None)
    stage = TrackStage(init_of([-4.0 * SAMPLE]), None, TrackerConfig())
    out = [stage.process(Message("/tdoa/peaks", p.stamp, p))[0].record for p in peaks[:60]]
    # Lost after MAX_LOST + 1 = 11 predicted windows; after 20 the gate is 1.5 + 2 * (20 - 3) samples,
    # more than the whole range 2A (28.9 samples).
    assert stage.lost_events == 1 and stage.lost_windows == 20 - 10
    np.testing.assert_allclose(stage.tracker.gates(A), min(1.5 + 2.0 * (20 - 3), 2 * A / SAMPLE) * SAMPLE)
    out += [stage.process(Message("/tdoa/peaks", p.stamp, p))[0].record for p in peaks[60:]]
    back = next(i for i in range(60, n) if out[i].measured[0])
    assert back == 60 and abs(out[60].tdoa[0] - truth[60, 0]) < 0.5 * SAMPLE
    assert not stage.lost.any()
    # A narrow gate that never widens does not get it back.
    monkeypatch.setattr(base, "WIDEN_RATE", 0.0)
    stuck = TrackStage(init_of([-4.0 * SAMPLE]), None, TrackerConfig())
    assert not any(stuck.process(Message("/tdoa/peaks", p.stamp, p))[0].record.measured[0] for p in peaks[60:])


def test_desired_and_error() -> None:
    tracker = Tracker([-1e-4, 2e-4], desired=[-2e-4, 3e-4])
    track = tracker.step(peaks_of(0, [2.1e-4, -1.1e-4]), None, DT)
    np.testing.assert_array_equal(track.tdoa, [-1.1e-4, 2.1e-4])
    np.testing.assert_allclose(track.error, [0.9e-4, -0.9e-4])
    nan = Tracker([1e-4]).step(peaks_of(0, []), None, DT)
    assert np.isnan(nan.desired).all() and np.isnan(nan.error).all() and not nan.measured[0]


@settings(max_examples=200, deadline=None)
@given(
    pred=st.lists(st.floats(-10, 10), min_size=1, max_size=3, unique=True),
    peaks=st.lists(st.floats(-12, 12), max_size=6, unique=True),
    gate=st.floats(0.5, 4),
)
def test_assignment_is_the_cheapest_order_keeping_one(pred: list[float], peaks: list[float], gate: float) -> None:
    """Brute force over every map source -> peak or none (no gate pruning) against assign."""
    p, z = np.sort(pred), np.array(peaks)
    gates = np.full(p.size, gate)

    def cost(combo: tuple[int, ...]) -> float:
        if any(j >= 0 and abs(z[j] - q) > gate for j, q in zip(combo, p, strict=True)):
            return np.inf
        taken = [j for j in combo if j >= 0]
        values = [z[j] if j >= 0 else q for j, q in zip(combo, p, strict=True)]
        if len(set(taken)) < len(taken) or any(b <= a for a, b in itertools.pairwise(values)):
            return np.inf
        return sum(1.0 if j < 0 else ((z[j] - q) / gate) ** 2 for j, q in zip(combo, p, strict=True))

    best = min(cost(c) for c in itertools.product(range(-1, z.size), repeat=p.size))
    got = assign(p, gates, z)  # no scores: the cost is the distance alone
    assert cost(got) == pytest.approx(best)  # "all predicted" is always allowed, so best is finite


# --- beyond the paper: weak peaks refused, the motion-consistency test -----------------------------------


def test_min_score_refuses_weak_peaks_and_predicts_instead() -> None:
    # the only peak inside the gate is weak: the paper takes it, min_score keeps the prediction
    peaks = [scored(i, [3.5 * SAMPLE, -8 * SAMPLE], [0.2, 0.9]) for i in range(5)]
    paper = run(Tracker([3.0 * SAMPLE]), peaks)
    strict = run(Tracker([3.0 * SAMPLE], TrackerConfig(min_score=0.3)), peaks)
    assert all(t.measured[0] for t in paper) and paper[-1].tdoa[0] == pytest.approx(3.5 * SAMPLE)
    assert not any(t.measured[0] for t in strict) and strict[-1].tdoa[0] == pytest.approx(3.0 * SAMPLE)


def test_reacquire_follows_a_source_that_outran_its_gate(no_widening: None) -> None:
    n, at = 60, 20
    truth, peaks = jump_stream(n, 3.0, 9.0, at)
    cfg = TrackerConfig(nearest={"reacquire_windows": 10, "reacquire_count": 4})
    tracks = run(Tracker([truth[0]], cfg), peaks)
    paper = run(Tracker([truth[0]]), peaks)
    ok = within(tracks, truth[:, None], 0.5)[:, 0]
    assert ok[:at].all()
    first = at + int(np.argmax(ok[at:]))
    # back on the source once the new place holds more of the last 10 windows' strong peaks than the
    # old one (6 against 4)
    assert first <= at + 6, first
    assert ok[first:].all()
    assert not within(paper, truth[:, None], 0.5)[at:, 0].any()  # the paper's gate never gets there


def test_reacquire_never_takes_the_artefact_nor_displaces_a_consistent_source() -> None:
    # the strong fan at 0 (score 0.9, every window) and a strong echo at +3 samples (as often as the
    # source) are consistent clusters too: a source followed just as consistently keeps its track
    rng = np.random.default_rng(2)
    truth = 7.0 * SAMPLE
    peaks = [scored(i, [truth + rng.normal(0, 0.1 * SAMPLE), 0.0, truth + 3 * SAMPLE], [0.8, 0.9, 0.8])
             for i in range(40)]  # fmt: skip
    tracker = Tracker([truth], TrackerConfig(nearest={"reacquire_windows": 10, "reacquire_count": 4}))
    tracks = run(tracker, peaks)
    assert tracker.reacquired == 0
    assert within(tracks, np.full((40, 1), truth), 0.5).all()


def test_reacquire_carries_remembered_peaks_by_the_robots_own_turn(no_widening: None) -> None:
    """The robot turns fast (0.8 rad/s, 0.7 sample per window) and a still source's peak outruns a
    narrow gate: its peaks line up only once each is carried by equation 21 to the current window."""
    from soundservo.stages.features import tdoa_jacobian

    n, cmd = 40, CmdVel(0.0, 0.8)
    tau = [2.0 * SAMPLE]
    for _ in range(n - 1):
        tau.append(tau[-1] + DT * float(tdoa_jacobian(np.array([tau[-1]]), A, 1.0, 0.1)[0] @ [0.0, 0.8]))
    truth = np.array(tau)
    peaks = [scored(i, [t], [0.8]) for i, t in enumerate(truth)]
    # the tracker starts 4 samples off, so only the motion-consistency test can bring it onto the source
    cfg = TrackerConfig(gate=0.5, nearest={"reacquire_windows": 8, "reacquire_count": 5})
    tracks = [Tracker([truth[0] + 4 * SAMPLE], cfg)]
    out = [tracks[0].step(p, cmd, DT) for p in peaks]
    ok = within(out, truth[:, None], 0.3)[:, 0]
    assert ok[10:].all() and tracks[0].reacquired >= 1


@given(st.integers(0, 10_000))
@settings(max_examples=15, deadline=None)
def test_reacquire_is_deterministic_and_keeps_the_label_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = np.array([[-6.0, 4.0]]) * SAMPLE + np.zeros((50, 1))
    peaks = []
    for i, row in enumerate(truth):
        taus = [*(row + rng.normal(0, 0.2 * SAMPLE, 2)), *rng.uniform(-A, A, 3)]
        peaks.append(scored(i, taus, [*rng.uniform(0.3, 1.0, 2), *rng.uniform(0.0, 1.0, 3)]))
    cfg = TrackerConfig(filter="kalman", min_score=0.3, nearest={"reacquire_windows": 10, "reacquire_count": 4})
    a = run(Tracker([-2.0 * SAMPLE, 9.0 * SAMPLE], cfg), peaks)
    b = run(Tracker([-2.0 * SAMPLE, 9.0 * SAMPLE], cfg), peaks)
    assert a == b
    assert all(t.tdoa[0] < t.tdoa[1] for t in a)


def test_zero_penalty_lets_a_source_beside_the_artefact_go(monkeypatch: pytest.MonkeyPatch) -> None:
    """A source walking away from tau = 0 past a fan's peak at 0: the nearest peak stays the fan
    until the source is half a gate away; with zero_penalty the source's own peak wins at once, and a
    source alone on the artefact is still measured. ZERO_PENALTY is 0 (no variant measured changed it)."""
    n = 30
    truth = np.linspace(0.0, 3.0, n) * SAMPLE  # 0.1 sample per window
    peaks = [scored(i, [t, 0.0], [0.6, 0.9]) if t > 0.5 * SAMPLE else scored(i, [0.0], [0.9])
             for i, t in enumerate(truth)]  # fmt: skip
    paper = run(Tracker([0.0], TrackerConfig(gate=2.5)), peaks)
    monkeypatch.setattr(nearest, "ZERO_PENALTY", 0.5)
    penalised = run(Tracker([0.0], TrackerConfig(gate=2.5)), peaks)
    assert all(t.measured[0] for t in penalised)
    assert within(penalised, truth[:, None], 0.5)[:, 0].all()
    assert not within(paper, truth[:, None], 0.5)[-5:, 0].any()  # still on the fan at 3 samples


def test_gated_windows_pass_through_the_motion_consistency_test() -> None:
    truth, peaks = jump_stream(30, 3.0, 9.0, 10)
    peaks[12:15] = [scored(i, [], []) for i in range(12, 15)]  # the tdoa stage's energy gate
    tracks = run(Tracker([truth[0]], TrackerConfig(nearest={"reacquire_windows": 10, "reacquire_count": 4})), peaks)
    assert not any(t.measured[0] for t in tracks[12:15])
    assert within(tracks, truth[:, None], 0.5)[-5:, 0].all()


# --- beyond the paper: bounded source rates, the grid filter, the source-rate accessor -------------------
