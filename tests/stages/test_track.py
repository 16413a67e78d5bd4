"""The tracker: synthetic peak streams with known truth, the prediction against exact geometry, labels,
loss and re-acquisition, determinism, bad inputs, and a simulated reverberant room."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pyroomacoustics as pra
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import fftconvolve

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.pipeline import preset_config
from soundservo.stages import track as _track
from soundservo.stages.base import run_stage
from soundservo.stages.init_cluster import InitClusterConfig, init_cluster
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal
from soundservo.stages.track import _assign, window_dt

# These tests were written for the paper's tracker: without a config they get its preset, and a
# test's changes apply on top of it (the default preset's tracker is tested in tests/test_presets.py).


def TrackerConfig(**overrides: object) -> _track.TrackerConfig:  # noqa: N802
    return preset_config(_track.TrackerConfig, "paper", **overrides)


def Tracker(init, config=None, **kw) -> _track.Tracker:  # noqa: N802
    return _track.Tracker(init, config or TrackerConfig(), **kw)


def TrackStage(init, desired=None, config=None, **kw) -> _track.TrackStage:  # noqa: N802
    return _track.TrackStage(init, desired, config or TrackerConfig(), **kw)


RATE = 16000.0
SAMPLE = 1.0 / RATE
C = 343.0
D = 0.31
A = D / C
HOP_NS = 53_125_000  # 850 samples at 16 kHz
DT = HOP_NS * 1e-9


def _peaks(i: int, tdoa: list[float]) -> TdoaPeaks:
    return TdoaPeaks(stamp=(i + 1) * HOP_NS, tdoa=tdoa, score=np.linspace(1, 0.5, len(tdoa)), a=A, energy=1e-3)


def _init(tdoa: list[float]) -> TdoaInit:
    return TdoaInit(stamp=0, tdoa=tdoa, frequency=[1.0] * len(tdoa), mean_rank=[0.0] * len(tdoa), windows=40)


def stream(
    truth: np.ndarray,
    *,
    spurious: int = 2,
    zero: bool = True,
    echo: float | None = 3.0,
    dropouts: tuple[range, ...] = (),
    jitter: float = 0.15,
    true_first: float = 0.0,
    gated: bool = True,
    seed: int = 0,
) -> list[TdoaPeaks]:
    """Peaks of windows with known truth (windows x sources, s): each true TDOA jittered by `jitter`
    samples, an echo that follows the first source at +`echo` samples, the tau = 0 artefact, random
    spurious peaks. In the windows of `dropouts` the sources are silent: the tdoa stage's energy gate
    gives an empty window (`gated`), or (not gated) another sound leaves only spurious/artefact peaks.
    The peaks are in a random order (rank says nothing), except that with probability `true_first`
    the true peaks come first (the direct path is usually the strongest)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, row in enumerate(truth):
        silent = any(i in r for r in dropouts)
        if silent and gated:
            out.append(_peaks(i, []))
            continue
        true = [] if silent else [t + rng.normal(0, jitter * SAMPLE) for t in row]
        other = [min(row[0] + echo * SAMPLE, A)] if echo is not None and not silent else []
        other += list(rng.uniform(-A, A, spurious)) + ([0.0] if zero else [])
        if rng.random() < true_first:
            peaks = true + [other[j] for j in rng.permutation(len(other))]
        else:
            peaks = [(true + other)[j] for j in rng.permutation(len(true) + len(other))]
        out.append(_peaks(i, peaks))
    return out


def run(tracker: Tracker, peaks: list[TdoaPeaks], cmd: CmdVel | None = None) -> list[TdoaTrack]:
    return [tracker.step(p, cmd, DT) for p in peaks]


def within(tracks: list[TdoaTrack], truth: np.ndarray, samples: float) -> np.ndarray:
    """Per window and source: |tracked - truth| <= samples."""
    return np.abs(np.array([t.tdoa for t in tracks]) - truth) <= samples * SAMPLE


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


def test_lost_source_is_reported_and_reacquired_by_the_widening_gate() -> None:
    n = 120
    truth = np.full((n, 1), -4.0 * SAMPLE)
    truth[60:] = 5.0 * SAMPLE  # comes back 9 samples away after a 1 s silence (windows 40-59)
    peaks = stream(truth, dropouts=(range(40, 60),), spurious=0, zero=False, echo=None)
    config = TrackerConfig(max_lost=10, widen_after=5, widen_rate=0.6)
    stage = TrackStage(_init([-4.0 * SAMPLE]), None, config)
    out = [stage.process(Message("/tdoa/peaks", p.stamp, p))[0].record for p in peaks]
    # Lost after 11 predicted windows; at window 60 the gate is 1.5 + 0.6 * (20 - 5) = 10.5 samples.
    assert stage.lost_events == 1 and stage.lost_windows == 20 - 10
    back = next(i for i in range(60, n) if out[i].measured[0])
    assert back == 60 and abs(out[60].tdoa[0] - truth[60, 0]) < 0.5 * SAMPLE
    assert not stage.lost.any()
    # A narrow gate that never widens does not get it back.
    stuck = TrackStage(_init([-4.0 * SAMPLE]), None, TrackerConfig(widen_rate=0.0))
    assert not any(stuck.process(Message("/tdoa/peaks", p.stamp, p))[0].record.measured[0] for p in peaks[60:])


def test_desired_and_error() -> None:
    tracker = Tracker([-1e-4, 2e-4], desired=[-2e-4, 3e-4])
    track = tracker.step(_peaks(0, [2.1e-4, -1.1e-4]), None, DT)
    np.testing.assert_array_equal(track.tdoa, [-1.1e-4, 2.1e-4])
    np.testing.assert_allclose(track.error, [0.9e-4, -0.9e-4])
    nan = Tracker([1e-4]).step(_peaks(0, []), None, DT)
    assert np.isnan(nan.desired).all() and np.isnan(nan.error).all() and not nan.measured[0]


