"""The ARCOS driver against the emulator: handshake, commands, odometry, timeouts and shutdown."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time

import pytest

from soundservo.errors import RunFailure
from soundservo.log.records import CmdVel
from soundservo.robot.base import Limits, Robot, open_robot
from soundservo.robot.driver import ArcosRobot
from soundservo.robot.emulator import ArcosEmulator, Received

FAST = {"sync_timeout": 0.5, "retries": 2}
MOTION = ("VEL", "RVEL")


def motion(received: list[Received]) -> list[tuple[str, int]]:
    return [(r.name, r.arg) for r in received if r.name in MOTION]


def test_handshake_order_then_enable_before_any_motion() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        assert isinstance(robot, Robot)
        robot.command(0.1, 0.1, 0)
        assert emu.wait_for(lambda r: r[-1].name == "RVEL")
        names = emu.names()
        assert names[:6] == ["SYNC0", "SYNC1", "SYNC2", "OPEN", "CONFIG", "ENABLE"]
        assert emu.received()[5].arg == 1
        assert names.index("ENABLE") < names.index("VEL")
        assert robot.identity.name == "Emulator" and robot.identity.subclass == "p3dx-sh"


def test_motors_that_start_disabled_are_enabled_before_motion() -> None:
    with ArcosEmulator(motors_enabled=False) as emu, open_robot(emu.url, **FAST) as robot:
        assert robot.status().motors_enabled
        robot.command(0.2, 0.0, 0)
        assert emu.wait_for(lambda r: any(x.name == "VEL" for x in r))
        received = emu.received()
        enable = next(i for i, r in enumerate(received) if r.name == "ENABLE" and r.arg == 1)
        assert enable < min(i for i, r in enumerate(received) if r.name in MOTION)


def test_commands_are_clamped_keeping_direction_and_converted_to_mm_and_degrees() -> None:
    limits = Limits(0.3, math.radians(45))
    with ArcosEmulator() as emu, open_robot(emu.url, limits=limits, command_cycle=0, **FAST) as robot:
        sent = robot.command(0.6, math.radians(30), 0)  # u over its limit by 2: both halve
        assert sent == CmdVel(0.3, math.radians(15))
        robot.command(-0.1, -math.radians(20), 1)
        robot.command(0.05, math.radians(200), 2)  # omega over by 200/45: u shrinks with it
        assert emu.wait_for(lambda r: len(motion(r)) == 6)
        assert motion(emu.received()) == [
            ("VEL", 300),
            ("RVEL", 15),
            ("VEL", -100),
            ("RVEL", -20),
            ("VEL", 11),
            ("RVEL", 45),
        ]


def test_configpac_maxima_tighten_the_limits() -> None:
    with ArcosEmulator(trans_vel_max=200, rot_vel_max=20) as emu, open_robot(emu.url, **FAST) as robot:
        assert robot.limits == Limits(0.2, math.radians(20))
        assert robot.command(1.0, 0.0, 0) == CmdVel(0.2, 0.0)


def _until(condition, timeout: float = 60.0) -> bool:
    """Poll `condition` until it holds (bounded: a guard against a hang, not a timing assertion)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_odometry_follows_the_robot_in_si_units() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        t0 = time.monotonic()

        def drive() -> bool:  # turn left while driving forward, until the robot has turned 0.4 rad
            robot.command(0.3, math.radians(40), round((time.monotonic() - t0) * 1e9))
            return emu.pose[2] > 0.4

        assert _until(drive)
        # moving steadily at the command (the ramps done): the odometry's twist is the robot's, in SI units
        steady = (0.3, math.radians(40))
        assert _until(lambda: drive() and emu.velocity == pytest.approx(steady, abs=1e-6))
        assert _until(lambda: drive() and robot.odometry().u == pytest.approx(0.3, abs=0.002))
        odom = robot.odometry()
        assert odom.omega == pytest.approx(steady[1], abs=0.02)
        assert (odom.frame_id, odom.child_frame_id) == ("odom", "base_link")
        # stopped, the robot stays where it is: the odometry's pose is then the robot's, to its units
        assert _until(lambda: robot.command(0.0, 0.0, 0) is not None and emu.velocity == (0.0, 0.0))
        still = emu.pose
        assert _until(lambda: robot.odometry().u == 0.0 and robot.odometry().stamp > odom.stamp + 200_000_000)
        odom = robot.odometry()
        assert odom.x == pytest.approx(still[0], abs=0.002) and odom.y == pytest.approx(still[1], abs=0.002)
        assert odom.theta == pytest.approx(still[2], abs=math.radians(0.2))
        assert odom.theta > 0.4 and odom.y > 0  # positive omega turned the robot left
        # Stamps count from the first SIP (before the commands): at least the time it took to turn.
        assert odom.stamp >= 0.4 / math.radians(40) * 1e9
        status = robot.status()
        assert status.battery == 13.0 and status.motors_enabled and not status.estop_pressed


