"""The ARCOS byte layer against the vendor library's packets, real server bytes and brute force."""

from __future__ import annotations

import contextlib
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.robot import arcos
from soundservo.robot.arcos import Command, MalformedPacketError, PacketReceiver, Sip

VENDOR = Path(__file__).parent / "data" / "arcos-packets-from-ariacoda.txt"

# Each label of the vendor file, as a call of our encoder. The test below insists that this table and
# the file list exactly the same labels, so a new vendor line cannot go untested.
ENCODINGS = {
    "SYNC0": lambda: arcos.encode(Command.SYNC0),
    "SYNC1": lambda: arcos.encode(Command.SYNC1),
    "SYNC2": lambda: arcos.encode(Command.SYNC2),
    "OPEN (no arg, p2os)": lambda: arcos.encode(Command.OPEN),
    "OPEN int 1 (ARIA)": lambda: arcos.encode(Command.OPEN, 1),
    "PULSE": lambda: arcos.encode(Command.PULSE),
    "CLOSE (no arg, p2os)": lambda: arcos.encode(Command.CLOSE),
    "CLOSE int 1 (ARIA)": lambda: arcos.encode(Command.CLOSE, 1),
    "ENABLE 1": lambda: arcos.encode(Command.ENABLE, 1),
    "ENABLE 0": lambda: arcos.encode(Command.ENABLE, 0),
    "SONAR 0": lambda: arcos.encode(Command.SONAR, 0),
    "SONAR 1": lambda: arcos.encode(Command.SONAR, 1),
    "CONFIG 1": lambda: arcos.encode(Command.CONFIG, 1),
    "VEL 300": lambda: arcos.encode(Command.VEL, 300),
    "VEL -300": lambda: arcos.encode(Command.VEL, -300),
    "VEL 0": lambda: arcos.encode(Command.VEL, 0),
    "RVEL 15": lambda: arcos.encode(Command.RVEL, 15),
    "RVEL -15": lambda: arcos.encode(Command.RVEL, -15),
    "ROTATE 20": lambda: arcos.encode(Command.ROTATE, 20),
    "HEAD 90": lambda: arcos.encode(Command.HEAD, 90),
    "DHEAD -45": lambda: arcos.encode(Command.DHEAD, -45),
    "SETV 500": lambda: arcos.encode(Command.SETV, 500),
    "SETRV 100": lambda: arcos.encode(Command.SETRV, 100),
    "SETA 300": lambda: arcos.encode(Command.SETA, 300),
    "SETA -500": lambda: arcos.encode(Command.SETA, -500),
    "SETRA 100": lambda: arcos.encode(Command.SETRA, 100),
    "SETRA -100": lambda: arcos.encode(Command.SETRA, -100),
    "MOVE 1000": lambda: arcos.encode(Command.MOVE, 1000),
    "STOP": lambda: arcos.encode(Command.STOP),
    "ESTOP": lambda: arcos.encode(Command.ESTOP),
    "SETO": lambda: arcos.encode(Command.SETO),
    "BUMPSTALL 3": lambda: arcos.encode(Command.BUMPSTALL, 3),
    "VEL2 L=10 R=-10 (units of Vel2Divisor)": lambda: arcos.encode_vel2(10, -10),
    "VEL2 L=-10 R=10": lambda: arcos.encode_vel2(-10, 10),
    "SAY/TTY2 str 'hi'": lambda: arcos.encode(Command.TTY2, "hi"),
    "HOSTBAUD 2 (38400)": lambda: arcos.encode(Command.HOSTBAUD, 2),
    "VEL 32767": lambda: arcos.encode(Command.VEL, 32767),
    "VEL -32767": lambda: arcos.encode(Command.VEL, -32767),
}


def vendor_lines() -> list[tuple[str, bytes]]:
    """(label, bytes) of every line: the label is the first 40 columns, then hex bytes."""
    lines = [line for line in VENDOR.read_text().splitlines() if line.strip()]
    return [(line[:40].strip(), bytes.fromhex(line[40:])) for line in lines]


def test_vendor_file_and_table_list_the_same_commands() -> None:
    labels = [label for label, _ in vendor_lines()]
    assert len(labels) == 38
    assert sorted(labels) == sorted(ENCODINGS)


@pytest.mark.parametrize(("label", "expected"), vendor_lines(), ids=[lbl for lbl, _ in vendor_lines()])
def test_encoder_matches_ariacoda_byte_for_byte(label: str, expected: bytes) -> None:
    assert ENCODINGS[label]() == expected