@settings(max_examples=200, deadline=None)
@given(
    pred=st.lists(st.floats(-10, 10), min_size=1, max_size=3, unique=True),
    peaks=st.lists(st.floats(-12, 12), max_size=6, unique=True),
    gate=st.floats(0.5, 4),
)
def test_assignment_is_the_cheapest_order_keeping_one(pred: list[float], peaks: list[float], gate: float) -> None:
    """Brute force over every map source -> peak or none (no gate pruning) against _assign."""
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
    got = _assign(p, gates, z)  # no scores: the cost is the distance alone
    assert cost(got) == pytest.approx(best)  # "all predicted" is always allowed, so best is finite


# --- the prediction model (paper eq. 21) against the exact geometry ----------------------------------


def exact_tdoa(source_world: np.ndarray, x: float, y: float, theta: float, d_x: float) -> float:
    """tau = (|S - M_right| - |S - M_left|) / c, microphones at (d_x, +-d/2) in the robot frame."""
    c, s = np.cos(theta), np.sin(theta)
    rel = source_world - np.array([x, y])
    sx, sy = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]  # source in the robot frame
    left, right = np.hypot(sx - d_x, sy - D / 2), np.hypot(sx - d_x, sy + D / 2)
    return float((right - left) / C)


def predicted_run(source: np.ndarray, cmd: CmdVel, steps: int, l_hat: float, d_x: float = 0.1):
    """Tracker fed only empty windows under a constant command, and the robot integrated exactly.

    Returns the predicted and the exact TDOAs after each step, and the robot poses (x, y, theta)
    before the first and after each step."""
    tracker = Tracker([exact_tdoa(source, 0, 0, 0, d_x)], TrackerConfig(l_hat=l_hat, d_x=d_x))
    poses = [(0.0, 0.0, 0.0)]
    pred = []
    for i in range(steps):
        # The window after the first one sees the command applied during DT (dt of the first is 0).
        pred.append(tracker.step(_peaks(i, []), cmd, DT if i else 0.0).tdoa[0])
        x, y, th = poses[-1]
        if i == 0:
            continue
        if cmd.omega == 0:
            x, y = x + cmd.u * DT * np.cos(th), y + cmd.u * DT * np.sin(th)
        else:  # the exact unicycle arc
            r, th1 = cmd.u / cmd.omega, th + cmd.omega * DT
            x, y = x + r * (np.sin(th1) - np.sin(th)), y - r * (np.cos(th1) - np.cos(th))
        poses.append((x, y, th + cmd.omega * DT))
    exact = [exact_tdoa(source, *pose, d_x) for pose in poses]
    return np.array(pred), np.array(exact), poses


def _in_robot(source: np.ndarray, pose: tuple[float, float, float], d_x: float) -> tuple[float, float]:
    """The source seen from M: (x, y) in the microphone frame."""
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    rel = source - np.array([x, y])
    return c * rel[0] + s * rel[1] - d_x, -s * rel[0] + c * rel[1]


def far_field_gap(source: np.ndarray, poses, d_x: float) -> float:
    """Largest |exact - far field| over the poses: what the far-field model cannot explain."""
    gaps = []
    for pose in poses:
        sx, sy = _in_robot(source, pose, d_x)
        gaps.append(abs(exact_tdoa(source, *pose, d_x) - A * sy / np.hypot(sx, sy)))
    return max(gaps)


def euler_error(exact: np.ndarray) -> float:
    """Euler's error over the run: 0.5 * max|d2tau/dt2| * T * dt, the curvature from the exact TDOAs."""
    curvature = np.max(np.abs(np.diff(exact, 2))) / DT**2 if exact.size > 2 else 0.0
    return 0.5 * curvature * (exact.size - 1) * DT * DT


@pytest.mark.parametrize("distance", [1.0, 3.0])
def test_prediction_follows_a_turn_in_place(distance: float) -> None:
    """Turning at 0.4 rad/s for 1.5 s with the source 30 deg to the left at `distance`, l_hat = the
    true range from M. Bound: twice the far-field model's own largest error along the turn (it
    predicts changes, so its offsets at the start and now add at worst) plus Euler's error."""
    d_x, omega, steps = 0.1, 0.4, 30
    bearing = np.radians(30)
    source = np.array([d_x + distance * np.cos(bearing), distance * np.sin(bearing)])
    pred, exact, poses = predicted_run(source, CmdVel(0.0, omega), steps, l_hat=distance, d_x=d_x)
    bound = 2 * far_field_gap(source, poses, d_x) + euler_error(exact) + 1e-9
    assert np.max(np.abs(pred - exact)) <= bound
    assert exact[0] - exact[-1] > 8 * SAMPLE  # the turn moved the TDOA by far more than the bound
    assert bound < 0.5 * SAMPLE


def test_prediction_error_from_a_wrong_range_is_the_dx_term() -> None:
    """l_hat = 1 m for a source at 3 m: the turn's Jacobian term D_x nu^2 / (A l) is off by
    D_x nu^2 / A * |1/l_hat - 1/l| <= D_x A |1/l_hat - 1/l| per rad, integrated over the turn."""
    d_x, omega, steps = 0.1, 0.4, 30
    source = np.array([d_x + 3.0 * np.cos(0.5), 3.0 * np.sin(0.5)])
    pred, exact, poses = predicted_run(source, CmdVel(0.0, omega), steps, l_hat=1.0, d_x=d_x)
    good, _, _ = predicted_run(source, CmdVel(0.0, omega), steps, l_hat=3.0, d_x=d_x)
    model = d_x * A * abs(1 / 1.0 - 1 / 3.0) * omega * (steps - 1) * DT
    base = 2 * far_field_gap(source, poses, d_x) + euler_error(exact)
    assert np.max(np.abs(pred - exact)) <= model + base
    assert np.max(np.abs(pred - good)) > 0.3 * model  # the wrong range does show


