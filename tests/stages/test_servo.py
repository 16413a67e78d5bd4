"""The servo stage: sign of the command, self-initialisation, stop, validation, and a closed loop on
synthetic peaks from the exact geometry with a kinematic robot (no acoustics)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks
from soundservo.pipeline import preset_config
from soundservo.robot.base import Limits
from soundservo.robot.unicycle import Accel, Unicycle
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.stages.track import TrackerConfig
from soundservo.stages.trackers.grid import GridConfig

PAPER_TRACKER = preset_config(TrackerConfig, "paper")

A = 0.31 / 343
WINDOW_NS = 53_333_333


def _peaks(t: int, taus, scores=None) -> Message:
    taus = list(taus)
    return Message("/tdoa/peaks", t, TdoaPeaks(t, taus, scores or [1.0 / (i + 1) for i in range(len(taus))], A))


def _exact_tdoa(pose, source, d_x=0.1, d=0.31, c=343.0):
    """Near-field TDOA t_right - t_left, written out here independently of soundservo.sim."""
    x, y, th = pose
    ux, uy = math.cos(th), math.sin(th)
    lx, ly = -uy, ux  # robot's left
    mx, my = x + d_x * ux, y + d_x * uy
    left = (mx + lx * d / 2, my + ly * d / 2)
    right = (mx - lx * d / 2, my - ly * d / 2)
    return (math.dist(source, right) - math.dist(source, left)) / c


def test_source_on_the_left_turns_left():
    stage = ServoStage(ServoConfig(desired=(0.0,)), init=TdoaInit(0, [3e-4], [1.0], [0.0], 40))
    out = stage.process(_peaks(WINDOW_NS, [3e-4, -2e-4]))
    cmd = next(m.record for m in out if m.topic == "/cmd_vel")
    assert cmd.omega > 0 and cmd.u == 0.0  # one source: omega only (paper II-C)
    assert cmd.omega <= math.radians(45) + 1e-12


def test_self_initialises_while_still_then_tracks():
    stage = ServoStage(ServoConfig(desired=(0.0,)))
    cmds, inits = [], []
    rng = np.random.default_rng(0)
    for i in range(1, 51):
        out = stage.process(_peaks(i * WINDOW_NS, [-2.0e-4 + rng.normal(0, 5e-6), *rng.uniform(-A, A, 3)]))
        cmds += [m.record for m in out if m.topic == "/cmd_vel"]
        inits += [m.record for m in out if m.topic == "/tdoa/init"]
    assert len(cmds) == 50
    assert all(c == CmdVel(0.0, 0.0) for c in cmds[:39])  # still during the 40 windows of the first step
    assert len(inits) == 1 and inits[0].tdoa[0] == pytest.approx(-2e-4, abs=2e-5)
    assert cmds[-1].omega < 0  # source on the right: turn right


def test_validation():
    init2 = TdoaInit(0, [-3e-4, 3e-4], [1, 1], [0, 0], 40)
    with pytest.raises(BadInput, match="2 TDOA"):
        ServoStage(ServoConfig(desired=(0.0,)), init=init2)
    stage = ServoStage(ServoConfig(desired=(2 * A,)), init=TdoaInit(0, [1e-4], [1], [0], 40))
    with pytest.raises(BadInput, match=r"outside \[-A, A\]"):
        stage.process(_peaks(WINDOW_NS, [1e-4]))


def _closed_loop(
    source, pose, desired, seconds=20.0, spurious=3, seed=0, stop_error=None, fixed=-0.9 * A, tracker=PAPER_TRACKER
):
    rng = np.random.default_rng(seed)
    robot = Unicycle(pose=pose)
    taus = [_exact_tdoa(pose, s) for s in source]
    order = np.argsort(taus)
    init = TdoaInit(0, np.sort(taus), np.ones(len(taus)), np.zeros(len(taus)), 40)
    stage = ServoStage(ServoConfig(desired=desired, stop_error=stop_error), tracker, init=init)
    for i in range(1, int(seconds / 0.0533)):
        t = i * WINDOW_NS
        odom = robot.advance_to(t)
        true = [_exact_tdoa((odom.x, odom.y, odom.theta), s) for s in source]
        measured = [tau + rng.normal(0, 5e-6) for tau in true if rng.random() > 0.2]  # 20 % dropouts
        peaks = [*measured, *rng.uniform(-A, A, spurious), fixed]  # random spurious peaks and a fixed one (a fan)
        for m in stage.process(_peaks(t, peaks)):
            if m.topic == "/cmd_vel":
                robot.command(m.record.u, m.record.omega, t)
        if stage.done:
            break
    odom = robot.odometry()
    final = np.array([_exact_tdoa((odom.x, odom.y, odom.theta), s) for s in source])[order]
    return final, stage, odom


def test_closed_loop_faces_one_source():
    final, stage, _ = _closed_loop([(1.0, 1.3)], (0.0, 0.0, -0.3), (0.0,))
    assert abs(final[0]) < 0.02 * A  # about 1 deg
    assert not stage.tracker.lost.any()


def test_a_fixed_peak_at_zero_captures_the_paper_tracker_near_a_zero_goal():
    # A documented weakness of the paper's tracker, asserted so that a fix shows up here: with tau* = 0
    # and a fan peak at exactly tau = 0, the nearest-peak tracker locks on the fan once the true TDOA
    # is within its gate, reports a zero error, and the robot stops short of facing the source.
    final, stage, _ = _closed_loop([(1.0, 1.3)], (0.0, 0.0, -0.3), (0.0,), fixed=0.0)
    assert 0.3 / 16000 < abs(final[0]) < 2 / 16000  # short of the goal, inside the gate
    assert abs(stage.last_error[0]) < 0.1 / 16000  # while the tracker believes it is there


def test_the_default_tracker_is_not_captured_by_a_fixed_peak_at_zero():
    # the same scene with the default preset's tracker (Kalman, score floor, motion-consistent
    # re-acquisition): the fan peak never moves with the robot, the source does
    final, _, _ = _closed_loop([(1.0, 1.3)], (0.0, 0.0, -0.3), (0.0,), fixed=0.0, tracker=TrackerConfig())
    assert abs(final[0]) < 0.3 / 16000


def test_closed_loop_two_sources_reaches_desired_tdoas():
    # the paper's experiment b: tau1* = -tau2* with alpha1 = 50 deg (bearing 40 deg), from 3 m away
    sources = [(3.0, 0.8), (3.0, -0.8)]
    tau1 = A * math.sin(math.radians(40.0))
    final, _stage, odom = _closed_loop(sources, (0.0, 0.0, 0.1), (-tau1, tau1), seconds=40.0, spurious=2)
    assert np.allclose(final, [-tau1, tau1], atol=0.05 * A), (final / A, odom)
    assert odom.x > 1.0  # it drove towards the sources' circle


def test_stop_condition_ends_the_run():
    _, stage, _ = _closed_loop([(1.0, 1.3)], (0.0, 0.0, -0.3), (0.0,), stop_error=0.02 * A)
    assert stage.done and stage.windows < 300
    assert stage._cmd == CmdVel(0.0, 0.0)  # the last command stops the robot
    assert np.max(np.abs(stage.last_error)) < 0.02 * A  # and the error was below the threshold


def test_the_integral_term_accumulates_in_the_stage():
    init = TdoaInit(0, [1e-5], [1.0], [0.0], 40)
    plain = ServoStage(ServoConfig(desired=(0.0,)), PAPER_TRACKER, init=init)
    integral = ServoStage(ServoConfig(desired=(0.0,), integral_gain=50.0), PAPER_TRACKER, init=init)
    for i in range(1, 21):
        msg = _peaks(i * WINDOW_NS, [1e-5])  # a small constant error: unsaturated, so the integral runs
        plain.process(msg)
        out = integral.process(msg)
    assert integral._integral is not None
    assert integral._integral[0] == pytest.approx(1e-5 * 19 * WINDOW_NS * 1e-9, rel=0.05)
    cmd = next(m.record for m in out if m.topic == "/cmd_vel")
    plain_cmd = plain._cmd
    assert cmd.omega > plain_cmd.omega > 0  # the integral adds to the turn toward the source


# --- following a moving source (issue 12): the moving-target term, on the exact geometry ------------
#
# A Pioneer-like robot (the scenario files' acceleration limits and 50 ms command latency), exact
# TDOAs every 53 ms with 5 us noise (no acoustics), the Kalman tracker. The source moves on a circle of
# radius 1.5 m around the microphones' start at a constant angular rate, then (optionally) stops.

KALMAN = TrackerConfig(filter="kalman", gate=2.5, min_score=0.35)
LAW_OFF = {"compensation": False, "gain": "paper"}  # the paper's regulator
LAW_ON = {"compensation": True, "gain": "adaptive", "gain_infinity": 1.0}  # the term, and the gain with a floor


def _bearing(pose, source, d_x=0.1):
    """Bearing of the source from the microphones' midpoint (rad, CCW from forward, in (-pi, pi])."""
    x, y, th = pose
    ang = math.atan2(source[1] - y - d_x * math.sin(th), source[0] - x - d_x * math.cos(th)) - th
    return math.atan2(math.sin(ang), math.cos(ang))


