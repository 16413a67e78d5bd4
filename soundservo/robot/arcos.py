"""The ARCOS / P2OS client-server protocol of the Pioneer 3-DX, at the byte level.

Pure functions and values, no I/O: packet framing and checksum, client command encoding, the
server's standard SIP (0x32/0x33), the SYNC2 reply and the CONFIGpac (0x20), and a receiver state
machine that cuts a byte stream into packets. The server-side encoders (`encode_sip`,
`encode_config`, `encode_sync2_reply`) exist for the emulator in the tests and for round-trips.

Wire format (reference `arcos-protocol.md` section 2)::

    FA FB COUNT BODY... CHK_HI CHK_LO        COUNT = len(BODY) + 2, BODY[0] = command or packet type

Multi-byte data fields are little-endian; the checksum alone is big-endian. Integer arguments are
sign-magnitude (0x3B positive, 0x1B negative), strings are length-prefixed and NUL-terminated.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum

from soundservo.errors import SoundservoError

__all__ = [
    "ARG_INT",
    "ARG_NINT",
    "ARG_STR",
    "CONFIG_LAYOUT",
    "HEADER",
    "MAX_INT_ARG",
    "ROBOT_PARAMS",
    "Command",
    "ConfigPac",
    "MalformedPacketError",
    "PacketReceiver",
    "PacketType",
    "RobotParams",
    "Sip",
    "Sync2Reply",
    "checksum",
    "decode_command",
    "decode_config",
    "decode_sip",
    "decode_sync2_reply",
    "encode",
    "encode_config",
    "encode_sip",
    "encode_sync2_reply",
    "encode_vel2",
    "frame",
    "heading_units",
    "unwrap15",
]

HEADER = b"\xfa\xfb"
ARG_INT = 0x3B  # positive integer argument follows
ARG_NINT = 0x1B  # negative integer: its magnitude follows
ARG_STR = 0x2B  # length-prefixed, NUL-terminated string follows
MAX_INT_ARG = 32767  # ARIA's comInt takes a short; -32768 has no sign-magnitude form
_MIN_COUNT = 3  # a body of one byte plus the two checksum bytes
_MAX_STR = 199  # ARIA refuses longer strings


class MalformedPacketError(SoundservoError, ValueError):
    """A packet body that cannot be decoded as the packet type it claims to be."""


class Command(IntEnum):
    """Client command numbers (AriaCoda `ArCommands.h`; reference section 5)."""

    SYNC0 = 0
    PULSE = 0
    SYNC1 = 1
    OPEN = 1
    SYNC2 = 2
    CLOSE = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    CONFIG = 18
    ENCODER = 19
    RVEL = 21
    SETRA = 23
    SONAR = 28
    STOP = 29
    DIGOUT = 30
    VEL2 = 32
    TTY2 = 42
    BUMPSTALL = 44
    HOSTBAUD = 50
    ESTOP = 55


class PacketType(IntEnum):
    """Server packet types (BODY[0] of a server-to-client packet)."""

    SYNC0 = 0x00
    SYNC1 = 0x01
    SYNC2 = 0x02
    CONFIG = 0x20
    SIP_STOPPED = 0x32
    SIP_MOVING = 0x33
    RESET_1 = 0xFE  # the microcontroller reset: the connection is gone
    RESET_2 = 0xFF


SIP_TYPES = frozenset({PacketType.SIP_STOPPED, PacketType.SIP_MOVING})
RESET_TYPES = frozenset({PacketType.RESET_1, PacketType.RESET_2})


# ---------------------------------------------------------------------------------------------- framing


def checksum(body: bytes) -> int:
    """ARCOS checksum of a packet body: sum of big-endian 16-bit words mod 2**16, odd byte XORed.

    Carries are dropped (not one's complement) and a trailing odd byte is XORed into the low byte
    (AriaCoda `ArRobotPacket::calcCheckSum`).
    """
    c = 0
    even = len(body) - len(body) % 2
    for i in range(0, even, 2):
        c = (c + (body[i] << 8 | body[i + 1])) & 0xFFFF
    if len(body) % 2:
        c ^= body[-1]
    return c


def frame(body: bytes) -> bytes:
    """Wrap a body (command or type byte first) into a full packet: header, count, body, checksum."""
    if not 1 <= len(body) <= 255 - 2:
        raise ValueError(f"ARCOS body must be 1..253 bytes, got {len(body)}")
    return HEADER + bytes([len(body) + 2]) + body + checksum(body).to_bytes(2, "big")


def encode(cmd: int, arg: int | str | None = None) -> bytes:
    """Encode a client command packet.

    Args:
        cmd: the command number (`Command`), 0..255.
        arg: None for no argument, an int in [-32767, 32767] (sent sign-magnitude), or an ASCII str
            of at most 199 characters (sent length-prefixed and NUL-terminated, as ARIA's comStr).
    """
    if not 0 <= cmd <= 255:
        raise ValueError(f"command number must be 0..255, got {cmd}")
    if arg is None:
        return frame(bytes([cmd]))
    if isinstance(arg, str):
        text = arg.encode("ascii")
        if len(text) > _MAX_STR:
            raise ValueError(f"string argument longer than {_MAX_STR} characters")
        return frame(bytes([cmd, ARG_STR, len(text)]) + text + b"\x00")
    value = int(arg)
    if abs(value) > MAX_INT_ARG:
        raise ValueError(f"integer argument must be within +-{MAX_INT_ARG}, got {value}")
    kind = ARG_INT if value >= 0 else ARG_NINT
    return frame(bytes([cmd, kind]) + abs(value).to_bytes(2, "little"))


def encode_vel2(left: int, right: int) -> bytes:
    """Encode VEL2: left and right wheel speeds in units of Vel2Divisor (20 mm/s on a P3-DX).

    Reproduces ARIA's packing: the 16-bit word (left << 8 | right) read as a signed short, then sent
    sign-magnitude through comInt (reference section 2.2).
    """
    for v in (left, right):
        if not -128 <= v <= 127:
            raise ValueError(f"VEL2 wheel value must be a signed byte, got {v}")
    word = (left & 0xFF) << 8 | (right & 0xFF)
    signed = word - 0x10000 if word & 0x8000 else word
    if signed == -0x8000:
        raise ValueError("VEL2 left=-128, right=0 has no sign-magnitude form")
    return encode(Command.VEL2, signed)


def decode_command(body: bytes) -> tuple[int, int | str | None]:
    """Decode a client command body into (command number, argument); inverse of `encode`."""
    if not body:
        raise MalformedPacketError("empty command body")
    cmd = body[0]
    if len(body) == 1:
        return cmd, None
    kind = body[1]
    if kind in (ARG_INT, ARG_NINT) and len(body) == 4:
        magnitude = int.from_bytes(body[2:4], "little")
        return cmd, magnitude if kind == ARG_INT else -magnitude
    if kind == ARG_STR and len(body) >= 4 and body[2] == len(body) - 4 and body[-1] == 0:
        return cmd, body[3:-1].decode("ascii", errors="replace")
    raise MalformedPacketError(f"command {cmd}: argument of type {kind:#04x} and {len(body)} bytes")


class PacketReceiver:
    """Cuts a byte stream into checked packet bodies; never raises on any input.

    It hunts for the header FA FB, reads the count, waits for the whole packet and checks its
    checksum. A bad checksum or an impossible count drops only the first header byte and resumes the
    hunt at the next byte, so a real packet hidden behind garbage or inside a corrupted one is not
    lost (ARIA skips the whole claimed length instead); and a header whose claimed length has not
    arrived yet is taken as false as soon as a whole valid packet follows it.

    Attributes:
        packets: valid packets returned so far.
        bad_checksums: candidate packets dropped for a wrong checksum.
        dropped_bytes: bytes discarded while hunting for a header (garbage, or bytes of bad packets).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.packets = 0
        self.bad_checksums = 0
        self.dropped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return the bodies (type byte first) of the packets they complete."""
        self._buf.extend(data)
        bodies: list[bytes] = []
        while True:
            body = self._next()
            if body is None:
                return bodies
            bodies.append(body)

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self.dropped_bytes += n

    def _next(self) -> bytes | None:
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # Keep a trailing 0xFA: it may be the first half of a header split across reads.
                keep = 1 if buf[-1:] == HEADER[:1] else 0
                self._drop(len(buf) - keep)
                return None
            self._drop(start)
            if len(buf) < 3:
                return None
            count = buf[2]
            if count < _MIN_COUNT:
                self._drop(1)
                continue
            if len(buf) < 3 + count:
                # Incomplete. A stray header with a large count would hold back every packet behind
                # it until its claimed length arrived (up to 250 bytes, several SIP periods); if a
                # whole, valid packet already follows it, the header was false.
                later = self._valid_packet_at(1)
                if later is None:
                    return None
                self._drop(later)
                continue
            if self._valid_packet_at(0) == 0:
                body = bytes(buf[3 : 1 + count])
                del buf[: 3 + count]
                self.packets += 1
                return body
            self.bad_checksums += 1
            self._drop(1)

    def _valid_packet_at(self, start: int) -> int | None:
        """Offset of the first complete packet with a good checksum at or after `start`, or None."""
        buf = self._buf
        i = buf.find(HEADER, start)
        while i >= 0:
            if i + 3 <= len(buf):
                count = buf[i + 2]
                end = i + 3 + count
                if (
                    count >= _MIN_COUNT
                    and end <= len(buf)
                    and checksum(bytes(buf[i + 3 : end - 2])) == int.from_bytes(buf[end - 2 : end], "big")
                ):
                    return i
            i = buf.find(HEADER, i + 1)
        return None


# ---------------------------------------------------------------------------------------------- SIP


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Conversion factors of one robot subclass (AriaCoda `params/<subclass>.p`).

    Attributes:
        dist_conv: mm per XPOS/YPOS unit. angle_conv: rad per THPOS unit. vel_conv: mm/s per wheel
        velocity unit. diff_conv: rad/s per mm/s of (R - L)/2. vel2_divisor: mm/s per VEL2 unit.
    """

    dist_conv: float = 1.0
    angle_conv: float = 0.001534
    vel_conv: float = 1.0
    diff_conv: float = 0.0056
    vel2_divisor: float = 20.0


ROBOT_PARAMS: Mapping[str, RobotParams] = {
    "p3dx-sh": RobotParams(),
    "p3dx": RobotParams(dist_conv=0.485),
}


def unwrap15(previous: int, current: int) -> int:
    """Signed change between two 15-bit encoder positions (XPOS/YPOS), in position units.

    Positions wrap at 0x8000; a raw change beyond +-0x1000 is taken as a wrap (as ARIA does), which
    holds as long as the robot moves less than 4096 units (4 m on a P3-DX-SH) between SIPs.
    """
    delta = (current & 0x7FFF) - (previous & 0x7FFF)
    if delta > 0x1000:
        delta -= 0x8000
    elif delta < -0x1000:
        delta += 0x8000
    return delta


@dataclass(frozen=True, slots=True)
class Sip:
    """A standard server information packet, fields in raw units (reference section 6.1).

    Attributes:
        moving: packet type 0x33 (True) or 0x32.
        x, y: 15-bit encoder positions (0..0x7FFF), x DistConvFactor -> mm.
        theta: heading (signed), x AngleConvFactor -> rad, CCW positive.
        left_vel, right_vel: wheel velocities (signed), x VelConvFactor -> mm/s.
        battery: decivolts (125 = 12.5 V).
        stall_bumpers: bit 0 left stall, bit 8 right stall, bits 1-7 and 9-15 bumper banks.
        control: angular servo setpoint (legacy). flags: bit 0 motors enabled, bits 1-4 sonar,
        bit 5 (and 6) e-stop. compass: 2-degree units (0 = none).
        sonar: (index, range in mm) of the readings in this SIP.
        tail: the optional fields present after DIGOUT, by name (battery_x10 dV, charge_state,
        rot_vel_x10 = 0.1 deg/s, fault_flags, lat_vel, temperature degC, state_of_charge %), in order.
        grip_state, anport, analog, digin, digout: optional I/O bytes, None when absent.
    """

    x: int
    y: int
    theta: int
    left_vel: int
    right_vel: int
    battery: int
    stall_bumpers: int = 0
    control: int = 0
    flags: int = 0
    compass: int = 0
    sonar: tuple[tuple[int, int], ...] = ()
    grip_state: int | None = None
    anport: int | None = None
    analog: int | None = None
    digin: int | None = None
    digout: int | None = None
    tail: tuple[tuple[str, int], ...] = ()
    moving: bool = False

    @property
    def motors_enabled(self) -> bool:
        return bool(self.flags & 0x0001)

    @property
    def estop(self) -> bool:
        """E-stop (or STOP button) pressed: FLAGS bit 5 or 6."""
        return bool(self.flags & 0x0060)

    @property
    def left_stall(self) -> bool:
        return bool(self.stall_bumpers & 0x0001)

    @property
    def right_stall(self) -> bool:
        return bool(self.stall_bumpers & 0x0100)

    @property
    def rear_bumpers(self) -> int:
        """Bumper bits 1-7 of the low byte, shifted to bits 0-6 (ARIA: rear bumpers)."""
        return (self.stall_bumpers >> 1) & 0x7F

    @property
    def front_bumpers(self) -> int:
        """Bumper bits 9-15 of the high byte, shifted to bits 0-6 (ARIA: front bumpers)."""
        return (self.stall_bumpers >> 9) & 0x7F

    @property
    def rot_vel_x10(self) -> int | None:
        """ROTVEL (0.1 deg/s), None when the SIP is too short to carry it."""
        return dict(self.tail).get("rot_vel_x10")


# Optional SIP fields after DIGOUT, in wire order: (name, struct code). ARIA parses "if bytes remain".
SIP_TAIL: tuple[tuple[str, str], ...] = (
    ("battery_x10", "H"),
    ("charge_state", "b"),
    ("rot_vel_x10", "h"),
    ("fault_flags", "H"),
    ("lat_vel", "h"),
    ("temperature", "b"),
    ("state_of_charge", "B"),
)
_SIP_HEAD = struct.Struct("<HHhhhBHhHBB")  # x .. sonar count, after the type byte
_SIP_IO = ("grip_state", "anport", "analog", "digin", "digout")


def decode_sip(body: bytes) -> Sip:
    """Decode a standard SIP body (type byte first); raise `MalformedPacketError` if it is not one.

    Every field after the sonar readings is optional, parsed only if bytes remain; unknown trailing
    bytes are ignored (reference section 6.1).
    """
    if not body or body[0] not in SIP_TYPES:
        raise MalformedPacketError(f"not a SIP: type {body[:1].hex() or 'none'}")
    if len(body) < 1 + _SIP_HEAD.size:
        raise MalformedPacketError(f"SIP too short: {len(body)} bytes")
    x, y, th, lv, rv, batt, stall, control, flags, compass, n = _SIP_HEAD.unpack_from(body, 1)
    pos = 1 + _SIP_HEAD.size
    if len(body) < pos + 3 * n:
        raise MalformedPacketError(f"SIP announces {n} sonar readings but has {len(body)} bytes")
    sonar = tuple(
        (body[pos + 3 * k], int.from_bytes(body[pos + 3 * k + 1 : pos + 3 * k + 3], "little")) for k in range(n)
    )
    pos += 3 * n
    io = {name: (body[pos + i] if pos + i < len(body) else None) for i, name in enumerate(_SIP_IO)}
    pos += len(_SIP_IO)
    tail = []
    for name, code in SIP_TAIL:
        size = struct.calcsize(code)
        if pos + size > len(body):
            break
        tail.append((name, struct.unpack_from("<" + code, body, pos)[0]))
        pos += size
    return Sip(
        x & 0x7FFF,
        y & 0x7FFF,
        th,
        lv,
        rv,
        batt,
        stall,
        control,
        flags,
        compass,
        sonar,
        **io,
        tail=tuple(tail),
        moving=body[0] == PacketType.SIP_MOVING,
    )


def encode_sip(sip: Sip) -> bytes:
    """Encode a SIP as a full packet (server side; the emulator's). I/O bytes stop at the first None."""
    body = bytearray([PacketType.SIP_MOVING if sip.moving else PacketType.SIP_STOPPED])
    body += _SIP_HEAD.pack(
        sip.x & 0x7FFF,
        sip.y & 0x7FFF,
        sip.theta,
        sip.left_vel,
        sip.right_vel,
        sip.battery,
        sip.stall_bumpers,
        sip.control,
        sip.flags,
        sip.compass,
        len(sip.sonar),
    )
    for index, rng in sip.sonar:
        body += bytes([index]) + rng.to_bytes(2, "little")
    io = [getattr(sip, name) for name in _SIP_IO]
    for value in io:
        if value is None:
            break
        body.append(value)
    if sip.tail and None in io:
        raise ValueError("SIP tail fields need all five I/O bytes before them")
    codes = dict(SIP_TAIL)
    names = [name for name, _ in SIP_TAIL]
    for i, (name, value) in enumerate(sip.tail):
        if names[i] != name:
            raise ValueError(f"SIP tail field {i} must be {names[i]}, got {name}")
        body += struct.pack("<" + codes[name], value)
    return frame(bytes(body))


# ---------------------------------------------------------------------------------------------- SYNC2


@dataclass(frozen=True, slots=True)
class Sync2Reply:
    """The server's answer to SYNC2: robot name, class ("Pioneer") and subclass ("p3dx-sh")."""

    name: str
    robot_class: str
    subclass: str


def _strings(data: bytes, n: int) -> tuple[list[str], int]:
    """Read n NUL-terminated strings from data; return them and the bytes consumed."""
    out, pos = [], 0
    for _ in range(n):
        end = data.find(b"\x00", pos)
        if end < 0:
            raise MalformedPacketError("unterminated string")
        out.append(data[pos:end].decode("latin-1"))
        pos = end + 1
    return out, pos


def decode_sync2_reply(body: bytes) -> Sync2Reply:
    """Decode the SYNC2 reply body (type 0x02 then three NUL-terminated strings)."""
    if not body or body[0] != PacketType.SYNC2:
        raise MalformedPacketError("not a SYNC2 reply")
    if len(body) == 1:  # a bare echo (lenient servers): no names
        return Sync2Reply("", "", "")
    (name, cls, sub), _ = _strings(body[1:], 3)
    return Sync2Reply(name, cls, sub)


def encode_sync2_reply(reply: Sync2Reply) -> bytes:
    """Encode the SYNC2 reply as a full packet (server side)."""
    text = b"".join(s.encode("latin-1") + b"\x00" for s in (reply.name, reply.robot_class, reply.subclass))
    return frame(bytes([PacketType.SYNC2]) + text)


# ---------------------------------------------------------------------------------------------- CONFIGpac

# CONFIGpac fields in wire order (AriaCoda ArRobotConfigPacketReader; reference section 6.3):
# "s" NUL-terminated string, "B" byte, "H" uint, "h" int, "I" uint4.
CONFIG_LAYOUT: tuple[tuple[str, str], ...] = (
    ("type", "s"),
    ("subtype", "s"),
    ("serial_num", "s"),
    ("four_mots", "B"),
    ("rot_vel_top", "H"),
    ("trans_vel_top", "H"),
    ("rot_acc_top", "H"),
    ("trans_acc_top", "H"),
    ("pwm_max", "H"),
    ("name", "s"),
    ("sip_cycle", "B"),
    ("host_baud", "B"),
    ("aux1_baud", "B"),
    ("has_gripper", "H"),
    ("front_sonar", "H"),
    ("rear_sonar", "B"),
    ("low_battery", "H"),
    ("rev_count", "H"),
    ("watchdog", "H"),
    ("normal_mpacs", "B"),
    ("stall_val", "H"),
    ("stall_count", "H"),
    ("joy_vel", "H"),
    ("joy_rot_vel", "H"),
    ("rot_vel_max", "H"),
    ("trans_vel_max", "H"),
    ("rot_accel", "H"),
    ("rot_decel", "H"),
    ("rot_kp", "H"),
    ("rot_kv", "H"),
    ("rot_ki", "H"),
    ("trans_accel", "H"),
    ("trans_decel", "H"),
    ("trans_kp", "H"),
    ("trans_kv", "H"),
    ("trans_ki", "H"),
    ("front_bumps", "B"),
    ("rear_bumps", "B"),
    ("charger", "B"),
    ("sonar_cycle", "B"),
    ("reset_baud", "B"),
    ("gyro_type", "B"),
    ("drift_factor", "h"),
    ("aux2_baud", "B"),
    ("aux3_baud", "B"),
    ("ticks_mm", "H"),
    ("shutdown_volts", "H"),
    ("firmware_version", "s"),
    ("gyro_cw", "H"),
    ("gyro_ccw", "H"),
    ("kinematics_delay", "B"),
    ("lat_vel_top", "H"),
    ("lat_acc_top", "H"),
    ("lat_vel_max", "H"),
    ("lat_accel", "H"),
    ("lat_decel", "H"),
    ("powerbot_charge_threshold", "H"),
    ("pdb_port", "B"),
    ("gyro_rate_limit", "H"),
    ("high_temp_shutdown", "B"),
    ("power_bits", "H"),
    ("battery_type", "B"),
    ("soc_low", "H"),
    ("soc_shutdown", "H"),
    ("bootloader_version", "s"),
    ("config_flags", "I"),
    ("gyro_fw_version", "h"),
)


@dataclass(frozen=True, slots=True)
class ConfigPac:
    """A CONFIGpac (0x20): the robot's FLASH parameters, in the units of the wire.

    Velocities in mm/s and deg/s, accelerations in mm/s^2 and deg/s^2, sip_cycle and watchdog in ms.
    `fields` holds every field present, by `CONFIG_LAYOUT` name; absent tail fields are missing.
    """

    fields: Mapping[str, int | str] = field(default_factory=dict)

    def get(self, name: str, default: int | str | None = None) -> int | str | None:
        return self.fields.get(name, default)

    @property
    def trans_vel_max(self) -> int | None:
        """Firmware translational velocity maximum (mm/s), None if absent."""
        value = self.fields.get("trans_vel_max")
        return value if isinstance(value, int) else None

    @property
    def rot_vel_max(self) -> int | None:
        """Firmware rotational velocity maximum (deg/s), None if absent."""
        value = self.fields.get("rot_vel_max")
        return value if isinstance(value, int) else None


def decode_config(body: bytes) -> ConfigPac:
    """Decode a CONFIGpac body; stops cleanly where older firmware ends its packet."""
    if not body or body[0] != PacketType.CONFIG:
        raise MalformedPacketError("not a CONFIGpac")
    data, pos, fields = body[1:], 0, {}
    for name, code in CONFIG_LAYOUT:
        if pos >= len(data):
            break
        if code == "s":
            (fields[name],), used = _strings(data[pos:], 1)
            pos += used
            continue
        size = struct.calcsize(code)
        if pos + size > len(data):
            raise MalformedPacketError(f"CONFIGpac truncated inside {name}")
        fields[name] = struct.unpack_from("<" + code, data, pos)[0]
        pos += size
    return ConfigPac(fields)


def encode_config(fields: Mapping[str, int | str], *, upto: str = "powerbot_charge_threshold") -> bytes:
    """Encode a CONFIGpac up to and including field `upto` (AMRISim stops after the default).

    Missing fields are sent as 0 or "".
    """
    body = bytearray([PacketType.CONFIG])
    for name, code in CONFIG_LAYOUT:
        value = fields.get(name, "" if code == "s" else 0)
        if code == "s":
            body += str(value).encode("latin-1") + b"\x00"
        else:
            body += struct.pack("<" + code, int(value))
        if name == upto:
            break
    return frame(bytes(body))


def heading_units(theta: float, params: RobotParams = ROBOT_PARAMS["p3dx-sh"]) -> int:
    """THPOS units for a heading (rad), wrapped to [-2048, 2048) as a 4096-per-turn counter."""
    units = round(theta / params.angle_conv)
    turn = round(2 * math.pi / params.angle_conv)
    return (units + turn // 2) % turn - turn // 2
