"""The distance task (issue 17): its Jacobian against finite differences of the simulator's geometry,
and closed loops on exact geometry (no acoustics) through the servo stage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.records import CmdVel, Distance, Message, TdoaInit, TdoaPeaks
from soundservo.log.topics import DISTANCE, PEAKS
from soundservo.model import RobotModel
from soundservo.sim.geometry import bearing, exact_tdoa, mic_midpoint, robot_to_room
from soundservo.stages.approach import (
    PROBE_TURN,
    Approach,
    Phase,
    distance_interaction,
    distance_jacobian,
    probe_verdict,
)
from soundservo.stages.distance import DistanceConfig
from soundservo.stages.servo import ServoConfig, ServoStage

D, C, D_X = 0.31, 343.0, 0.1
A = D / C


def feature(pose: np.ndarray, source: np.ndarray, slope: float = 1.0) -> float:
    """The ideal distance feature (dB): -20 kappa log10 of the exact range from M to the source."""
    return -20.0 * slope * math.log10(float(np.linalg.norm(source - mic_midpoint(pose, D_X))))


def fd_jacobian(pose: np.ndarray, source: np.ndarray, slope: float, eps: float = 1e-6) -> np.ndarray:
    """(ds/du, ds/domega) by central differences along the unicycle's pose velocities."""
    th = pose[2]
    out = []
    for v in (np.array([math.cos(th), math.sin(th), 0.0]), np.array([0.0, 0.0, 1.0])):
        out.append((feature(pose + eps * v, source, slope) - feature(pose - eps * v, source, slope)) / (2 * eps))
    return np.array(out)


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-2, 2), y=st.floats(-2, 2), th=st.floats(-math.pi, math.pi),
    beta=st.floats(-1.45, 1.45), ell=st.floats(0.3, 4.0), slope=st.floats(0.3, 2.0),
)  # fmt: skip
def test_jacobian_matches_finite_differences_of_the_geometry(x, y, th, beta, ell, slope):
    pose = np.array([x, y, th])
    m = mic_midpoint(pose, D_X)
    source = m + ell * np.array([math.cos(th + beta), math.sin(th + beta)])
    tau = A * math.sin(float(bearing(pose, source, D_X)))  # the bearing as the far-field model sees it
    J = distance_jacobian(tau, A, ell, D_X, slope)[0]
    np.testing.assert_allclose(J, fd_jacobian(pose, source, slope), rtol=1e-5, atol=1e-7)


def test_interaction_matrix_signs_and_turn_invariance():
    L = distance_interaction(0.0, A, 2.0)[0]
    assert L[0] > 0  # driving toward a source straight ahead raises the feature (closer)
    assert L[1] == 0 and L[2] == 0  # sideways and turning do not change the range there
    assert distance_interaction(A / 2, A, 2.0)[0][1] > 0  # a source on the left: moving left approaches it
    # 20 / ln 10 dB per unit of ln l: at 2 m, 1 m/s toward the source is 4.34 dB/s
    assert L[0] == pytest.approx(20 / math.log(10) / 2.0)


def _loop(start: tuple[float, float, float], source: np.ndarray, goal: float, seconds: float = 40.0,
          cfg: DistanceConfig | None = None, offset_db: float = 3.0, lag: float = 0.0,
          moving_db: float = 0.0) -> tuple[np.ndarray, ServoStage]:  # fmt: skip
    """The servo stage on exact geometry: one peak at the exact TDOA and the ideal feature per 53 ms window;
    the robot integrates the command exactly (unicycle arcs). Returns the final pose and the stage.

    `lag` (s): the feature passes a first-order low-pass of that time constant (the spectra's average);
    `moving_db`: it reads that much lower while the robot drives (|u| > 0), as a moving pair hears it."""
    dt = 850 / 16000
    pose = np.array(start, dtype=np.float64)
    s_star = -20 * math.log10(goal) + offset_db  # an unknown offset s_0: the goal recording carries it
    cfg = cfg or DistanceConfig(servo=True, desired=s_star)
    tau0 = float(exact_tdoa(pose, source, D_X, D, C))
    init = TdoaInit(0, np.array([tau0]), np.ones(1), np.zeros(1), 0)
    servo = ServoStage(ServoConfig(desired=(0.0,), inputs="omega"), init=init, distance=cfg)
    cmd = CmdVel(0.0, 0.0)
    heard = feature(pose, source) + offset_db
    keep = math.exp(-dt / lag) if lag > 0 else 0.0
    for k in range(1, round(seconds / dt)):
        t = round(k * dt * 1e9)
        now = feature(pose, source) + offset_db - (moving_db if cmd.u != 0 else 0.0)
        heard = keep * heard + (1 - keep) * now
        servo.process(Message(DISTANCE, t, Distance(t, heard, 0.0, 0.0, 0.0)))
        tau = float(exact_tdoa(pose, source, D_X, D, C))
        for m in servo.process(Message(PEAKS, t, TdoaPeaks(t, [tau], [1.0], A))):
            if isinstance(m.record, CmdVel):
                cmd = m.record
        u, w = cmd.u, cmd.omega
        th = pose[2]
        if abs(w) < 1e-9:
            pose += [u * dt * math.cos(th), u * dt * math.sin(th), 0.0]
        else:
            pose += [
                u / w * (math.sin(th + w * dt) - math.sin(th)),
                -u / w * (math.cos(th + w * dt) - math.cos(th)),
                w * dt,
            ]
    return pose, servo


