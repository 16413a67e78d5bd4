"""The servo stage: sign of the command, self-initialisation, stop, validation, and a closed loop on
synthetic peaks from the exact geometry with a kinematic robot (no acoustics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks
from soundservo.pipeline import preset_config
from soundservo.robot.unicycle import Unicycle
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.stages.track import TrackerConfig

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