@pytest.mark.parametrize(("label", "packet"), vendor_lines(), ids=[lbl for lbl, _ in vendor_lines()])
def test_vendor_packets_frame_and_decode(label: str, packet: bytes) -> None:
    rx = PacketReceiver()
    (body,) = rx.feed(packet)
    cmd, arg = arcos.decode_command(body)
    if label.startswith(("VEL ", "RVEL", "SETA", "DHEAD")):
        assert arg == int(label.split()[1])
    assert arcos.encode(cmd, arg) == packet


def test_encoder_refuses_what_the_wire_cannot_carry() -> None:
    with pytest.raises(ValueError, match="32767"):
        arcos.encode(Command.VEL, -32768)
    with pytest.raises(ValueError, match="199"):
        arcos.encode(Command.TTY2, "x" * 200)
    with pytest.raises(ValueError):
        arcos.encode_vel2(128, 0)


# ---------------------------------------------------------------------------------------------- checksum


def _checksum_by_struct(body: bytes) -> int:
    """The reference's definition written differently: big-endian words summed in Python ints."""
    n = len(body) // 2
    total = sum(struct.unpack(f">{n}H", body[: 2 * n])) % 65536
    return total ^ body[-1] if len(body) % 2 else total


@given(st.binary(min_size=1, max_size=300))
def test_checksum_equals_an_independent_word_sum(body: bytes) -> None:
    assert arcos.checksum(body) == _checksum_by_struct(body)