# the range (m) that a feature error of `tolerance` dB is at 1 m, for the ideal feature: 20 / ln 10 dB per m
_TOLERANCE_M = DistanceConfig().tolerance / (20 / math.log(10))


@pytest.mark.parametrize("heading_deg", [-30.0, 160.0])  # and -90 (behind) below
def test_closed_loop_on_exact_geometry_reaches_the_goal_distance_facing_the_speaker(heading_deg):
    source = np.array([3.0, 4.2])
    pose, servo = _loop((3.0, 1.2, math.radians(heading_deg)), source, goal=1.0, seconds=30.0)
    ell = float(np.linalg.norm(source - mic_midpoint(pose, D_X)))
    assert abs(ell - 1.0) <= _TOLERANCE_M + 0.005  # held where the feature came within the tolerance
    assert abs(math.degrees(float(bearing(pose, source, D_X)))) < 1.0
    assert servo.approach is not None and servo.approach.active and servo.approach.phase is Phase.HOLD
    assert servo.approach.verdicts == [1]  # one probe, which heard the speaker in front


def test_moving_law_alone_converges_on_the_ideal_feature():
    """hold = 0, probe off: the stacked law of the module doc, continuously."""
    source = np.array([3.0, 4.2])
    cfg = DistanceConfig(servo=True, desired=3.0, hold=0.0, probe=False)
    pose, servo = _loop((3.0, 1.2, math.radians(60.0)), source, goal=1.0, seconds=25.0, cfg=cfg)
    assert float(np.linalg.norm(source - mic_midpoint(pose, D_X))) == pytest.approx(1.0, abs=0.02)
    assert servo.approach is not None and servo.approach.phase is Phase.DRIVE


def test_closed_loop_backs_off_when_too_close():
    source = np.array([3.0, 4.2])
    pose, _ = _loop((3.0, 3.7, math.radians(80)), source, goal=1.5, seconds=20.0)
    assert float(np.linalg.norm(source - mic_midpoint(pose, D_X))) == pytest.approx(1.5, abs=1.5 * _TOLERANCE_M + 0.01)


def test_hold_corrects_a_feature_that_lags_and_reads_low_while_moving():
    """A 1 s lag and 1.5 dB low while driving: the moving law alone overshoots toward the speaker; the
    hold measures the still feature and steps back to within the tolerance."""
    source = np.array([3.0, 4.2])
    start = (3.0, 1.2, math.radians(90.0))

    def final_range(**cfg: float) -> float:
        config = DistanceConfig(servo=True, desired=3.0, **cfg)
        pose, _ = _loop(start, source, goal=1.0, seconds=30.0, cfg=config, lag=1.0, moving_db=1.5)
        return float(np.linalg.norm(source - mic_midpoint(pose, D_X)))

    moving = final_range(hold=0.0)
    held = final_range()
    assert moving < 1.0 - 0.1  # too close: the robot drove on a feature that read it farther than it was
    assert abs(held - 1.0) <= _TOLERANCE_M + 0.01, held


def _tau_change(pose: np.ndarray, source: np.ndarray) -> float:
    """The exact TDOA (s) after the robot turns left in place by PROBE_TURN, minus before."""
    turned = pose + np.array([0.0, 0.0, PROBE_TURN])
    return float(exact_tdoa(turned, source, D_X, D, C) - exact_tdoa(pose, source, D_X, D, C))