def _circling(rate, *, start=0.3, radius=1.5, stop=None, centre=(0.1, 0.0)):
    def position(t):
        ang = start + rate * (min(t, stop) if stop is not None else t)
        return (centre[0] + radius * math.cos(ang), centre[1] + radius * math.sin(ang))

    return position


def _follow(position, seconds, *, l_hat=1.0, silent=(), seed=1, tracker=KALMAN, noise=5e-6, fan=None, **options):
    """Closed loop on a moving source with the term on (LAW_ON, unless `options` say otherwise); returns
    times (s), bearing errors (rad), the stage and the feedforward of each window.
    `silent`: (t0, t1) spans without the source's peak (a lost track). `noise`: std of the source's
    peak (s). `fan`: score of a peak at tau = 0 in every window (a fan on the robot), None = none."""
    rng = np.random.default_rng(seed)
    robot = Unicycle((0.0, 0.0, 0.0), Limits(0.3, math.radians(45)), Accel(0.3, math.radians(100)), latency=0.05)
    tau0 = _exact_tdoa((0.0, 0.0, 0.0), position(0.0))
    config = ServoConfig(desired=(0.0,), l_hat=l_hat, **{**LAW_ON, **options})
    tracker = dataclasses.replace(tracker, l_hat=l_hat)
    stage = ServoStage(config, tracker, init=TdoaInit(0, [tau0], [1.0], [0.0], 40))
    times, errors, feedforward = [], [], []
    for i in range(1, int(seconds / 0.0533)):
        t = i * WINDOW_NS
        odom = robot.advance_to(t)
        pose, source = (odom.x, odom.y, odom.theta), position(t * 1e-9)
        quiet = any(a <= t * 1e-9 < b for a, b in silent)
        peaks = [] if quiet else [_exact_tdoa(pose, source) + rng.normal(0, noise)]
        scores = [1.0] * len(peaks) + [0.1, 0.1]
        peaks = [*peaks, *rng.uniform(-A, A, 2)]
        if fan is not None:
            peaks, scores = [*peaks, 0.0], [*scores, fan]
        for m in stage.process(_peaks(t, peaks, scores)):
            if m.topic == "/cmd_vel":
                robot.command(m.record.u, m.record.omega, t)
        times.append(t * 1e-9)
        errors.append(_bearing(pose, source))
        feedforward.append(stage.last_feedforward)
    return np.array(times), np.array(errors), stage, feedforward