def test_prediction_follows_a_forward_drive() -> None:
    """Driving at 0.3 m/s for 1.5 s, source 57 deg left at 1.5 m; l_hat stays 1.5 m while the range
    shrinks. Bound: the translation term's range error, sum of |tau nu / A| u |1/l_hat - 1/l| dt
    along the exact path, plus the far-field and Euler terms."""
    d_x, u, steps, l0 = 0.1, 0.3, 30, 1.5
    source = np.array([d_x + l0 * np.cos(1.0), l0 * np.sin(1.0)])
    pred, exact, poses = predicted_run(source, CmdVel(u, 0.0), steps, l_hat=l0, d_x=d_x)
    ranges = np.array([np.hypot(*_in_robot(source, pose, d_x)) for pose in poses])
    nu = np.sqrt(A**2 - exact**2)
    range_term = np.cumsum(np.abs(exact * nu / A) * u * np.abs(1 / l0 - 1 / ranges) * DT)
    bound = range_term + 2 * far_field_gap(source, poses, d_x) + euler_error(exact) + 1e-9
    assert exact[-1] - exact[0] > 1.5 * SAMPLE
    assert np.all(np.abs(pred - exact) <= bound)
    assert np.max(np.abs(pred - exact)) < 0.1 * SAMPLE


# --- the stage: commands, determinism, bad inputs -----------------------------------------------------


def _log(peaks: list[TdoaPeaks], cmds: list[tuple[int, CmdVel]]) -> list[Message]:
    msgs = [Message("/tdoa/peaks", p.stamp, p) for p in peaks] + [Message("/cmd_vel", t, c) for t, c in cmds]
    return sorted(msgs, key=lambda m: m.log_time)  # stable: a peaks window comes before a command at its time


def test_command_stamped_at_a_window_applies_to_the_next_one() -> None:
    peaks = [_peaks(i, []) for i in range(4)]
    cmd = CmdVel(0.0, 0.5)
    out = [m.record for m in run_stage(TrackStage(_init([1e-4])), _log(peaks, [(peaks[1].stamp, cmd)]))]
    ref = Tracker([1e-4])
    expect = [ref.step(peaks[0], None, 0.0), ref.step(peaks[1], None, DT)]
    expect += [ref.step(peaks[2], cmd, DT), ref.step(peaks[3], cmd, DT)]
    assert out == expect
    assert out[1].tdoa[0] == 1e-4 and out[2].tdoa[0] < 1e-4  # turning left moves the source right
    # The same log with the command sorted before the window of its own time gives the same track.
    msgs = _log(peaks, [])
    msgs.insert(1, Message("/cmd_vel", peaks[1].stamp, cmd))
    assert [m.record for m in run_stage(TrackStage(_init([1e-4])), msgs)] == out


@pytest.mark.parametrize("mode", ["paper", "alpha-beta", "kalman", "grid"])
def test_offline_stage_and_step_by_step_tracker_agree_bit_for_bit(mode: str) -> None:
    rng = np.random.default_rng(7)
    truth = np.column_stack([np.linspace(-6, -2, 80), np.linspace(5, 3, 80)]) * SAMPLE
    peaks = stream(truth, seed=8)
    cmds = [(p.stamp, CmdVel(float(rng.uniform(-0.2, 0.3)), float(rng.uniform(-0.5, 0.5)))) for p in peaks]
    config = TrackerConfig(filter=mode)
    offline = [m.record for m in run_stage(TrackStage(_init(truth[0]), [0.0, 1e-4], config), _log(peaks, cmds))]
    servo, last, previous = Tracker(truth[0], config, desired=[0.0, 1e-4]), None, None
    online = []
    for p, (_, c) in zip(peaks, cmds, strict=True):
        online.append(servo.step(p, last, window_dt(previous, p.stamp)))
        last, previous = c, p.stamp
    assert offline == online
    again = [m.record for m in run_stage(TrackStage(_init(truth[0]), [0.0, 1e-4], config), _log(peaks, cmds))]
    assert again == offline


def test_replaying_a_servo_log_reproduces_its_track() -> None:
    """Servo's loop (soundservo.stages.servo): init-cluster on the first N windows (commanding 0), then
    at the window that completes the init it builds the Tracker and steps it with the last command,
    dt from the previous window's stamp. TrackStage(start=init.stamp) on the logged peaks and
    commands must give the same /track bit for bit."""
    rng = np.random.default_rng(12)
    truth = np.column_stack([np.linspace(-6, -2, 90), np.linspace(5, 3, 90)]) * SAMPLE
    peaks = stream(truth, seed=13)
    n_init, log, init, tracker, cmd, previous, served = 15, [], None, None, CmdVel(0.0, 0.0), None, []
    for i, p in enumerate(peaks):
        log.append(Message("/tdoa/peaks", p.stamp, p))
        if i + 1 == n_init:
            init = init_cluster(peaks[:n_init], InitClusterConfig(sources=2, windows=n_init))
            tracker = Tracker(init, TrackerConfig(filter="kalman"), desired=[-1e-4, 1e-4], a=p.a)
        if tracker is not None:
            served.append(tracker.step(p, cmd, window_dt(previous, p.stamp)))
            cmd = CmdVel(float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.7, 0.7)))
        previous = p.stamp
        log.append(Message("/cmd_vel", p.stamp, cmd))
    stage = TrackStage(init, [-1e-4, 1e-4], TrackerConfig(filter="kalman"), start=init.stamp)
    assert [m.record for m in run_stage(stage, log)] == served