@settings(max_examples=60, deadline=None)
@given(ell=st.floats(0.5, 5.0), beta=st.floats(-0.1, 0.1), th=st.floats(-math.pi, math.pi))  # beta: rad
def test_probe_tells_front_behind_and_a_sound_on_the_robot(ell, beta, th):
    """The verdict against the exact near-field geometry: the speaker near straight ahead, near straight
    behind, and a fan carried by the robot (its TDOA turns with it)."""
    pose = np.array([1.0, -2.0, th])
    m = mic_midpoint(pose, D_X)
    ahead = m + ell * np.array([math.cos(th + beta), math.sin(th + beta)])
    behind = m + ell * np.array([math.cos(th + math.pi + beta), math.sin(th + math.pi + beta)])
    assert probe_verdict(_tau_change(pose, ahead), A) == 1
    assert probe_verdict(_tau_change(pose, behind), A) == -1
    fan = robot_to_room(pose, np.array([-0.1, 0.0]))
    turned = pose + np.array([0.0, 0.0, PROBE_TURN])
    fan_change = float(exact_tdoa(turned, robot_to_room(turned, [-0.1, 0.0]), D_X, D, C)
                       - exact_tdoa(pose, fan, D_X, D, C))  # fmt: skip
    assert probe_verdict(fan_change, A) == 0


def test_speaker_straight_behind_is_found_by_the_probe():
    """tau = 0 from the start with the speaker behind: without the probe the robot drives away."""
    source = np.array([3.0, 4.2])
    start = (3.0, 1.2, math.radians(-90.0))  # the speaker exactly behind
    pose, servo = _loop(start, source, goal=1.0, seconds=35.0)
    assert float(np.linalg.norm(source - mic_midpoint(pose, D_X))) == pytest.approx(1.0, abs=_TOLERANCE_M + 0.005)
    assert servo.approach is not None and servo.approach.verdicts == [-1, 1]
    cfg = DistanceConfig(servo=True, desired=3.0, probe=False)
    pose, _ = _loop(start, source, goal=1.0, seconds=10.0, cfg=cfg)
    assert float(np.linalg.norm(source - mic_midpoint(pose, D_X))) > 4.0


def test_robot_only_turns_until_it_faces_the_speaker():
    law = Approach(DistanceConfig(servo=True, desired=0.0, gate=5e-5, probe=False))
    law.observe(Distance(0, -10.0, 0, 0, 0))
    robot = RobotModel()
    from soundservo.stages.control import PaperGain, Task
    from soundservo.stages.features import TdoaFeature

    def cmd(tau: float) -> CmdVel:
        task = Task(((TdoaFeature(tau, A), TdoaFeature(0.0, A)),), gain=PaperGain(), inputs=None)
        return law.command(task.step(robot), tau, A, robot, task.limits)  # type: ignore[arg-type]

    far = cmd(4e-4)
    assert far.u == 0.0 and far.omega > 0  # source on the left: turn left, do not drive
    near = cmd(1e-5)
    assert near.u > 0  # faced: the distance row drives toward the (too far) speaker
    assert cmd(8e-5).u > 0  # hysteresis: it stays on up to twice the gate
    assert cmd(1.2e-4).u == 0.0


def test_switch_off_leaves_the_servo_as_it_was():
    """distance.servo = false (the paper preset): the stage ignores /distance, commands are unchanged."""
    rng = np.random.default_rng(0)
    init = TdoaInit(0, np.array([2e-4]), np.ones(1), np.zeros(1), 0)
    a = ServoStage(ServoConfig(desired=(0.0,)), init=init)
    b = ServoStage(ServoConfig(desired=(0.0,)), init=init, distance=DistanceConfig(servo=False))
    assert b.approach is None and DISTANCE not in b.topics
    for k in range(1, 60):
        t = k * 53_125_000
        peaks = Message(PEAKS, t, TdoaPeaks(t, [2e-4 * (1 - k / 60) + rng.normal(0, 5e-6)], [1.0], A))
        assert b.process(Message(DISTANCE, t, Distance(t, 1.0, 1.0, 0, 0))) == []
        assert [m.record for m in a.process(peaks)] == [m.record for m in b.process(peaks)]


def test_a_distance_task_needs_its_goal():
    with pytest.raises(ValueError, match="desired"):
        ServoStage(ServoConfig(desired=(0.0,)), distance=DistanceConfig(servo=True))