@pytest.mark.parametrize("gain", ["paper", "adaptive"])  # the paper's 5 exp(-4000 x); the default's floor
def test_the_moving_target_term_removes_the_steady_lag(gain):
    circling = _circling(0.3)  # 17 deg/s, 0.45 m/s at 1.5 m: a brisk walk
    t, plain, _, _ = _follow(circling, 20.0, **LAW_OFF)
    _, fed, _, _ = _follow(circling, 20.0, compensation=True, gain=gain)
    steady = t > 10.0
    lag_plain, lag_fed = np.degrees(np.mean(plain[steady])), np.degrees(np.mean(fed[steady]))
    assert lag_plain > 5.0  # the regulator lags behind, on the side the source moves to (left)
    assert abs(lag_fed) < 1.0
    assert np.degrees(np.max(np.abs(fed[steady]))) < 3.0  # and it holds, not only on average


def test_a_source_that_stops_is_not_overshot():
    # paper-a's walk: 0.25 m/s at 1.5 m (9.5 deg/s). At 17 deg/s the robot alone (50 ms latency, one
    # 53 ms window, 100 deg/s^2 to stop) carries it 3 deg past a source that stops: see the notes.
    stops = _circling(0.17, stop=10.0)
    t, err, _, _ = _follow(stops, 20.0)
    after = t > 10.0
    # the source moved left (bearing error > 0 while lagging); an overshoot is an error < 0
    assert np.degrees(-np.min(err[after])) < 5.0
    assert np.degrees(np.max(np.abs(err[t > 14.0]))) < 1.0  # settled within 4 s, no oscillation
    rebound = err[(t > t[after][np.argmin(err[after])]) & (t < 14.0)]
    assert np.degrees(np.max(rebound)) < 1.5  # back from the overshoot without swinging past again