even = st.binary(max_size=120).map(lambda b: b[: len(b) // 2 * 2])


@given(even, even)
def test_checksum_is_additive_over_even_parts(head: bytes, tail: bytes) -> None:
    # Word sums mod 2**16 add (carries dropped, not folded back as in the IP checksum).
    assert arcos.checksum(head + tail) == (arcos.checksum(head) + arcos.checksum(tail)) % 65536


def test_checksum_drops_carries_and_xors_the_odd_byte() -> None:
    assert arcos.checksum(b"\xff\xff\x00\x02") == 0x0001  # 0xFFFF + 0x0002 = 0x10001 -> 0x0001
    assert arcos.checksum(b"\x12\x34\x56") == 0x1234 ^ 0x56  # XORed into the low byte, not added


# Real server bytes from the reference (section 3.5: AMRISim's SYNC2 reply; 3.6: a SIP that AriaCoda's
# receiver accepted; 6.1: a live AMRISim SIP whose 16 elided sonar readings are all "i, 5000 mm").
AMRISIM_SYNC2 = bytes.fromhex(
    "FA FB 1B 02 41 4D 52 49 53 69 6D 00 50 69 6F 6E 65 65 72 00 70 33 64 78 2D 73 68 00 5F 52"
)
ARIA_SIP = bytes.fromhex(
    "FA FB 26 32 E8 03 C8 00 00 04 FA 00 5E 01 7D 00 00 00 00 01 00 00 02 00 DC 05 03 20 03 00 00 00"
    " FF 00 7D 00 00 39 00 9E E5"
)
AMRISIM_SIP = bytes.fromhex(
    "FA FB 56 32 00 00 00 00 00 00 00 00 00 00 82 00 00 00 00 1F 00 00 10"
    + "".join(f" {i:02X} 88 13" for i in range(16))
    + " 00 00 00 FF FF 82 00 00 00 00 00 00 00 00 81 00 E8 2B"
)


def test_real_sync2_reply_decodes_and_reencodes() -> None:
    (body,) = PacketReceiver().feed(AMRISIM_SYNC2)
    reply = arcos.decode_sync2_reply(body)
    assert reply == arcos.Sync2Reply("AMRISim", "Pioneer", "p3dx-sh")
    assert arcos.encode_sync2_reply(reply) == AMRISIM_SYNC2


def test_sip_accepted_by_ariacoda_decodes_as_aria_did() -> None:
    rx = PacketReceiver()
    (body,) = rx.feed(ARIA_SIP)
    sip = arcos.decode_sip(body)
    assert (sip.x, sip.y, sip.theta) == (1000, 200, 1024)
    assert (sip.left_vel, sip.right_vel, sip.battery) == (250, 350, 125)
    assert (sip.stall_bumpers, sip.control, sip.flags, sip.compass) == (0, 0, 1, 0)
    assert sip.sonar == ((0, 1500), (3, 800))
    assert dict(sip.tail) == {"battery_x10": 125, "charge_state": 0, "rot_vel_x10": 57}
    assert sip.motors_enabled and not sip.estop
    assert arcos.encode_sip(sip) == ARIA_SIP
    flipped = ARIA_SIP[:-1] + bytes([ARIA_SIP[-1] ^ 1])  # ARIA rejected this one
    assert rx.feed(flipped) == [] and rx.bad_checksums == 1


def test_live_amrisim_sip_checksum_and_fields() -> None:
    (body,) = PacketReceiver().feed(AMRISIM_SIP)
    sip = arcos.decode_sip(body)
    assert sip.flags == 0x1F and sip.motors_enabled and sip.battery == 130
    assert sip.sonar == tuple((i, 5000) for i in range(16))
    assert (sip.digin, sip.digout) == (0xFF, 0xFF)
    assert dict(sip.tail) == {
        "battery_x10": 130,
        "charge_state": 0,
        "rot_vel_x10": 0,
        "fault_flags": 0,
        "lat_vel": 0,
        "temperature": -127,
        "state_of_charge": 0,
    }
    assert arcos.encode_sip(sip) == AMRISIM_SIP


def test_sip_bits() -> None:
    sip = Sip(0, 0, 0, 0, 0, 120, stall_bumpers=0x0100 | 0x0200 | 0x0004, flags=0x20)
    assert sip.right_stall and not sip.left_stall
    assert sip.front_bumpers == 0b1 and sip.rear_bumpers == 0b10
    assert sip.estop and not sip.motors_enabled and sip.rot_vel_x10 is None


# ---------------------------------------------------------------------------------------------- SIP


i16 = st.integers(-32768, 32767)
u8 = st.integers(0, 255)


@st.composite
def sips(draw: st.DrawFn) -> Sip:
    io = draw(st.integers(0, 5))  # how many of the five optional I/O bytes are present
    io_values = [draw(u8) if k < io else None for k in range(5)]
    n_tail = draw(st.integers(0, len(arcos.SIP_TAIL))) if io == 5 else 0
    ranges = {"H": st.integers(0, 65535), "h": i16, "b": st.integers(-128, 127), "B": u8}
    tail = tuple((name, draw(ranges[code])) for name, code in arcos.SIP_TAIL[:n_tail])
    return Sip(
        x=draw(st.integers(0, 0x7FFF)),
        y=draw(st.integers(0, 0x7FFF)),
        theta=draw(i16),
        left_vel=draw(i16),
        right_vel=draw(i16),
        battery=draw(u8),
        stall_bumpers=draw(st.integers(0, 65535)),
        control=draw(i16),
        flags=draw(st.integers(0, 65535)),
        compass=draw(u8),
        sonar=tuple(draw(st.lists(st.tuples(st.integers(0, 31), st.integers(0, 65535)), max_size=16))),
        grip_state=io_values[0],
        anport=io_values[1],
        analog=io_values[2],
        digin=io_values[3],
        digout=io_values[4],
        tail=tail,
        moving=draw(st.booleans()),
    )


@given(sips())
def test_valid_sips_round_trip_through_the_receiver(sip: Sip) -> None:
    (body,) = PacketReceiver().feed(arcos.encode_sip(sip))
    assert arcos.decode_sip(body) == sip


@given(st.binary(max_size=120), st.sampled_from([0x32, 0x33, 0x20, 0x02, 0x00, 0x99]))
def test_decoders_raise_only_their_own_error_on_random_bodies(tail: bytes, kind: int) -> None:
    body = bytes([kind]) + tail
    for decode in (arcos.decode_sip, arcos.decode_config, arcos.decode_sync2_reply, arcos.decode_command):
        with contextlib.suppress(MalformedPacketError):
            decode(body)


# ---------------------------------------------------------------------------------------------- framing


@given(st.binary(max_size=2000), st.lists(st.integers(1, 64), max_size=40))
def test_receiver_never_raises_on_random_bytes(data: bytes, cuts: list[int]) -> None:
    rx = PacketReceiver()
    pos = 0
    for n in [*cuts, len(data)]:
        for body in rx.feed(data[pos : pos + n]):
            assert body  # every body returned has at least its type byte
        pos += n
    assert rx.dropped_bytes <= len(data)


no_header_garbage = st.binary(max_size=40).map(lambda b: b.replace(b"\xfa", b"\x00"))


@given(st.lists(st.tuples(no_header_garbage, st.binary(min_size=1, max_size=60)), max_size=12), st.integers(1, 50))
def test_packets_survive_garbage_between_them_and_any_chunking(items: list[tuple[bytes, bytes]], chunk: int) -> None:
    stream = b"".join(garbage + arcos.frame(body) for garbage, body in items)
    rx = PacketReceiver()
    got = [b for i in range(0, len(stream), chunk) for b in rx.feed(stream[i : i + chunk])]
    assert got == [body for _, body in items]
    assert rx.dropped_bytes == sum(len(g) for g, _ in items)
    assert rx.bad_checksums == 0


def test_a_corrupted_packet_does_not_hide_the_next_one() -> None:
    good = arcos.encode(Command.VEL, 300)
    bad = arcos.frame(bytes([0x20]) + bytes(200))
    bad = bad[:-1] + bytes([bad[-1] ^ 0xFF])  # claims 203 bytes, so it swallows `good` if trusted
    rx = PacketReceiver()
    assert rx.feed(bad[:10]) == []
    assert rx.feed(bad[10:] + good) == [good[3:-2]]
    assert rx.bad_checksums >= 1


def test_a_header_split_across_reads_is_kept() -> None:
    packet = arcos.encode(Command.ENABLE, 1)
    rx = PacketReceiver()
    assert rx.feed(b"\x11\x22" + packet[:1]) == []
    assert rx.feed(packet[1:]) == [packet[3:-2]]
    assert rx.dropped_bytes == 2


# ---------------------------------------------------------------------------------------------- positions


@given(st.integers(-(10**7), 10**7), st.integers(-0x1000, 0x1000))
def test_unwrap15_recovers_any_step_within_4096_units(position: int, step: int) -> None:
    assert arcos.unwrap15(position & 0x7FFF, (position + step) & 0x7FFF) == step


def test_unwrap15_brute_force_over_the_whole_circle() -> None:
    for previous in range(0, 0x8000, 97):
        for step in range(-0x1000, 0x1001, 61):
            assert arcos.unwrap15(previous, (previous + step) % 0x8000) == step


@given(st.floats(-20, 20, allow_nan=False))
def test_heading_units_wrap_to_one_turn(theta: float) -> None:
    units = arcos.heading_units(theta)
    assert -2048 <= units < 2048
    # Half a unit of rounding, plus 4096 units falling 8e-5 rad short of a turn for each turn wrapped.
    error = math.remainder(units * 0.001534 - theta, 2 * math.pi)
    assert error == pytest.approx(0, abs=0.0008 + 4e-5 * abs(theta))


# ---------------------------------------------------------------------------------------------- CONFIGpac


AMRISIM_CONFIG = {
    "type": "Pioneer",
    "subtype": "p3dx-sh",
    "serial_num": "SIM",
    "rot_vel_top": 9999,
    "trans_vel_top": 9999,
    "rot_acc_top": 9999,
    "trans_acc_top": 9999,
    "pwm_max": 400,
    "name": "AMRISim",
    "sip_cycle": 100,
    "watchdog": 2000,
    "rot_vel_max": 150,
    "trans_vel_max": 3000,
    "rot_accel": 100,
    "rot_decel": 100,
    "trans_accel": 300,
    "trans_decel": 300,
    "reset_baud": 2,
    "firmware_version": "S.0",
}


def test_config_layout_reproduces_amrisims_127_byte_packet() -> None:
    # The reference decoded AMRISim's CONFIGpac as 127 bytes ending after PowerbotChargeThreshold:
    # the same values through our layout must give the same length.
    packet = arcos.encode_config(AMRISIM_CONFIG)
    assert len(packet) == 127
    (body,) = PacketReceiver().feed(packet)
    config = arcos.decode_config(body)
    assert {k: config.fields[k] for k in AMRISIM_CONFIG} == AMRISIM_CONFIG
    assert (config.trans_vel_max, config.rot_vel_max) == (3000, 150)
    assert list(config.fields)[-1] == "powerbot_charge_threshold"


def test_config_full_layout_and_truncated_tail() -> None:
    full = arcos.encode_config(
        {**AMRISIM_CONFIG, "bootloader_version": "B1", "gyro_fw_version": -3}, upto="gyro_fw_version"
    )
    (body,) = PacketReceiver().feed(full)
    assert arcos.decode_config(body).fields["gyro_fw_version"] == -3
    # Older firmware ends early: a body that stops at a field boundary decodes to the fields present
    # (AMRISim's stops after PowerbotChargeThreshold); a field cut in half is an error.
    (short,) = PacketReceiver().feed(arcos.encode_config(AMRISIM_CONFIG))
    assert body.startswith(short)
    assert arcos.decode_config(short) == arcos.decode_config(body[: len(short)])
    with pytest.raises(MalformedPacketError, match="gyro_fw_version"):
        arcos.decode_config(body[: len(body) - 1])


def test_a_stray_header_does_not_hold_back_the_packets_behind_it() -> None:
    # FA FB FA claims 250 bytes; the SIP behind it must come out as soon as it is whole, not 250 bytes on.
    sip = arcos.encode_sip(Sip(1, 2, 3, 4, 5, 120))
    rx = PacketReceiver()
    assert rx.feed(b"\xfa\xfb" + sip) == [sip[3:-2]]
    assert rx.dropped_bytes == 2