def test_filter_uses_the_commanded_velocity_and_smooths_jitter() -> None:
    """A still source, the robot turning: with jittery peaks (0.5 sample), the Kalman filter's
    estimate is closer to the truth than the paper's raw nearest peak."""
    d_x, omega, n = 0.1, 0.3, 100
    source = np.array([d_x + 2.0, 0.4])
    truth = np.array([exact_tdoa(source, 0, 0, omega * DT * (i + 1), d_x) for i in range(n)])[:, None]
    peaks = stream(truth, jitter=0.5, spurious=1, echo=None, zero=False, seed=9)
    rms = {}
    for mode in ("paper", "kalman", "alpha-beta", "grid"):
        tracks = run(Tracker([truth[0, 0]], TrackerConfig(filter=mode, l_hat=2.0)), peaks, CmdVel(0.0, omega))
        rms[mode] = float(np.sqrt(np.mean((np.array([t.tdoa for t in tracks]) - truth)[20:] ** 2)) / SAMPLE)
    assert rms["kalman"] < 0.8 * rms["paper"], rms
    assert rms["alpha-beta"] < rms["paper"], rms
    assert rms["grid"] < 0.8 * rms["paper"], rms


def test_bad_inputs() -> None:
    with pytest.raises(BadInput, match="differ in K"):
        TrackStage(_init([1e-4, 2e-4]), [0.0])
    with pytest.raises(BadInput, match="ascending"):
        TrackStage(_init([1e-4, 2e-4]), [3e-4, -3e-4])
    with pytest.raises(BadInput, match="ascending"):
        Tracker([2e-4, 1e-4])
    stage = TrackStage(_init([1e-4]), [2 * A])
    with pytest.raises(BadInput, match=r"outside \[-A, A\]"):
        stage.process(Message("/tdoa/peaks", HOP_NS, _peaks(0, [1e-4])))
    with pytest.raises(BadInput, match="no /tdoa/peaks"):
        list(run_stage(TrackStage(_init([1e-4])), []))
    two = TrackStage(_init([-1e-4, 1e-4]))
    with pytest.raises(BadInput, match=r"K > p"):
        list(run_stage(two, [Message("/tdoa/peaks", HOP_NS, _peaks(0, [1e-4]))]))
    with pytest.raises(BadInput, match="at least 1"):
        Tracker([])
    with pytest.raises(BadInput, match="filter"):
        TrackerConfig(filter="particle")  # type: ignore[arg-type]


def test_parameters_are_json_ready() -> None:
    stage = TrackStage(_init([-1e-4, 1e-4]), None, TrackerConfig(filter="kalman"))
    params = json.loads(json.dumps(stage.parameters()))
    assert params["filter"] == "kalman" and params["desired"] == [None, None] and params["gate"] == 1.5


# --- a simulated reverberant room (pyroomacoustics) ---------------------------------------------------

SPEECH = Path(__file__).resolve().parents[2] / "data" / "speech" / "librispeech_198-209-0000.ogg"
ROOM = (7.0, 5.5, 3.0)  # m
ROBOT = np.array([3.0, 2.6])  # drive axle in the room (m), heading +x
HEIGHT = 1.2  # microphones and sources (m)
D_X = 0.1