@pytest.mark.parametrize("l_hat", [0.5, 4.5])  # 1/3 and 3 times the true 1.5 m
def test_a_wrong_l_hat_still_converges_and_follows(l_hat):
    t, err, stage, _ = _follow(_circling(0.3, stop=12.0), 20.0, l_hat=l_hat)
    assert abs(np.degrees(np.mean(err[(t > 6.0) & (t < 12.0)]))) < 1.0  # following
    assert np.degrees(np.max(np.abs(err[t > 16.0]))) < 1.0  # and still after the stop
    assert not stage.tracker.lost.any()


def test_a_source_that_passes_behind_is_caught_and_followed():
    # starts behind the robot (bearing 160 deg) and circles at 14 deg/s (hard-behind's speaker)
    t, err, _, _ = _follow(_circling(0.25, start=math.radians(160)), 25.0)
    assert np.degrees(np.max(np.abs(err[t > 12.0]))) < 3.0


def test_the_term_is_faded_out_on_a_track_only_predicted():
    circling = _circling(0.3)
    # hold_when_lost off: the law keeps acting on the predicted track, so only the fade protects it
    t, err, _, ff = _follow(circling, 16.0, silent=[(8.0, 10.0)], hold_when_lost=False, compensation_hold=0.5)
    quiet = [f[0] for f, ti in zip(ff, t, strict=True) if 8.0 + 0.5 <= ti < 10.0 and f is not None]
    moving = [f[0] for f, ti in zip(ff, t, strict=True) if 6.0 <= ti < 8.0]
    assert min(moving) > 0  # acting while measured ...
    assert quiet and all(v == 0.0 for v in quiet)  # ... never on a track predicted for 0.5 s or more
    assert np.degrees(np.max(np.abs(err[t > 13.0]))) < 3.0  # and it catches up once heard again


def test_a_still_source_with_a_noisy_rate_gets_no_feedforward_worth_the_name():
    # a still speaker 1.5 m away, 25 deg to the left; its peak with 25 us noise (0.4 sample: a
    # reverberant room), the robot's fan at tau = 0 in every window, the default (grid) tracker: its
    # rate estimate is noise, and the term must not turn that noise into motion (the final error is
    # what hard-behind judges, with the speaker still).
    still = _circling(0.0, start=math.radians(25))
    grid = TrackerConfig()
    runs = {
        on: _follow(still, 25.0, tracker=grid, noise=25e-6, fan=0.6, seed=3, compensation=on) for on in (False, True)
    }
    t = runs[True][0]
    settled = t > 8.0
    ff = np.array([f[0] for f, ti in zip(runs[True][3], t, strict=True) if ti > 8.0])
    # the term's bearing rate, ff / (dtau/dtheta = A at the front), stays under 1 deg/s on average
    assert np.degrees(np.mean(np.abs(ff)) / A) < 1.0
    err = {on: np.degrees(np.abs(runs[on][1][settled])) for on in runs}
    assert np.max(err[True]) < np.max(err[False]) + 1.0  # no excursion the regulator alone does not make
    assert np.mean(err[True]) < np.mean(err[False]) + 0.3
    assert err[True][-1] < 2.0


