"""The emulator itself, driven by hand over a raw pyserial link: it must behave as the reference says."""

from __future__ import annotations

import itertools
import socket
import time

import serial

from soundservo.robot import arcos
from soundservo.robot.arcos import Command, PacketReceiver
from soundservo.robot.emulator import ArcosEmulator


def read_packets(port: serial.SerialBase, rx: PacketReceiver, seconds: float) -> list[bytes]:
    out: list[bytes] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        out += rx.feed(port.read(256))
    return out


def handshake(port: serial.SerialBase, rx: PacketReceiver) -> list[bytes]:
    replies = []
    for step in (Command.SYNC0, Command.SYNC1, Command.SYNC2):
        port.write(arcos.encode(step))
        replies += read_packets(port, rx, 0.1)
    return replies


def test_syncs_are_echoed_and_sync2_names_the_robot() -> None:
    with ArcosEmulator(name="Robbie") as emu:
        port = serial.serial_for_url(emu.url, timeout=0.02)
        rx = PacketReceiver()
        replies = handshake(port, rx)
        assert replies[:2] == [b"\x00", b"\x01"]
        assert arcos.decode_sync2_reply(replies[2]) == arcos.Sync2Reply("Robbie", "Pioneer", "p3dx-sh")
        port.close()


def test_an_out_of_order_sync_gets_no_reply() -> None:
    with ArcosEmulator() as emu:
        port = serial.serial_for_url(emu.url, timeout=0.02)
        rx = PacketReceiver()
        port.write(arcos.encode(Command.SYNC1))
        assert read_packets(port, rx, 0.2) == []
        port.close()


def _sips_until(port: serial.SerialBase, rx: PacketReceiver, done: object, timeout: float = 20.0) -> list:
    """Read SIPs (decoded, with their arrival time) until done(sips) holds; events, not a time budget
    (the timeout only stops a broken emulator from hanging the test)."""
    sips: list = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sips += [(time.monotonic(), arcos.decode_sip(b)) for b in rx.feed(port.read(256)) if b[0] in arcos.SIP_TYPES]
        if done(sips):  # type: ignore[operator]
            return sips
    raise AssertionError(f"no end after {len(sips)} SIPs")


def test_sips_every_100_ms_and_the_watchdog_halts_motion() -> None:
    with ArcosEmulator(watchdog=0.4) as emu:
        port = serial.serial_for_url(emu.url, timeout=0.02)
        rx = PacketReceiver()
        handshake(port, rx)
        port.write(arcos.encode(Command.OPEN, 1) + arcos.encode(Command.VEL, 200))

        def stood_still(sips: list) -> bool:  # it moved, the watchdog halted it, a SIP shows it still
            moved = any(s.left_vel > 0 for _, s in sips)
            still = sips[-1][1].left_vel == 0 == sips[-1][1].right_vel and emu.velocity[0] == 0.0
            return moved and emu.watchdog_halts == 1 and still

        sips = _sips_until(port, rx, stood_still)
        # Nothing was sent after VEL, so only the watchdog stopped it, once; the SIPs never come faster
        # than the server's 100 ms cycle (a loaded machine may make them slower, never faster).
        assert emu.watchdog_halts == 1 and emu.velocity[0] == 0.0
        gaps = sorted(b[0] - a[0] for a, b in itertools.pairwise(sips))
        assert len(sips) >= 5 and gaps[len(gaps) // 2] >= 0.08
        port.write(arcos.encode(Command.PULSE))  # communication restored: motion resumes
        _sips_until(port, rx, lambda s: bool(s) and s[-1][1].left_vel > 0)
        assert emu.velocity[0] > 0.0
        port.close()


def test_a_dropped_client_can_be_followed_by_a_new_one() -> None:
    with ArcosEmulator() as emu:
        for _ in range(2):
            port = serial.serial_for_url(emu.url, timeout=0.02)
            assert len(handshake(port, PacketReceiver())) == 3
            port.close()
            time.sleep(0.05)
        assert emu.sessions == 2


def _open_session(emu: ArcosEmulator) -> tuple[serial.SerialBase, PacketReceiver]:
    port = serial.serial_for_url(emu.url, timeout=0.02)
    rx = PacketReceiver()
    handshake(port, rx)
    port.write(arcos.encode(Command.OPEN, 1))
    return port, rx


def _next_sip(port: serial.SerialBase, rx: PacketReceiver) -> None:
    """Read until a SIP arrives: the server's cycle has just run."""
    while not any(b[0] in arcos.SIP_TYPES for b in rx.feed(port.read(256))):
        pass


def test_input_is_handled_once_per_cycle_in_arrival_order() -> None:
    with ArcosEmulator(sip_period=0.5) as emu:
        port, rx = _open_session(emu)
        _next_sip(port, rx)
        for v in range(1, 6):  # five commands spread inside one cycle
            port.write(arcos.encode(Command.VEL, 10 * v))
            time.sleep(0.02)
        assert emu.wait_for(lambda r: sum(x.name == "VEL" for x in r) == 5, timeout=3)
        vel = [r for r in emu.received() if r.name == "VEL"]
        assert [r.arg for r in vel] == [10, 20, 30, 40, 50]
        assert len({r.handled for r in vel}) == 1  # all at one cycle...
        assert vel[0].handled >= vel[-1].t > vel[0].t  # ...after the last had arrived
        port.close()


def test_a_reset_drops_what_is_queued_and_a_clean_close_does_not() -> None:
    with ArcosEmulator(sip_period=1.0) as emu:
        port, rx = _open_session(emu)
        _next_sip(port, rx)  # a cycle just ran: the next one is a second away
        emu.wait_for(lambda r: r[-1].name == "OPEN")
        port.write(arcos.encode(Command.VEL, 123))
        sock = port._socket
        # data unread in our receive buffer (the next SIP is a second away, so put some there first)
        emu.inject_garbage(b"\x00" * 8)
        while not port.in_waiting:
            time.sleep(0.005)
        sock.close()  # unread data: the kernel sends RST instead of FIN
        assert emu.wait_for(lambda r: emu.resets == 1, timeout=3)
        assert [(p.name or "VEL", p.arg) for p in emu.dropped] == [("VEL", 123)]
        assert "VEL" not in emu.names() and any(p.arg == 123 for p in emu.wire())
        # the same command, then a close with nothing unread: it is handled
        port, rx = _open_session(emu)
        _next_sip(port, rx)
        port.write(arcos.encode(Command.VEL, 77))
        port._socket.shutdown(socket.SHUT_WR)  # FIN; keep reading so nothing stays unread
        assert emu.wait_for(lambda r: ("VEL", 77) in [(x.name, x.arg) for x in r], timeout=3)
        assert emu.resets == 1
        port.close()


def test_on_a_pty_a_closed_client_is_still_handled() -> None:
    with ArcosEmulator(transport="pty", sip_period=1.0) as emu:
        port, rx = _open_session(emu)
        _next_sip(port, rx)
        port.write(arcos.encode(Command.VEL, 55))
        port.flush()
        port.close()  # SIPs unread: a tty has no reset
        assert emu.wait_for(lambda r: ("VEL", 55) in [(x.name, x.arg) for x in r], timeout=3)
        assert emu.dropped == []
