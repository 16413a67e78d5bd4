"""The emulator itself, driven by hand over a raw pyserial link: it must behave as the reference says."""

from __future__ import annotations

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


def test_sips_every_100_ms_and_the_watchdog_halts_motion() -> None:
    with ArcosEmulator(watchdog=0.4) as emu:
        port = serial.serial_for_url(emu.url, timeout=0.02)
        rx = PacketReceiver()
        handshake(port, rx)
        port.write(arcos.encode(Command.OPEN, 1) + arcos.encode(Command.VEL, 200))
        sips = [arcos.decode_sip(b) for b in read_packets(port, rx, 1.0) if b[0] in arcos.SIP_TYPES]
        assert 8 <= len(sips) <= 12
        assert max(s.left_vel for s in sips) > 0  # it moved (accelerating at 0.3 m/s^2)
        # Halted 0.4 s in at 0.12 m/s, it decelerates at 0.3 m/s^2 and stands still by 0.8 s.
        assert emu.watchdog_halts == 1 and emu.velocity[0] == 0.0
        assert sips[-1].left_vel == 0 and sips[-1].right_vel == 0
        port.write(arcos.encode(Command.PULSE))  # communication restored: motion resumes
        time.sleep(0.3)
        assert emu.velocity[0] > 0.05
        port.close()


def test_a_dropped_client_can_be_followed_by_a_new_one() -> None:
    with ArcosEmulator() as emu:
        for _ in range(2):
            port = serial.serial_for_url(emu.url, timeout=0.02)
            assert len(handshake(port, PacketReceiver())) == 3
            port.close()
            time.sleep(0.05)
        assert emu.sessions == 2
