"""The kinematic robots (`--robot sim`, `--robot none`) against closed forms, and `open_robot`."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.errors import BadInput, RunFailure
from soundservo.log.records import CmdVel
from soundservo.robot.base import Limits, Robot, clamp, open_robot
from soundservo.robot.unicycle import Accel, NoRobot, Unicycle

FREE = Accel(math.inf, math.inf)
WIDE = Limits(1.2, math.radians(300))
S = 1_000_000_000


def test_constant_twist_follows_the_exact_circle() -> None:
    u, w, t = 0.3, 0.5, 4.0
    robot = Unicycle((0.0, 0.0, 0.0), WIDE, FREE)
    robot.command(u, w, stamp=0)
    for _ in range(40):  # many steps: the integrator must not drift off the circle
        odom = robot.step(t / 40)
    r = u / w
    assert odom.x == pytest.approx(r * math.sin(w * t), abs=1e-9)
    assert odom.y == pytest.approx(r * (1 - math.cos(w * t)), abs=1e-9)
    assert odom.theta == pytest.approx(w * t, abs=1e-12)
    assert (odom.u, odom.omega, odom.stamp) == (u, w, 4 * S)


def test_positive_omega_turns_left() -> None:
    robot = Unicycle(limits=WIDE, accel=FREE)
    robot.command(0.2, 0.3, 0)
    odom = robot.step(1.0)
    assert odom.theta > 0 and odom.y > 0


def test_acceleration_limit_gives_the_ramp_distance() -> None:
    a, v = 0.3, 0.3  # reaches 0.3 m/s after 1 s, 0.15 m covered during the ramp
    robot = Unicycle((1.0, 2.0, math.pi / 2), WIDE, Accel(a, math.inf))
    robot.command(v, 0.0, 0)
    half = robot.step(0.5)
    assert half.u == pytest.approx(0.15)
    assert half.y - 2.0 == pytest.approx(0.5 * a * 0.5**2, abs=1e-9)
    end = robot.step(1.5)
    assert end.u == pytest.approx(v)
    assert end.y - 2.0 == pytest.approx(v**2 / (2 * a) + v * 1.0, abs=1e-9)
    assert end.x == pytest.approx(1.0, abs=1e-12)


def test_angular_acceleration_limit() -> None:
    robot = Unicycle(limits=WIDE, accel=Accel(math.inf, 1.0))
    robot.command(0.0, 0.5, 0)
    odom = robot.step(2.0)  # 0.5 s ramp (a t^2 / 2 = 0.125 rad), then 1.5 s at 0.5 rad/s
    assert odom.theta == pytest.approx(0.125 + 0.75, abs=1e-9)


def test_latency_delays_the_command() -> None:
    robot = Unicycle(limits=WIDE, accel=FREE, latency=0.1)
    robot.command(0.2, 0.0, 0)
    assert robot.step(0.099).x == 0.0
    assert robot.step(0.101).x == pytest.approx(0.2 * 0.1, abs=1e-9)


def test_command_clamps_and_integrates_on_the_stamp_clock() -> None:
    robot = Unicycle(limits=Limits(0.3, 0.5), accel=FREE, start=10 * S)
    sent = robot.command(0.6, 0.5, 10 * S)
    assert sent == CmdVel(0.3, 0.25)  # both scaled by 1/2
    robot.command(0.6, 0.5, 12 * S)  # the stamp advances the clock: 2 s at (0.3, 0.25)
    odom = robot.odometry()
    assert odom.stamp == 12 * S
    assert odom.theta == pytest.approx(0.5)


def test_runs_are_deterministic() -> None:
    def run() -> list:
        robot = Unicycle(latency=0.03)
        out = []
        for k in range(50):
            robot.command(0.3 * math.sin(k / 7), 0.4 * math.cos(k / 5), k * 80_000_000)
            out.append(robot.odometry())
        return out

    assert run() == run()


def test_estop_stops_at_once_and_refuses_motion() -> None:
    robot = Unicycle(limits=WIDE, accel=FREE)
    robot.command(0.3, 0.0, 0)
    robot.step(1.0)
    robot.estop()
    assert robot.odometry().u == 0.0
    assert robot.command(0.3, 0.0, 2 * S) == CmdVel(0.0, 0.0)
    assert robot.step(1.0).x == pytest.approx(0.3)


def test_close_is_idempotent_and_final() -> None:
    with Unicycle() as robot:
        robot.command(0.1, 0.0, 0)
    robot.close()
    with pytest.raises(RunFailure):
        robot.command(0.1, 0.0, S)


def test_none_robot_records_commands() -> None:
    with NoRobot(Limits(0.3, 0.5)) as robot:
        assert robot.command(1.0, 0.0, 5) == CmdVel(0.3, 0.0)
        assert robot.odometry() is None
    assert robot.commands == [(5, CmdVel(0.3, 0.0)), (5, CmdVel(0.0, 0.0))]


# ---------------------------------------------------------------------------------------------- clamping

velocity = st.floats(-100, 100, allow_nan=False)


@given(velocity, velocity, st.floats(0.01, 2.0), st.floats(0.01, 6.0))
def test_clamp_keeps_the_direction_and_the_limits(u: float, w: float, max_u: float, max_w: float) -> None:
    limits = Limits(max_u, max_w)
    uc, wc = clamp(u, w, limits)
    assert abs(uc) <= max_u and abs(wc) <= max_w
    assert uc * w == pytest.approx(wc * u, abs=1e-9)  # parallel: the cross product vanishes
    assert uc * u >= 0 and wc * w >= 0  # same sense
    if abs(u) <= max_u and abs(w) <= max_w:
        assert (uc, wc) == (u, w)
    else:
        assert abs(uc) == pytest.approx(max_u) or abs(wc) == pytest.approx(max_w)


def test_clamp_turns_nan_into_a_stop() -> None:
    assert clamp(math.nan, 0.1, Limits()) == (0.0, 0.0)
    assert clamp(0.1, math.inf, Limits()) == (0.0, 0.0)


# ---------------------------------------------------------------------------------------------- open_robot


def test_open_robot_sim_and_none_satisfy_the_protocol() -> None:
    with open_robot("sim", latency=0.05, accel=Accel(0.5, 1.0)) as sim, open_robot("none") as none:
        assert isinstance(sim, Robot) and isinstance(none, Robot)
        assert sim.latency == 0.05


@pytest.mark.parametrize("limits", [Limits(1.5, 0.5), Limits(0.3, math.radians(400))])
def test_limits_above_the_pioneers_are_bad_input(limits: Limits) -> None:
    with pytest.raises(BadInput, match="exceed the Pioneer 3-DX"):
        open_robot("sim", limits=limits)


def test_bad_limits_spec_and_options() -> None:
    with pytest.raises(BadInput, match="positive"):
        Limits(0.0, 1.0)
    with pytest.raises(BadInput, match="expected 'sim', 'none'"):
        open_robot("simulator")
    with pytest.raises(BadInput, match="robot 'sim'"):
        open_robot("sim", warp=9)
    with pytest.raises(BadInput, match="latency"):
        open_robot("sim", latency=-1.0)
