"""Each injected fault and each bad input gives the driver's documented behaviour."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import pytest
import serial

from soundservo.errors import BadInput, RunFailure
from soundservo.robot import arcos
from soundservo.robot.arcos import Command
from soundservo.robot.base import open_robot
from soundservo.robot.emulator import ArcosEmulator

FAST = {"sync_timeout": 0.3, "retries": 2}


def test_garbage_bytes_are_counted_and_the_link_continues() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        junk = bytes(range(1, 200)).replace(b"\xfa", b"")  # no header byte: every byte is garbage
        emu.inject_garbage(junk)
        emu.inject_garbage(b"\xfa\xfb\x01\xfa\xfb")  # impossible count, then a stray header
        time.sleep(0.35)
        counters = robot.counters()
        assert counters.dropped_bytes >= len(junk) + 3
        sips = counters.sips
        time.sleep(0.3)
        assert robot.counters().sips > sips and robot.lost is None
        robot.command(0.1, 0.0, 0)


def test_bad_checksums_are_dropped_and_counted() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        before = robot.counters()
        emu.corrupt(3)  # the next three SIPs
        time.sleep(0.6)
        after = robot.counters()
        assert after.bad_checksums - before.bad_checksums == 3
        assert after.sips - before.sips >= 1  # the ones after them still arrive
        assert robot.lost is None
        robot.command(0.1, 0.0, 0)


def test_a_silent_link_is_lost_after_a_second_with_the_motors_stopped() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        robot.command(0.2, 0.0, 0)
        emu.silence()
        t0 = time.monotonic()
        while robot.lost is None and time.monotonic() - t0 < 3:
            robot.command(0.2, 0.0, 1)  # a live controller keeps commanding: only SIPs are missing
            time.sleep(0.02)
        assert 0.9 <= time.monotonic() - t0 <= 1.6
        assert "no SIP" in robot.lost
        with pytest.raises(RunFailure, match="link lost: no SIP"):
            robot.command(0.2, 0.0, 2)

        def last_motion(received: list) -> list:
            return [(r.name, r.arg) for r in received if r.name in ("VEL", "RVEL")][-2:]

        assert emu.wait_for(lambda r: last_motion(r) == [("VEL", 0), ("RVEL", 0)], timeout=1.0)
    # close() after the loss still went through its sequence, without raising.


def test_a_dropped_connection_is_a_run_failure() -> None:
    with ArcosEmulator() as emu:
        robot = open_robot(emu.url, **FAST)
        robot.command(0.2, 0.0, 0)
        emu.drop()
        t0 = time.monotonic()
        while robot.lost is None and time.monotonic() - t0 < 2:
            time.sleep(0.01)
        assert "connection dropped" in (robot.lost or "")
        assert time.monotonic() - t0 < 0.5
        with pytest.raises(RunFailure, match="connection dropped"):
            robot.command(0.2, 0.0, 1)
        robot.close()  # never raises, even with the connection gone
        robot.close()


def test_a_controller_reset_packet_loses_the_link() -> None:
    with ArcosEmulator() as emu, open_robot(emu.url, **FAST) as robot:
        emu.inject_garbage(arcos.frame(bytes([0xFF])))
        time.sleep(0.2)
        assert "controller reset" in (robot.lost or "")


def test_motors_that_refuse_to_enable_are_a_run_failure() -> None:
    with ArcosEmulator(refuse_enable=True, motors_enabled=False) as emu:
        with pytest.raises(RunFailure, match="motors not enabled"):
            open_robot(emu.url, enable_timeout=0.3, **FAST)
        # The failed connection still shut down properly.
        assert emu.wait_for(lambda r: [x.name for x in r][-2:] == ["ENABLE", "CLOSE"])


def test_a_server_left_open_is_closed_and_resynced() -> None:
    # A serial robot left open by a client that died (over TCP a new connection is a new session, and
    # CLOSE ends it: AMRISim "Got CLOSE command, closing connection").
    with ArcosEmulator(start_open=True, transport="pty") as emu, open_robot(emu.url, **FAST) as robot:
        names = emu.names()
        assert names[:2] == ["PULSE", "CLOSE"]  # SYNC0 hit an open server: it answered with SIPs
        assert names[2:6] == ["SYNC0", "SYNC1", "SYNC2", "OPEN"]
        robot.command(0.1, 0.0, 0)


def test_a_missing_configpac_keeps_the_user_limits() -> None:
    with ArcosEmulator(send_config=False) as emu, open_robot(emu.url, config_timeout=0.2, **FAST) as robot:
        assert robot.config is None
        assert robot.command(1.0, 0.0, 0).u == pytest.approx(0.3)


# ---------------------------------------------------------------------------------------------- bad inputs


def test_a_device_that_does_not_exist_is_bad_input_naming_it() -> None:
    with pytest.raises(BadInput, match="/dev/ttyNOPE0 does not exist"):
        open_robot("/dev/ttyNOPE0")


def test_a_file_that_is_no_serial_device_is_bad_input(tmp_path) -> None:
    path = tmp_path / "notatty"
    path.write_text("x")
    with pytest.raises(BadInput, match=str(path)):
        open_robot(str(path))


def test_a_malformed_url_is_bad_input() -> None:
    with pytest.raises(BadInput, match="nosuch://"):
        open_robot("nosuch://x")


def test_an_endpoint_that_refuses_is_a_run_failure_after_the_connect_timeout(caplog) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound but not listening: connections are refused
        t0 = time.monotonic()
        with pytest.raises(RunFailure, match=f"127.0.0.1:{port}: cannot connect within 0.5 s"):
            open_robot(f"socket://127.0.0.1:{port}", connect_timeout=0.5)
        assert time.monotonic() - t0 >= 0.5  # it kept trying for the whole timeout
        with pytest.raises(RunFailure, match=f"127.0.0.1:{port}: cannot connect: "):
            open_robot(f"socket://127.0.0.1:{port}", connect_timeout=0)  # 0: one attempt
    waits = [r.getMessage() for r in caplog.records if "waiting up to" in r.getMessage()]
    assert waits == [f"robot socket://127.0.0.1:{port}: connection refused; waiting up to 0.5 s for it to accept "
                     "a connection"]  # fmt: skip


def test_a_robot_that_starts_listening_late_is_connected() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    emu = ArcosEmulator(port=port)
    started = threading.Event()

    def start_late() -> None:
        time.sleep(0.5)  # refused meanwhile
        emu.__enter__()
        started.set()

    threading.Thread(target=start_late).start()
    try:
        with open_robot(f"socket://127.0.0.1:{port}", connect_timeout=20, **FAST) as robot:
            assert started.is_set() and robot.identity.name == "Emulator"
    finally:
        started.wait(20)
        emu.close()


def test_a_port_that_answers_nothing_fails_after_the_retries() -> None:
    with ArcosEmulator(behaviour="mute") as emu:
        t0 = time.monotonic()
        with pytest.raises(RunFailure, match="no ARCOS handshake after 3 tries") as err:
            open_robot(emu.url, sync_timeout=0.2, retries=3)
        elapsed = time.monotonic() - t0
        assert 0.6 <= elapsed <= 1.5
        assert "timeout@9600" in str(err.value)


def test_a_port_that_answers_garbage_fails_naming_the_garbage() -> None:
    with ArcosEmulator(behaviour="garbage") as emu:
        with pytest.raises(RunFailure, match=r"garbage bytes received") as err:
            open_robot(emu.url, sync_timeout=0.2, retries=2)
        assert " 0 garbage" not in str(err.value)


def test_loopback_echoes_the_syncs_but_sends_no_sip() -> None:
    # loop:// echoes SYNC0 and SYNC1 as a controller would, and SYNC2 without names: the handshake
    # passes, and the missing SIPs after OPEN are caught.
    with pytest.raises(RunFailure, match="no SIP"):
        open_robot("loop://", **FAST)


def test_bad_driver_options_are_bad_input() -> None:
    with pytest.raises(BadInput, match="hostbaud"):
        open_robot("loop://", hostbaud=12345)
    with pytest.raises(BadInput, match="retries"):
        open_robot("loop://", retries=0)


# ---------------------------------------------------------------------------------------------- a pty


def test_the_serial_path_over_a_pty_pair() -> None:
    with ArcosEmulator(transport="pty") as emu:
        assert os.path.exists(emu.url) and not emu.url.startswith("socket")
        with open_robot(emu.url, **FAST) as robot:
            assert isinstance(robot._port, serial.Serial)
            assert robot._port.baudrate == 9600
            robot.command(0.2, 0.3, 0)
            time.sleep(0.3)
            assert robot.odometry().u > 0
        assert emu.wait_for(lambda r: [x.name for x in r][-4:] == ["VEL", "RVEL", "ENABLE", "CLOSE"])
        assert emu.names()[:6] == ["SYNC0", "SYNC1", "SYNC2", "OPEN", "CONFIG", "ENABLE"]


def test_hostbaud_switch_over_a_pty() -> None:
    with ArcosEmulator(transport="pty") as emu, open_robot(emu.url, hostbaud=38400, **FAST) as robot:
        hostbaud = [r for r in emu.received() if r.cmd == Command.HOSTBAUD]
        assert [r.arg for r in hostbaud] == [2]
        assert robot._port.baudrate == 38400  # packets kept coming at the new speed: no revert


def test_baud_scan_tries_each_rate_in_turn() -> None:
    with ArcosEmulator(transport="pty", behaviour="mute") as emu:
        with pytest.raises(RunFailure) as err:
            open_robot(emu.url, bauds=(9600, 38400, 115200), sync_timeout=0.1, retries=3)
        assert "timeout@9600, timeout@38400, timeout@115200" in str(err.value)


def test_unknown_driver_option_is_bad_input() -> None:
    with pytest.raises(BadInput, match="warp"):
        open_robot("loop://", warp=9)


class _Interrupted(Exception):
    pass


@pytest.mark.parametrize("transport", ["tcp", "pty"])
@pytest.mark.parametrize("delay", [0.05, 0.3], ids=["before CLOSE", "after CLOSE"])
def test_a_signal_during_close_waits_until_the_shutdown_sequence_is_delivered(transport: str, delay: float) -> None:
    """SIGTERM in the middle of close(), in the pause before CLOSE or while it reads after CLOSE, must
    not cut the sequence: the robot handles VEL 0, RVEL 0, ENABLE 0, CLOSE last, nothing dropped."""

    def handler(signum: int, frame: object) -> None:
        raise _Interrupted

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        with ArcosEmulator(transport=transport) as emu:
            robot = open_robot(emu.url, **FAST)
            for k in range(200):
                robot.command(0.1, 0.2 + 0.001 * k, k)
            # ENABLE 0 goes out first, then a 0.1 s pause, then CLOSE, then the reading
            threading.Timer(delay, os.kill, (os.getpid(), signal.SIGTERM)).start()
            with pytest.raises(_Interrupted):
                robot.close()
                time.sleep(2.0)  # the deferred signal is delivered here at the latest
            assert emu.wait_for(lambda r: r and r[-1].name == "CLOSE", timeout=2.0)
            names = [r.name for r in emu.received()]
            assert names[-4:] == ["VEL", "RVEL", "ENABLE", "CLOSE"]
            assert emu.dropped == []
    finally:
        signal.signal(signal.SIGTERM, previous)
