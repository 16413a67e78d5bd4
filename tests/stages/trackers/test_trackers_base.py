"""What every tracker shares (base.py): equation 21 against the exact geometry, and the model of the robot's
response to its commands (its latency and accelerations) that drives it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soundservo.log.records import CmdVel, TdoaPeaks
from soundservo.robot.base import Limits
from soundservo.robot.unicycle import Accel, Unicycle
from soundservo.stages.track import TrackerConfig as DefaultConfig
from soundservo.stages.trackers import make_tracker
from tests.stages.trackers.streams import (
    DT,
    HOP_NS,
    RATE,
    SAMPLE,
    A,
    Tracker,
    TrackerConfig,
    exact_tdoa,
    peaks_of,
)

# --- the prediction model (paper eq. 21) against the exact geometry ----------------------------------


def predicted_run(source: np.ndarray, cmd: CmdVel, steps: int, l_hat: float, d_x: float = 0.1):
    """Tracker fed only empty windows under a constant command, and the robot integrated exactly.

    Returns the predicted and the exact TDOAs after each step, and the robot poses (x, y, theta)
    before the first and after each step."""
    tracker = Tracker([exact_tdoa(source, 0, 0, 0, d_x)], TrackerConfig(l_hat=l_hat, d_x=d_x))
    poses = [(0.0, 0.0, 0.0)]
    pred = []
    for i in range(steps):
        # The window after the first one sees the command applied during DT (dt of the first is 0).
        pred.append(tracker.step(peaks_of(i, []), cmd, DT if i else 0.0).tdoa[0])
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


# --- equation 21 driven by the robot's response, not the command -------------------------------------


def _rates_while_turning(config: DefaultConfig) -> np.ndarray:
    """A still source 1.5 m ahead-left; a Pioneer-like unicycle (50 ms latency, 100 deg/s^2) is
    commanded a turn of 0.5 rad/s then back to 0 (a step each way, as the law does after a jump of
    the track); exact TDOAs. Returns the tracker's own-rate estimate (s/s) at every window."""
    source = np.array([1.2, 0.9])
    robot = Unicycle((0.0, 0.0, 0.0), Limits(0.3, 1.0), Accel(0.3, math.radians(100)), latency=0.05)
    tracker = make_tracker([exact_tdoa(source, 0, 0, 0, 0.1)], config)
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
    modelled = _rates_while_turning(DefaultConfig(ego_latency=0.05, ego_accel_u=0.3, ego_accel_omega=1.745))
    command = _rates_while_turning(DefaultConfig(ego_latency=0.0, ego_accel_u=None, ego_accel_omega=None))
    one = 1.0 / RATE  # s/s: one sample per second
    # measured: 1.61 vs 0.19 samples/s (what is left: l_hat = 1 m in eq. 21 for a source at 1.5 m)
    assert np.max(np.abs(command)) > 1.2 * one  # the ramps read as a source moving, both ways
    assert np.min(command) < -0.8 * one
    assert np.max(np.abs(modelled)) < 0.3 * one  # the modelled response explains them


def test_the_model_of_the_robot_is_its_unicycle():
    # ego_velocity is the mean velocity of a unicycle with that latency and those accelerations: a
    # step to 0.5 rad/s given at t = 0 acts from 50 ms and ramps at 100 deg/s^2 (1.745 rad/s^2)
    tracker = make_tracker([0.0], DefaultConfig(ego_latency=0.05, ego_accel_omega=1.745))
    v = [tracker.ego_velocity(CmdVel(0.0, 0.5), 0.1).omega for _ in range(4)]
    # independent: omega(t) = min(1.745 (t - 0.05), 0.5) for t > 0.05, averaged over each 0.1 s
    t = np.linspace(0, 0.4, 400001)
    w = np.clip(1.745 * (t - 0.05), 0.0, 0.5)
    expected = [np.mean(w[(t >= k * 0.1) & (t < (k + 1) * 0.1)]) for k in range(4)]
    assert v == pytest.approx(expected, abs=2e-4)
    # the paper's equation 21 (its preset): the command is the velocity
    assert Tracker([0.0]).ego_velocity(CmdVel(0.1, 0.2), 0.1) == CmdVel(0.1, 0.2)
    assert DefaultConfig().ego_latency == 0.05  # the default models the robot