def bursts(seconds: float, rate: int, seed: int) -> np.ndarray:
    """The paper's second source: 25 ms of white Gaussian noise, then 25 ms of silence, in a loop."""
    x = np.random.default_rng(seed).normal(0, 0.1, round(seconds * rate))
    on = (np.arange(x.size) // round(0.025 * rate)) % 2 == 0
    return x * on


def mics() -> np.ndarray:
    """(3, 2) room coordinates of the left and right microphones (robot heading +x, left = +y)."""
    m = ROBOT + np.array([D_X, 0.0])
    return np.array([[m[0], m[0]], [m[1] + D / 2, m[1] - D / 2], [HEIGHT, HEIGHT]])


def _rir(position: np.ndarray, rt60: float, order: int | None, rate: int) -> list[np.ndarray]:
    absorption, full_order = pra.inverse_sabine(rt60, ROOM)
    room = pra.ShoeBox(ROOM, fs=rate, materials=pra.Material(absorption), max_order=order or full_order)
    room.add_source([position[0], position[1], HEIGHT])
    room.add_microphone_array(mics())
    room.compute_rir()
    return [np.asarray(room.rir[m][0]) for m in range(2)]


def render(
    paths: list[np.ndarray],
    signals: list[np.ndarray],
    *,
    rt60: float,
    snr_db: float,
    rate: int = 16000,
    block: float = 0.1,
    early_order: int = 10,
    seed: int = 0,
) -> np.ndarray:
    """Two-channel capture (n, 2) of moving sources in a shoebox room.

    Each source's signal is cut into blocks of `block` s; block b is convolved with the room response
    at paths[s][b] (room (x, y), m). The early part (image sources up to `early_order`) is computed
    per block; the late part (higher orders) once, at the path's middle, since the diffuse tail hardly
    depends on the position: full-order RIR there minus its early part, so nothing is counted twice.
    White noise, independent per microphone, sets the SNR (re the mean power of the reverberant sum).
    """
    n = signals[0].size
    out = np.zeros((n, 2))
    step = round(block * rate)
    for path, sig in zip(paths, signals, strict=True):
        mid = path[len(path) // 2]
        full, early = _rir(mid, rt60, None, rate), _rir(mid, rt60, early_order, rate)
        for m in range(2):
            tail = full[m].copy()
            tail[: early[m].size] -= early[m]
            out[:, m] += fftconvolve(sig, tail)[:n]
        for b, pos in enumerate(path):
            lo = b * step
            for m, h in enumerate(_rir(pos, rt60, early_order, rate)):
                wet = fftconvolve(sig[lo : lo + step], h)
                end = min(n, lo + wet.size)
                out[lo:end, m] += wet[: end - lo]
    noise = np.random.default_rng(seed).normal(size=out.shape)
    return out + noise * np.sqrt(np.mean(out**2) / 10 ** (snr_db / 10))


def arc(bearings_deg: np.ndarray, radius: float) -> np.ndarray:
    """Room positions (b, 2) on a circle of `radius` around M at the given bearings (CCW from ahead)."""
    b = np.radians(bearings_deg)
    return ROBOT + np.array([D_X, 0.0]) + radius * np.column_stack([np.cos(b), np.sin(b)])


def truth_of(path: np.ndarray) -> np.ndarray:
    """Exact (near-field) TDOA of each block position, robot still at ROBOT heading +x."""
    return np.array([exact_tdoa(p - ROBOT, 0.0, 0.0, 0.0, D_X) for p in path])


def window_truth(tracks: list[TdoaTrack], truth_blocks: np.ndarray, block: float) -> np.ndarray:
    """Truth of each window: the block holding the window's centre (26.6 ms before its end)."""
    centre = np.array([t.stamp for t in tracks]) * 1e-9 - 0.0266
    return truth_blocks[np.clip((centre / block).astype(int), 0, truth_blocks.size - 1)]


# The front end these numbers were measured with (paper frames, Hann, max pooling, no score gate). With
# issue 11's defaults (coherence over 3 windows) the best peak is within one sample in 72 % and 76 % of
# these windows (47 % and 35 % here), but the Kalman tracker follows 99 % and 69 %: its tuning for the
# new front end (smoother peaks that lag a fast source by up to a window) is issue 11's tracker part.
FRONT_END = TdoaConfig(
    analysis_frame=None,
    frame_overlap=0.0,
    context=1,
    weighting="phat",
    pooling="max",
    gate_score=None,
    onset_frames=0,
    context_decay=1.0,
)


@pytest.fixture(scope="module")
def moving_source_runs():
    """Two runs of 5 s of real read speech (LibriSpeech, data/speech; two different 5 s segments) at
    RT60 0.58 s and 20 dB SNR: the source still for 1 s at -40 deg, then on an arc of radius 1.5 m to
    +40 deg in 4 s (20 deg/s, up to ~0.6 sample of TDOA per window). Returns (peaks, truth) per run."""
    block, rate = 0.1, 16000
    path = arc(np.r_[np.full(10, -40.0), np.linspace(-40, 40, 40)], 1.5)
    voice, voice_rate = sf.read(SPEECH, dtype="float64")
    assert voice_rate == rate
    voice = 0.1 * voice / np.max(np.abs(voice))
    runs = []
    for start in (0, 5):
        x = render([path], [voice[start * rate : (start + 5) * rate]], rt60=0.58, snr_db=20.0, rate=rate, block=block)
        runs.append((tdoa_of_signal(x, rate, FRONT_END), truth_of(path)))
    return runs, block


# Measured (this fixture, the defaults, 94 windows per run): paper 36 % and 39 %, kalman 95 % and 91 %
# of the windows within one sample. The front end alone puts its best peak within one sample in 47 %
# and 35 % of the windows, the truth among its 5 peaks in 76 % and 66 %. So the paper's nearest-peak
# tracker does not reach "most windows" on real speech in this room (SPEC section 7 found the same);
# the Kalman filter (beyond the paper), which bridges the windows without the true peak, does.
@pytest.mark.parametrize(("mode", "floor"), [("paper", 0.3), ("kalman", 0.8), ("grid", 0.8)])
def test_reverberant_room_moving_source_tracked_within_one_sample(moving_source_runs, mode, floor) -> None:
    runs, block = moving_source_runs
    fractions = []
    for peaks, truth_blocks in runs:
        init = init_cluster(peaks[:15], InitClusterConfig(sources=1, windows=15))  # the still first second
        assert abs(init.tdoa[0] - truth_blocks[0]) < 0.5 * SAMPLE
        stage = TrackStage(init, [0.0], TrackerConfig(filter=mode, d_x=D_X, l_hat=1.5))
        tracks = [m.record for m in run_stage(stage, [Message("/tdoa/peaks", p.stamp, p) for p in peaks])]
        err = np.abs(np.array([t.tdoa[0] for t in tracks]) - window_truth(tracks, truth_blocks, block))
        fractions.append(float(np.mean(err <= SAMPLE)))
    print(f"{mode}: {', '.join(f'{f:.0%}' for f in fractions)} of {len(tracks)} windows within one sample")
    assert min(fractions) >= floor, fractions


# --- beyond the paper: weak peaks refused, the motion-consistency test -----------------------------------


def _scored(i: int, taus: list[float], scores: list[float]) -> TdoaPeaks:
    return TdoaPeaks(stamp=(i + 1) * HOP_NS, tdoa=taus, score=scores, a=A, energy=1e-3)


def _jump_stream(n: int, before: float, after: float, at: int, seed: int = 0) -> tuple[np.ndarray, list[TdoaPeaks]]:
    """One source at `before` samples that jumps to `after` at window `at` (faster than any gate):
    its peak scores 0.8, two spurious peaks score 0.2, an artefact at 0 scores 0.9 (a fan)."""
    rng = np.random.default_rng(seed)
    truth = np.where(np.arange(n) < at, before, after) * SAMPLE
    peaks = []
    for i, t in enumerate(truth):
        taus = [t + rng.normal(0, 0.1 * SAMPLE), 0.0, *rng.uniform(-A, A, 2)]
        peaks.append(_scored(i, taus, [0.8, 0.9, 0.2, 0.2]))
    return truth, peaks


def test_min_score_refuses_weak_peaks_and_predicts_instead() -> None:
    # the only peak inside the gate is weak: the paper takes it, min_score keeps the prediction
    peaks = [_scored(i, [3.5 * SAMPLE, -8 * SAMPLE], [0.2, 0.9]) for i in range(5)]
    paper = run(Tracker([3.0 * SAMPLE]), peaks)
    strict = run(Tracker([3.0 * SAMPLE], TrackerConfig(min_score=0.3)), peaks)
    assert all(t.measured[0] for t in paper) and paper[-1].tdoa[0] == pytest.approx(3.5 * SAMPLE)
    assert not any(t.measured[0] for t in strict) and strict[-1].tdoa[0] == pytest.approx(3.0 * SAMPLE)


def test_reacquire_follows_a_source_that_outran_its_gate() -> None:
    n, at = 60, 20
    truth, peaks = _jump_stream(n, 3.0, 9.0, at)
    cfg = TrackerConfig(reacquire_windows=10, reacquire_count=4, widen_rate=0.0)  # no widening: only the test
    tracks = run(Tracker([truth[0]], cfg), peaks)
    paper = run(Tracker([truth[0]], TrackerConfig(widen_rate=0.0)), peaks)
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
    peaks = [_scored(i, [truth + rng.normal(0, 0.1 * SAMPLE), 0.0, truth + 3 * SAMPLE], [0.8, 0.9, 0.8])
             for i in range(40)]  # fmt: skip
    tracker = Tracker([truth], TrackerConfig(reacquire_windows=10, reacquire_count=4))
    tracks = run(tracker, peaks)
    assert tracker.reacquired == 0
    assert within(tracks, np.full((40, 1), truth), 0.5).all()


def test_reacquire_carries_remembered_peaks_by_the_robots_own_turn() -> None:
    """The robot turns fast (0.8 rad/s, 0.7 sample per window) and a still source's peak outruns a
    narrow gate: its peaks line up only once each is carried by equation 21 to the current window."""
    from soundservo.stages.features import tdoa_jacobian

    n, cmd = 40, CmdVel(0.0, 0.8)
    tau = [2.0 * SAMPLE]
    for _ in range(n - 1):
        tau.append(tau[-1] + DT * float(tdoa_jacobian(np.array([tau[-1]]), A, 1.0, 0.1)[0] @ [0.0, 0.8]))
    truth = np.array(tau)
    peaks = [_scored(i, [t], [0.8]) for i, t in enumerate(truth)]
    # the tracker starts 4 samples off, so only the motion-consistency test can bring it onto the source
    cfg = TrackerConfig(gate=0.5, reacquire_windows=8, reacquire_count=5, widen_rate=0.0)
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
        peaks.append(_scored(i, taus, [*rng.uniform(0.3, 1.0, 2), *rng.uniform(0.0, 1.0, 3)]))
    cfg = TrackerConfig(filter="kalman", min_score=0.3, reacquire_windows=10, reacquire_count=4)
    a = run(Tracker([-2.0 * SAMPLE, 9.0 * SAMPLE], cfg), peaks)
    b = run(Tracker([-2.0 * SAMPLE, 9.0 * SAMPLE], cfg), peaks)
    assert a == b
    assert all(t.tdoa[0] < t.tdoa[1] for t in a)


def test_zero_penalty_lets_a_source_beside_the_artefact_go() -> None:
    """A source walking away from tau = 0 past a fan's peak at 0: the nearest peak stays the fan
    until the source is half a gate away; with zero_penalty the source's own peak wins at once, and a
    source alone on the artefact is still measured."""
    n = 30
    truth = np.linspace(0.0, 3.0, n) * SAMPLE  # 0.1 sample per window
    peaks = [_scored(i, [t, 0.0], [0.6, 0.9]) if t > 0.5 * SAMPLE else _scored(i, [0.0], [0.9])
             for i, t in enumerate(truth)]  # fmt: skip
    paper = run(Tracker([0.0], TrackerConfig(gate=2.5)), peaks)
    penalised = run(Tracker([0.0], TrackerConfig(gate=2.5, zero_penalty=0.5)), peaks)
    assert all(t.measured[0] for t in penalised)
    assert within(penalised, truth[:, None], 0.5)[:, 0].all()
    assert not within(paper, truth[:, None], 0.5)[-5:, 0].any()  # still on the fan at 3 samples


def test_gated_windows_pass_through_the_motion_consistency_test() -> None:
    truth, peaks = _jump_stream(30, 3.0, 9.0, 10)
    peaks[12:15] = [_scored(i, [], []) for i in range(12, 15)]  # the tdoa stage's energy gate
    tracks = run(Tracker([truth[0]], TrackerConfig(reacquire_windows=10, reacquire_count=4)), peaks)
    assert not any(t.measured[0] for t in tracks[12:15])
    assert within(tracks, truth[:, None], 0.5)[-5:, 0].all()


# --- beyond the paper: bounded source rates, the grid filter, the source-rate accessor -------------------


def _clutter_stream(truth: np.ndarray, seed: int, presence: float = 0.4, spurious: int = 5) -> list[TdoaPeaks]:
    """A reverberant room's peaks in miniature: the true peak (jitter 0.2 sample) in only `presence` of
    the windows, `spurious` peaks uniform over [-A, A] in every window, all with the same score
    distribution (0.2-0.5, so a score says little), in a random order."""
    rng = np.random.default_rng(seed)
    out = []
    for i, t in enumerate(truth[:, 0]):
        taus = list(rng.uniform(-A, A, spurious))
        if rng.random() < presence:
            taus.append(t + rng.normal(0, 0.2 * SAMPLE))
        taus = [taus[j] for j in rng.permutation(len(taus))]
        out.append(_scored(i, taus, list(rng.uniform(0.2, 0.5, len(taus)))))
    return out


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
        peaks = _clutter_stream(truth, seed)
        grid.append(within(run(Tracker([truth[0, 0]], TrackerConfig(filter="grid")), peaks), truth, 1.0)[:, 0].mean())
        kalman.append(
            within(run(Tracker([truth[0, 0]], TrackerConfig(filter="kalman")), peaks), truth, 1.0)[:, 0].mean()
        )
    assert min(grid) >= 0.75 and np.mean(grid) >= 0.85, grid
    assert min(kalman) < 0.5 and np.mean(kalman) < np.mean(grid) - 0.15, (grid, kalman)


def test_grid_filter_estimates_the_sources_own_rate() -> None:
    """A source whose TDOA moves at a constant 3 samples/s (robot still): source_rate() approaches
    that rate (the cell is 1 sample/s; within 1 sample/s); the paper's tracker reports 0."""
    n, r = 100, 3.0
    truth = ((-6.0 + r * DT * np.arange(n)) * SAMPLE)[:, None]
    peaks = stream(truth, spurious=1, zero=False, echo=None, jitter=0.1, seed=3)
    for mode in ("grid", "kalman"):
        tracker = Tracker([truth[0, 0]], TrackerConfig(filter=mode))
        run(tracker, peaks)
        assert abs(tracker.source_rate()[0] / SAMPLE - r) < 1.0, (mode, tracker.source_rate() / SAMPLE)
        assert not tracker.predicted()[0]
        rate, sigma, predicted = tracker.source_motion()  # what the moving-target term reads
        assert rate[0] == tracker.rate[0] and predicted[0] == 0
        # the spread of the estimate is known and narrower than the prior's one second of acceleration
        assert 0 < sigma[0] < tracker.config.source_accel * SAMPLE, (mode, sigma / SAMPLE)
    paper = Tracker([truth[0, 0]])
    run(paper, peaks)
    assert paper.source_rate()[0] == 0.0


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


def _kicked(config: TrackerConfig, kicks: int = 4) -> Tracker:
    """A still source at 2 samples for 10 windows, then `kicks` spurious peaks, each 2.3 samples ahead
    of the tracker's prediction (inside a 2.5-sample gate): wrong takes in a row."""
    tracker = Tracker([2 * SAMPLE], config)
    run(tracker, [_scored(i, [2 * SAMPLE], [0.9]) for i in range(10)])
    for i in range(kicks):
        ahead = tracker.predict(None, DT, A)[0] + 2.3 * SAMPLE
        tracker.step(_scored(10 + i, [ahead], [0.9]), None, DT)
    return tracker


def test_max_rate_bounds_the_rate_and_rate_decay_is_exponential() -> None:
    """Wrong takes in a row drive the Kalman rate up (one peak at the gate's edge moves it by about
    1.4-2.2 samples/s, measured); max_rate bounds it; with rate_decay T a predicted source's rate
    then decays as exp(-t / T) (closed form)."""
    free = _kicked(TrackerConfig(filter="kalman", gate=2.5))
    assert free.rate[0] / SAMPLE > 5.0
    bounded = _kicked(TrackerConfig(filter="kalman", gate=2.5, max_rate=3.0))
    assert bounded.rate[0] / SAMPLE == pytest.approx(3.0)
    decaying = _kicked(TrackerConfig(filter="kalman", gate=2.5, rate_decay=0.5))
    r0 = decaying.rate[0]
    run(decaying, [_scored(20 + i, [], []) for i in range(10)])
    assert decaying.rate[0] == pytest.approx(r0 * np.exp(-10 * DT / 0.5), rel=1e-9)
    assert decaying.predicted()[0] and not decaying.lost[0]
    assert decaying.source_rate()[0] == decaying.rate[0]


def test_new_fields_refuse_bad_values() -> None:
    with pytest.raises(BadInput, match="max_rate"):
        TrackerConfig(max_rate=-1.0)
    with pytest.raises(BadInput, match="grid_step"):
        TrackerConfig(grid_step=0.0)
    with pytest.raises(BadInput, match="grid_contrast"):
        TrackerConfig(grid_contrast=-1.0)
    bad_values = [{"gate_confidence": 1.0}, {"gate_confidence": -0.1}, {"gate_confidence": np.nan}]
    for bad in [*bad_values, {"confidence_memory": 0}]:
        with pytest.raises(BadInput, match="gate_confidence"):
            TrackerConfig(**bad)


# --- equation 21 driven by the robot's response, not the command (issue 12) -------------------------


def _rates_while_turning(config: _track.TrackerConfig) -> np.ndarray:
    """A still source 1.5 m ahead-left; a Pioneer-like unicycle (50 ms latency, 100 deg/s^2) is
    commanded a turn of 0.5 rad/s then back to 0 (a step each way, as the law does after a jump of
    the track); exact TDOAs. Returns the tracker's own-rate estimate (s/s) at every window."""
    import math

    from soundservo.robot.base import Limits
    from soundservo.robot.unicycle import Accel, Unicycle

    source = np.array([1.2, 0.9])
    robot = Unicycle((0.0, 0.0, 0.0), Limits(0.3, 1.0), Accel(0.3, math.radians(100)), latency=0.05)
    tracker = _track.Tracker([exact_tdoa(source, 0, 0, 0, 0.1)], config)
    cmd, rates = None, []
    for i in range(60):
        odom = robot.advance_to((i + 1) * HOP_NS)
        tau = exact_tdoa(source, odom.x, odom.y, odom.theta, 0.1)
        tracker.step(TdoaPeaks((i + 1) * HOP_NS, [tau], [1.0], A, 1e-3), cmd, DT)
        rates.append(tracker.source_motion()[0][0])
        cmd = robot.command(0.0, 0.5 if 10 <= i < 25 else 0.0, (i + 1) * HOP_NS)
    return np.array(rates)


def test_the_robots_lag_behind_its_command_is_not_read_as_source_motion():
    # the grid filter of the default preset, with the model of the robot (the defaults) and without
    # (the paper's equation 21: the command is the velocity). The source is still: its true own rate is 0.
    modelled = _rates_while_turning(_track.TrackerConfig(ego_latency=0.05, ego_accel_u=0.3, ego_accel_omega=1.745))
    command = _rates_while_turning(_track.TrackerConfig(ego_latency=0.0, ego_accel_u=None, ego_accel_omega=None))
    one = 1.0 / RATE  # s/s: one sample per second
    # measured: 1.61 vs 0.19 samples/s (what is left: l_hat = 1 m in eq. 21 for a source at 1.5 m)
    assert np.max(np.abs(command)) > 1.2 * one  # the ramps read as a source moving, both ways
    assert np.min(command) < -0.8 * one
    assert np.max(np.abs(modelled)) < 0.3 * one  # the modelled response explains them


def test_the_model_of_the_robot_is_its_unicycle():
    # ego_velocity is the mean velocity of a unicycle with that latency and those accelerations: a
    # step to 0.5 rad/s given at t = 0 acts from 50 ms and ramps at 100 deg/s^2 (1.745 rad/s^2)
    tracker = _track.Tracker([0.0], _track.TrackerConfig(ego_latency=0.05, ego_accel_omega=1.745))
    v = [tracker.ego_velocity(CmdVel(0.0, 0.5), 0.1).omega for _ in range(4)]
    # independent: omega(t) = min(1.745 (t - 0.05), 0.5) for t > 0.05, averaged over each 0.1 s
    t = np.linspace(0, 0.4, 400001)
    w = np.clip(1.745 * (t - 0.05), 0.0, 0.5)
    expected = [np.mean(w[(t >= k * 0.1) & (t < (k + 1) * 0.1)]) for k in range(4)]
    assert v == pytest.approx(expected, abs=2e-4)
    # the paper's equation 21 (its preset): the command is the velocity
    assert Tracker([0.0]).ego_velocity(CmdVel(0.1, 0.2), 0.1) == CmdVel(0.1, 0.2)
    assert _track.TrackerConfig().ego_latency == 0.05  # the default models the robot


def test_grid_confidence_gate_ignores_unreliable_windows_only() -> None:
    """With gate_confidence, a window whose confidence (stages.confidence: best score, its margin over
    the second peak, dB over the noise floor) is below it is no evidence: the track is predicted as if
    the window were empty; confident windows are taken as without the gate."""
    from soundservo.stages.confidence import window_confidence

    cfg = TrackerConfig(filter="grid", gate_confidence=0.5)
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
    from tests.stages.test_tdoa import tdoa_delayed_pair

    rng = np.random.default_rng(11)
    n = 120 * 850
    x = 0.1 * rng.standard_normal((n, 2))  # diffuse noise alone between the two spurts
    tau = 3 / 16000
    x[20 * 850 : 50 * 850] += tdoa_delayed_pair(30 * 850, 16000, tau, 15, seed=20)  # a clean spurt
    # then the source and an equal one at -5 samples, both in their own noise: ambiguous windows
    x[70 * 850 : 100 * 850] += tdoa_delayed_pair(30 * 850, 16000, tau, -5, seed=70)
    x[70 * 850 : 100 * 850] += tdoa_delayed_pair(30 * 850, 16000, -5 / 16000, -5, seed=71)
    cfg = TdoaConfig()
    assert round(cfg.gate_floor_window * cfg.rate / cfg.plan().hop) == _track.TrackerConfig().confidence_memory
    ungated = tdoa_of_signal(x, 16000, cfg)
    gated = tdoa_of_signal(x, 16000, dataclasses.replace(cfg, gate_confidence=threshold))
    dropped = sum(u.tdoa.size > 0 and g.tdoa.size == 0 for u, g in zip(ungated, gated, strict=True))
    assert 10 < dropped < len(ungated) - 25  # the gate acted, and kept the clean spurt

    def track(peaks: list[TdoaPeaks], gate: float | None) -> tuple[np.ndarray, np.ndarray]:
        """TDOA (s) and measured flag of each window, the default tracker (the grid filter), one source."""
        tracker, previous, out = _track.Tracker([tau], _track.TrackerConfig(gate_confidence=gate)), None, []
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
    from soundservo.stages.confidence import window_confidence

    each = _track.TrackerConfig(gate_confidence=0.5, gate_per_source=True)
    off = _track.TrackerConfig(gate_confidence=0.5)  # K = 2: no confidence gate
    init = [-3e-4, 3e-4]
    gated, plain, alone = (_track.Tracker(init, c) for c in (each, off, off))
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
        t = _track.Tracker([0.0], _track.TrackerConfig(gate_confidence=0.4, gate_per_source=per_source))
        tracks.append([(s.tdoa[0], s.measured[0]) for s in (t.step(p, None, DT) for p in peaks)])
    assert tracks[0] == tracks[1]