def test_two_sources_self_initialise_on_the_voice_heard_in_the_audio():
    """servo's own first step is init-cluster's: with /audio among its inputs it anchors on the voice
    (the synthetic scene of tests/stages/test_harmonic.py), and stops reading /audio once initialised."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_harmonic import scene

    from soundservo.log.records import Audio
    from soundservo.stages.base import run_stage
    from soundservo.stages.init_cluster import InitClusterConfig, InitClusterStage
    from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

    x = scene(seconds=9.0)
    peaks = tdoa_of_signal(x / 32768.0, 16000, TdoaConfig())
    audio = [Message("/audio", round(i * 1e9 / 16000), Audio(round(i * 1e9 / 16000), 16000, x[i : i + 256]))
             for i in range(0, x.shape[0], 256)]  # fmt: skip
    msgs = sorted(audio + [Message("/tdoa/peaks", p.stamp, p) for p in peaks], key=lambda m: m.log_time)
    still = InitClusterConfig(sources=2, turn=0.0)  # 9 s of audio: the still windows, no turn after them
    (reference,) = run_stage(InitClusterStage(still), msgs)
    stage = ServoStage(ServoConfig(desired=(-5e-4, 4e-4)), init_config=still)
    assert "/audio" in stage.topics
    out = [m for msg in msgs if msg.topic in stage.topics for m in stage.process(msg)]
    inits = [m.record for m in out if m.topic == "/tdoa/init"]
    assert len(inits) == 1 and np.array_equal(inits[0].tdoa, reference.record.tdoa)
    assert "/audio" not in stage.topics
    given = ServoStage(ServoConfig(desired=(-5e-4, 4e-4)), init=reference.record)
    assert "/audio" not in given.topics  # an init given: nothing to listen for


def test_two_sources_first_step_turns_in_place_and_gives_the_start_headings_tdoas():
    """The servo's own first step with a turn (init-cluster's `turn`): still for its N windows, then it
    commands the turn in place, reads the heading back from odometry, and its init holds the TDOAs at
    the heading it started at; the robot is back there (within 3 deg) when the tracker starts."""
    from soundservo.stages.init_cluster import InitClusterConfig

    rng = np.random.default_rng(4)
    sources = [(2.0, 1.7), (2.5, -1.2)]
    start = (0.0, 0.0, 0.2)
    robot = Unicycle(pose=start, limits=Limits(0.3, math.radians(45)), accel=Accel(0.5, 2.0), latency=0.03)
    config = InitClusterConfig(sources=2, selection="coactivity", multi_windows=30, turn=20.0)  # the turn's 150 windows
    truth = sorted(_exact_tdoa(start, s) for s in sources)
    stage = ServoStage(ServoConfig(desired=tuple(truth)), TrackerConfig(), init_config=config)
    headings, cmds, inits = [], [], []
    for i in range(1, 190):
        t = i * WINDOW_NS
        odom = robot.advance_to(t)
        headings.append(odom.theta - start[2])
        true = [_exact_tdoa((odom.x, odom.y, odom.theta), s) + rng.normal(0, 5e-6) for s in sources]
        out = stage.process(_peaks(t, [*true, *rng.uniform(-A, A, 3)]))
        for m in out:
            if m.topic == "/cmd_vel":
                robot.command(m.record.u, m.record.omega, t)
                cmds.append(m.record)
            if m.topic == "/tdoa/init":
                inits.append((i, m.record))
        stage.odometry(robot.odometry())
    assert all(c == CmdVel(0.0, 0.0) for c in cmds[:29])  # still for the first step's 30 windows
    turning = cmds[29:179]
    assert all(c.u == 0.0 and 0 < abs(c.omega) <= math.radians(45) for c in turning)
    assert math.degrees(max(headings)) == pytest.approx(20.0, abs=2.0)
    assert math.degrees(min(headings)) == pytest.approx(-20.0, abs=2.0)
    assert abs(math.degrees(headings[179])) < 3.0  # back at the start heading when the first step ends
    ((when, init),) = inits
    assert when == 180 and init.windows == 180
    assert np.allclose(init.tdoa, truth, atol=0.5 / 16000)


class _FastSource:
    """Around the code under test: a tracker whose source moves faster than any bound, known exactly."""

    def __init__(self, tau: float, rate: float) -> None:
        self.k, self.desired, self.tau, self.rate = 1, np.array([0.0]), tau, rate
        self.lost = np.array([False])

    def step(self, peaks, cmd, dt):
        from soundservo.log.records import TdoaTrack

        return TdoaTrack(peaks.stamp, [self.tau], [True], [0.0])

    def source_motion(self):
        return np.array([self.rate]), np.array([0.0]), np.array([0])


@pytest.mark.parametrize("bearing_deg", [5.0, 40.0, -70.0])
def test_the_terms_reach_bound_is_the_tdoa_rate_of_a_turn_at_max_omega(bearing_deg):
    # far away (l = l_hat = 10 m) the exact geometry's dtau/dtheta is the model's J_omega
    ell, reach, omega_max = 10.0, 0.8, math.radians(45)
    b = math.radians(bearing_deg)
    source = (0.1 + ell * math.cos(b), ell * math.sin(b))  # seen from M at (D_x, 0)
    tau = _exact_tdoa((0.0, 0.0, 0.0), source)
    h = 1e-6  # rad: turning in place about the axle
    dtau = (_exact_tdoa((0.0, 0.0, h), source) - _exact_tdoa((0.0, 0.0, -h), source)) / (2 * h)
    config = ServoConfig(desired=(0.0,), l_hat=ell, compensation_reach=reach, compensation_shrink=False)
    stage = ServoStage(config, init=TdoaInit(0, [tau], [1.0], [0.0], 40))
    stage.process(_peaks(WINDOW_NS, [tau]))
    stage.tracker = _FastSource(tau, rate=np.sign(tau) * 1.0)  # 1 s/s: far beyond any bound
    stage.process(_peaks(2 * WINDOW_NS, [tau]))
    assert stage.last_feedforward[0] == pytest.approx(np.sign(tau) * reach * omega_max * abs(dtau), rel=1e-2)
    # without the reach, the fixed bound of 4e-4 s/s
    stage = ServoStage(dataclasses.replace(config, compensation_reach=None), init=TdoaInit(0, [tau], [1.0], [0.0], 40))
    stage.process(_peaks(WINDOW_NS, [tau]))
    stage.tracker = _FastSource(tau, rate=np.sign(tau) * 1.0)
    stage.process(_peaks(2 * WINDOW_NS, [tau]))
    assert stage.last_feedforward[0] == pytest.approx(np.sign(tau) * 4e-4)


def test_the_term_fades_over_compensation_hold():
    # the same silence, the fade stretched to 1.5 s: w_pred = 1 - predicted / hold, then nothing (the
    # grid tracker without rate jumps: it keeps its rate through a silence, where the Kalman filter
    # forgets it once lost and the jumps spread it)
    grid = TrackerConfig(grid=GridConfig(rate_jump=0.0))
    t, _, _, ff = _follow(_circling(0.3), 4.0, silent=[(2.0, 3.9)], hold_when_lost=False, compensation_hold=1.5,
                          tracker=grid)  # fmt: skip
    value = {round(ti - 2.0, 2): f[0] for f, ti in zip(ff, t, strict=True) if f is not None}
    heard = np.mean([v for p, v in value.items() if -0.3 <= p < 0.0])
    assert heard > 0
    for p, v in value.items():
        if 0.1 <= p < 1.1:  # predicted for p s, less one window (the first silent window is predicted once)
            assert v == pytest.approx(heard * (1.0 - (p - 0.053) / 1.5), rel=0.3)
        if 1.6 <= p < 1.85:  # predicted for 1.5 s or more, and still silent
            assert v == 0.0