def test_command_timeout_stops_within_half_a_second() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        robot.command(0.2, 0.1, 0)
        assert emu.wait_for(lambda r: ("VEL", 0) in motion(r), timeout=2.0)
        received = emu.received()
        last_motion = next(r for r in received if r.name == "VEL" and r.arg == 200)
        stop = next(r for r in received if r.name == "VEL" and r.arg == 0)
        assert 0.45 <= stop.t - last_motion.t <= 0.75
        assert motion(received)[-2:] == [("VEL", 0), ("RVEL", 0)]
        assert robot.counters().timeout_stops == 1
        robot.command(0.1, 0.0, 1)  # the controller came back: motion resumes
        assert emu.wait_for(lambda r: motion(r)[-2:] == [("VEL", 100), ("RVEL", 0)])


def test_pulse_keeps_an_idle_link_alive() -> None:
    with ArcosEmulator(watchdog=0.8) as emu, open_robot(emu.url, **FAST) as robot:
        time.sleep(1.6)
        assert emu.names().count("PULSE") >= 2
        assert emu.watchdog_halts == 0 and robot.lost is None
        assert robot.counters().sips >= 10
        robot.command(0.0, 0.0, 0)


def close_sequence(received: list[Received]) -> list[tuple[str, int | None]]:
    return [(r.name, r.arg) for r in received][-4:]


SHUTDOWN = [("VEL", 0), ("RVEL", 0), ("ENABLE", 0), ("CLOSE", 1)]


def test_close_sends_the_shutdown_sequence_last_and_is_idempotent() -> None:
    with ArcosEmulator() as emu:
        robot = open_robot(emu.url, **FAST)
        for k in range(5):
            robot.command(0.2, 0.2, k)
        robot.close()
        robot.close()
        time.sleep(0.7)  # longer than the command timeout: nothing may follow the CLOSE
        assert close_sequence(emu.received()) == SHUTDOWN
        with pytest.raises(RunFailure, match="closed"):
            robot.command(0.1, 0.0, 9)


def test_an_exception_inside_the_with_block_still_shuts_down() -> None:
    with ArcosEmulator() as emu:
        with pytest.raises(ZeroDivisionError), open_robot(emu.url, **FAST) as robot:
            robot.command(0.3, 0.0, 0)
            _ = 1 / 0
        assert emu.wait_for(lambda r: close_sequence(r) == SHUTDOWN)


def test_close_while_another_thread_commands_sends_nothing_after_close() -> None:
    with ArcosEmulator() as emu:
        robot = open_robot(emu.url, **FAST)
        stop = threading.Event()
        failures: list[Exception] = []

        def spam() -> None:
            k = 0
            while not stop.is_set():
                try:
                    robot.command(0.2, -0.2, k)
                except RunFailure as err:
                    failures.append(err)
                    return
                k += 1

        threads = [threading.Thread(target=spam) for _ in range(2)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(0.3)
        robot.close()
        elapsed = time.monotonic() - t0
        stop.set()
        for t in threads:
            t.join()
        assert emu.wait_for(lambda r: close_sequence(r) == SHUTDOWN)
        time.sleep(0.1)
        assert close_sequence(emu.received()) == SHUTDOWN
        assert len(failures) == 2  # both threads were refused once the robot closed
        # Two writers at once never interleaved bytes: every packet arrived whole.
        assert emu.rx.bad_checksums == 0 and emu.rx.dropped_bytes == 0
        # coalesced: at most one pair per 100 ms cycle, however fast the threads command
        pairs = [r for r in emu.received() if r.name == "VEL" and r.arg != 0]
        assert 2 <= len(pairs) == robot.counters().pairs <= elapsed / 0.1 + 1
        assert robot.counters().commands > 10 * len(pairs)


def test_estop_is_sent_and_later_commands_are_zero() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        robot.command(0.3, 0.0, 0)
        robot.estop()
        assert robot.command(0.3, 0.3, 1) == CmdVel(0.0, 0.0)
        assert emu.wait_for(lambda r: motion(r)[-2:] == [("VEL", 0), ("RVEL", 0)])
        names = emu.names()
        assert names.index("ESTOP") > names.index("VEL")


def test_estop_button_shows_in_status() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        emu.press_estop()
        time.sleep(0.25)
        assert robot.status().estop_pressed


def test_connect_classmethod_and_counters_start_clean() -> None:
    with ArcosEmulator() as emu, ArcosRobot.connect(emu.url, **FAST) as robot:
        counters = robot.counters()
        assert counters.bad_checksums == 0 and counters.dropped_bytes == 0 and counters.sips >= 1


def test_odometry_across_the_15_bit_wrap_and_the_heading_wrap() -> None:
    # XPOS wraps from 32767 mm to 0 after 67 mm; the heading crosses +pi while turning left.
    start = (32.70, -0.5, math.pi - 0.15)
    with ArcosEmulator(pose=start, accel=None) as emu, open_robot(emu.url, **FAST) as robot:
        first = robot.odometry()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            robot.command(-0.3, math.radians(30), 0)  # backwards (x grows: heading ~pi) and left
            time.sleep(0.04)
        robot.command(0.0, 0.0, 1)
        time.sleep(1.2)  # to a standstill (1 s from 0.3 m/s at 0.3 m/s^2), then one more SIP
        last = robot.odometry()
        x, y, theta = emu.pose
        assert x > 32.767  # the raw position did wrap
        assert last.x - first.x == pytest.approx(x - start[0], abs=0.002)
        assert last.y - first.y == pytest.approx(y - start[1], abs=0.002)
        turned = math.remainder(last.theta - first.theta, 2 * math.pi)
        assert turned == pytest.approx(theta - start[2], abs=0.003)
        assert -math.pi < last.theta <= math.pi and theta > math.pi  # reported wrapped


CHILD = """
import sys, time
from soundservo.robot.base import open_robot
with open_robot(sys.argv[1], sync_timeout=0.5) as robot:
    print("ready", flush=True)
    k = 0
    while True:
        robot.command(0.2, 0.1, k)
        k += 1
        time.sleep(0.02)
"""


def test_ctrl_c_in_a_controlling_process_shuts_the_robot_down() -> None:
    with ArcosEmulator() as emu:
        child = subprocess.Popen([sys.executable, "-c", CHILD, emu.url], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            time.sleep(0.2)
            child.send_signal(signal.SIGINT)
            child.wait(timeout=10)
        finally:
            child.kill()
        assert emu.wait_for(lambda r: close_sequence(r) == SHUTDOWN)
        assert child.returncode != 0  # KeyboardInterrupt went through the with block


# ---------------------------------------------------------------------------------------------- pacing


def test_a_burst_is_coalesced_to_the_cycle_and_the_latest_wins() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        t0 = time.monotonic()
        returns = [robot.command(0.001 * k, 0.0, k) for k in range(1, 201)]
        elapsed = time.monotonic() - t0
        # the latest command reaches the robot at the next cycle, whatever came between
        assert emu.wait_for(lambda r: ("VEL", 200) in motion(r), timeout=2.0)
        wire = [a for n, a in motion(emu.received()) if n == "VEL"]
        assert wire[0] == 1 and wire[-1] == 200 and wire == sorted(wire)
        assert len(wire) == robot.counters().pairs <= elapsed / 0.1 + 2  # one pair per 100 ms cycle
        # command() returned what the robot had been sent at that moment: always a pair on the wire
        assert {round(r.u * 1000) for r in returns} <= set(wire) and returns[0] == CmdVel(0.001, 0.0)
        assert robot.counters().commands == 200


def test_sip_pacing_and_stops_that_are_never_held_back() -> None:
    # command_cycle="sip": a pair per SIP; with the SIPs silenced no cycle ever comes, so whatever goes
    # out meanwhile was not held back by the pacing.
    with ArcosEmulator() as emu, open_robot(emu.url, command_cycle="sip", link_timeout=5.0, **FAST) as robot:
        emu.silence()
        time.sleep(0.15)  # any SIP in flight has arrived
        first = robot.command(0.2, 0.0, 0)  # no pair since the last SIP yet: goes now
        assert first == CmdVel(0.2, 0.0)
        assert robot.command(0.1, 0.0, 1) == first  # waits for a SIP: the robot still has 0.2
        assert robot.command(0.0, 0.0, 2) == CmdVel(0.0, 0.0)  # a stop goes at once
        assert emu.wait_for(lambda r: motion(r)[-2:] == [("VEL", 0), ("RVEL", 0)])
        assert ("VEL", 100) not in motion(emu.wire())  # replaced by the stop, never sent
        robot.command(0.15, 0.0, 3)  # pending until a SIP...
        emu.resume()
        assert emu.wait_for(lambda r: motion(r)[-2:] == [("VEL", 150), ("RVEL", 0)])  # ...which came
        emu.silence()
        time.sleep(0.15)
        robot.command(0.25, 0.0, 4)  # moving, then no command: the 0.5 s timeout needs no SIP either
        assert emu.wait_for(lambda r: motion(r)[-2:] == [("VEL", 0), ("RVEL", 0)], timeout=2.0)
        assert robot.counters().timeout_stops == 1


# ---------------------------------------------------------------------------------------------- delivery

BURST_CHILD = """
import sys
from soundservo.robot.base import open_robot
robot = open_robot(sys.argv[1], sync_timeout=0.5)
for k in range(200):
    robot.command(0.2 + 0.001 * (k % 50), 0.1, k)
if sys.argv[2] == "atexit":
    sys.exit(0)  # no close(): the interpreter's exit hook delivers the shutdown
with robot:
    print("ready", flush=True)
    while True:
        robot.command(0.2, 0.1, 0)
"""


def _burst(robot: ArcosRobot) -> None:
    for k in range(200):
        robot.command(0.2 + 0.001 * (k % 50), -0.1, k)


def _exit(path: str, emu: ArcosEmulator) -> None:
    """Connect, send a burst of 200 commands, leave by `path`."""
    if path in ("ctrl-c", "atexit"):
        child = subprocess.Popen([sys.executable, "-c", BURST_CHILD, emu.url, path], stdout=subprocess.PIPE, text=True)
        try:
            if path == "ctrl-c":
                assert child.stdout.readline().strip() == "ready"
                child.send_signal(signal.SIGINT)
            child.wait(timeout=20)
        finally:
            child.kill()
        assert (child.returncode == 0) == (path == "atexit")  # Ctrl-C: KeyboardInterrupt through the with
        return
    robot = open_robot(emu.url, **FAST)
    if path == "close":
        _burst(robot)
        robot.close()
    elif path == "exception":
        with pytest.raises(ZeroDivisionError), robot:
            _burst(robot)
            _ = 1 / 0
    elif path == "lost link":
        _burst(robot)
        emu.silence()
        assert emu.wait_for(lambda r: robot.lost is not None, timeout=3.0)
        robot.close()


@pytest.mark.parametrize("transport", ["tcp", "pty"])
@pytest.mark.parametrize("path", ["close", "exception", "lost link", "ctrl-c", "atexit"])
def test_after_a_burst_every_exit_path_delivers_the_shutdown(transport: str, path: str) -> None:
    """The emulator handles its input every 100 ms and drops what is queued on a TCP reset, as the
    vendor's simulator: the last commands it handled must be VEL 0, RVEL 0, ENABLE 0, CLOSE."""
    with ArcosEmulator(transport=transport) as emu:
        _exit(path, emu)
        assert emu.wait_for(lambda r: close_sequence(r) == SHUTDOWN, timeout=3.0), (emu.names()[-6:], emu.dropped)
        assert emu.dropped == [] and emu.resets == 0
