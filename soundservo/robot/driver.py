"""The Pioneer 3-DX driver: ARCOS over pyserial, with the safety behaviours of docs/design.md, "Robot".

`ArcosRobot.connect(spec)` opens a serial device (9600 baud by default) or any pyserial URL
(`socket://HOST:8101`), retrying a refused connection for `connect_timeout` (10 s: a robot still
booting, a bridge that comes up late, or a chain whose stages start together), then follows the
reference's connection lifecycle (`arcos-protocol.md` 4.1): SYNC0, SYNC1, SYNC2 with retries and
recovery, OPEN, CONFIG (limits), optional HOSTBAUD, ENABLE.

Three threads share the robot: the caller (`command`, `stop`, `estop`, `close`), a reader that parses
SIPs into odometry, and a writer (the watchdog). One lock serialises every write, so packets never
interleave.

Pacing: the robot reads its input once per cycle (100 ms) and only ever acts on the latest VEL/RVEL,
so commands are coalesced: at most one VEL/RVEL pair goes out per `command_cycle` (0.1 s, or one per
SIP received with "sip"); a command arriving inside a cycle waits for the next one and a newer command
replaces it (the latest wins). `command()` returns the pair the robot has been sent, which is what
`/cmd_vel` logs. Stops (VEL 0, RVEL 0 after motion, `stop()`, the command timeout, ESTOP, a lost link,
`close()`) are never held back.

Safety, and what each failure does:

- command timeout: no `command()` for `command_timeout` (0.5 s) -> the watchdog sends VEL 0, RVEL 0
  (a stalled or killed controller stops the robot); the next `command()` moves it again.
- keep-alive: PULSE whenever nothing was written for `pulse_interval` (0.5 s), well inside the
  firmware's 2 s watchdog.
- link lost: no SIP for `link_timeout` (1 s), a dropped connection, a controller reset packet or a
  failed write -> VEL 0, RVEL 0 are sent (best effort) and every later `command()` raises RunFailure.
- bad checksums and garbage bytes are dropped and counted (`counters()`), never raised.
- `close()` (also `__exit__`, and at interpreter exit): VEL 0, RVEL 0, ENABLE 0, a 0.1 s pause, CLOSE,
  then the SIPs are still read (and discarded) until the peer closes the connection, falls silent for
  0.5 s, or 1 s has passed; only then is the port closed. Closing a TCP socket with unread data in
  its receive buffer sends a reset, and a robot drops what it has queued on a reset: without this
  wait CLOSE, and after a burst the stop itself, never arrived. Idempotent; SIGINT and SIGTERM wait.

Odometry stamps are on one clock: ns since the first SIP (time.monotonic), so they never go back.

Errors of `connect`: a device path that does not exist or cannot be opened, or a malformed URL ->
BadInput naming it; an endpoint that still refuses the connection after `connect_timeout`, or answers
nothing or garbage through `retries` SYNC attempts of `sync_timeout` each, or sends no SIP after OPEN,
or whose motors do not enable -> RunFailure naming it.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import serial

from soundservo.errors import BadInput, RunFailure
from soundservo.log.records import CmdVel, Odometry
from soundservo.robot import arcos
from soundservo.robot.arcos import Command, ConfigPac, PacketType, RobotParams, Sip, Sync2Reply
from soundservo.robot.base import DEFAULT_LIMITS, Limits, RobotContext, check_limits, clamp

__all__ = ["HOSTBAUD_CODES", "ArcosRobot", "LinkCounters", "RobotStatus"]

log = logging.getLogger(__name__)

HOSTBAUD_CODES = {9600: 0, 19200: 1, 38400: 2, 57600: 3, 115200: 4}
_POLL = 0.02  # s: port read timeout, so threads notice a stop request quickly
_WATCHDOG_PERIOD = 0.02  # s
_CLOSE_DELAY = 0.1  # s between ENABLE 0 and CLOSE, as ARIA's disconnect()
_CLOSE_WAIT = 1.0  # s of reading after CLOSE at most (ARIA sleeps 1 s before closing the port)
_CLOSE_QUIET = 0.5  # s without a byte after CLOSE: the peer has stopped its SIPs (5 SIP cycles)
_CONNECT_RETRY = 0.2  # s between two attempts to open a URL that refused
_HOSTBAUD_WAIT = 0.9  # s to wait for a packet at the new baud before reverting (ARIA)


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """Robot state from the latest SIP, in SI units.

    Attributes:
        stamp: receive time of the SIP (ns since the first SIP, see `ArcosRobot.odometry`).
        battery: volts. motors_enabled, estop_pressed: FLAGS bits 0 and 5/6.
        left_stall, right_stall: wheel stall bits. front_bumpers, rear_bumpers: bumper bits (0..6).
        sip: the raw packet.
    """

    stamp: int
    battery: float
    motors_enabled: bool
    estop_pressed: bool
    left_stall: bool
    right_stall: bool
    front_bumpers: int
    rear_bumpers: int
    sip: Sip


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """Link statistics: packets received, what was dropped, what the driver sent by itself.

    commands: command() calls; pairs: VEL/RVEL motion pairs written (at most one per cycle);
    coalesced: commands replaced by a newer one before their cycle came (never sent).
    """

    packets: int
    sips: int
    bad_checksums: int
    dropped_bytes: int
    malformed: int
    other_packets: int
    commands: int
    timeout_stops: int
    pulses: int
    pairs: int = 0
    coalesced: int = 0


def _sign_extend15(raw: int) -> int:
    return raw - 0x8000 if raw & 0x4000 else raw


def _heading_delta(previous: int, current: int, turn: int = 4096) -> int:
    """Change of THPOS (4096 units per turn) taking the shorter way round."""
    return (current - previous + turn // 2) % turn - turn // 2


class _Odometer:
    """Accumulates SIP poses the way ARIA does: unwrapped deltas of the 15-bit raw positions."""

    def __init__(self, params: RobotParams) -> None:
        self.params = params
        self._last: Sip | None = None
        self.x_mm = self.y_mm = self.theta = 0.0

    def update(self, sip: Sip) -> tuple[float, float, float, float, float]:
        """Fold in one SIP; return x (m), y (m), theta (rad, unwrapped), u (m/s), omega (rad/s)."""
        p = self.params
        if self._last is None:
            self.x_mm = _sign_extend15(sip.x) * p.dist_conv
            self.y_mm = _sign_extend15(sip.y) * p.dist_conv
            self.theta = sip.theta * p.angle_conv
        else:
            self.x_mm += arcos.unwrap15(self._last.x, sip.x) * p.dist_conv
            self.y_mm += arcos.unwrap15(self._last.y, sip.y) * p.dist_conv
            self.theta += _heading_delta(self._last.theta, sip.theta) * p.angle_conv
        self._last = sip
        u = 0.5 * (sip.left_vel + sip.right_vel) * p.vel_conv / 1000.0
        rot = sip.rot_vel_x10
        omega = (
            math.radians(rot / 10.0)
            if rot is not None
            else 0.5 * (sip.right_vel - sip.left_vel) * p.vel_conv * p.diff_conv
        )
        return self.x_mm / 1000.0, self.y_mm / 1000.0, self.theta, u, omega


# ---------------------------------------------------------------------------------------------- opening


def _open_port(spec: str, baud: int, write_timeout: float, connect_timeout: float) -> serial.SerialBase:
    """Open the device or URL; a URL that refuses (or cannot be reached) is retried for `connect_timeout` s."""
    is_url = "://" in spec
    if not is_url and not os.path.exists(spec):
        raise BadInput(f"serial device {spec} does not exist")
    deadline = time.monotonic() + connect_timeout
    waited = False
    while True:
        try:
            port = serial.serial_for_url(spec, baudrate=baud, timeout=_POLL, write_timeout=write_timeout)
            break
        except ValueError as err:
            raise BadInput(f"robot {spec}: {err}") from err
        except (serial.SerialException, OSError) as err:
            if not is_url:
                raise BadInput(f"serial device {spec} cannot be opened: {err}") from err
            left = deadline - time.monotonic()
            if left <= 0:
                within = f" within {connect_timeout:g} s" if waited else ""
                raise RunFailure(f"robot {spec}: cannot connect{within}: {err}") from err
            if not waited:  # one line, so a user knows what the pause is
                log.warning(
                    "robot %s: %s; waiting up to %g s for it to accept a connection", spec, _why(err), connect_timeout
                )
                waited = True
            time.sleep(min(_CONNECT_RETRY, left))
    sock = getattr(port, "_socket", None)  # pyserial's socket:// handler keeps its socket here
    if isinstance(sock, socket.socket):
        # Without this, Nagle's algorithm holds a command behind an unacknowledged one (~20-40 ms).
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return port


def _why(err: BaseException) -> str:
    """The OS reason inside pyserial's 'Could not open port ...: [Errno 111] Connection refused'."""
    text = str(err)
    return text.rsplit("] ", 1)[-1].lower() if "] " in text else text


def _read_bodies(port: serial.SerialBase, rx: arcos.PacketReceiver) -> list[bytes]:
    """One poll of the port: whatever is waiting (or one byte within the poll timeout), framed."""
    data = port.read(1)
    if data:
        waiting = port.in_waiting
        while waiting:
            data += port.read(waiting)
            waiting = port.in_waiting
    return rx.feed(data) if data else []


def _sync_once(port: serial.SerialBase, rx: arcos.PacketReceiver, timeout: float) -> Sync2Reply | str:
    """One SYNC0/SYNC1/SYNC2 exchange; the reply, or why it failed: 'timeout', 'open', 'sequence'."""
    for step in (Command.SYNC0, Command.SYNC1, Command.SYNC2):
        port.write(arcos.encode(step))
        deadline = time.monotonic() + timeout
        reply: bytes | None = None
        while reply is None:
            if time.monotonic() > deadline:
                return "timeout"
            for body in _read_bodies(port, rx):
                if body[0] in arcos.SIP_TYPES:
                    return "open"  # a server left open by an earlier client
                if body[0] in (PacketType.SYNC0, PacketType.SYNC1, PacketType.SYNC2):
                    reply = body
                    break
                # any other packet type while syncing is noise
        if reply[0] != step or (step != Command.SYNC2 and len(reply) != 1):
            return "sequence"
        if step == Command.SYNC2:
            try:
                return arcos.decode_sync2_reply(reply)
            except arcos.MalformedPacketError:
                return "sequence"
    raise AssertionError("unreachable")


def _handshake(
    port: serial.SerialBase,
    rx: arcos.PacketReceiver,
    spec: str,
    *,
    bauds: Sequence[int],
    sync_timeout: float,
    retries: int,
) -> Sync2Reply:
    """SYNC0/1/2 with ARIA's recovery: restart on a wrong echo, CLOSE an open server, scan bauds."""
    outcomes: list[str] = []
    for attempt in range(retries):
        baud = bauds[attempt % len(bauds)]
        if port.baudrate != baud:
            port.baudrate = baud
        port.reset_input_buffer()
        result = _sync_once(port, rx, sync_timeout)
        if isinstance(result, Sync2Reply):
            log.info("robot %s: SYNC done at %d baud: %s", spec, baud, result)
            return result
        outcomes.append(f"{result}@{baud}")
        if result == "open" or attempt >= 1:
            # CLOSE an open server, or dislodge one stuck mid-handshake (ARIA after 2 misses).
            port.write(arcos.encode(Command.CLOSE))
            time.sleep(min(0.1, sync_timeout))
    raise RunFailure(
        f"robot {spec}: no ARCOS handshake after {retries} tries of {sync_timeout:g} s "
        f"({', '.join(outcomes)}; {rx.packets} packets, {rx.bad_checksums} bad checksums, "
        f"{rx.dropped_bytes} garbage bytes received)"
    )


# ---------------------------------------------------------------------------------------------- the robot


class ArcosRobot(RobotContext):
    """A Pioneer 3-DX (or its simulator) over ARCOS; a `Robot`. Build it with `connect()`.

    Commands go out as VEL (mm/s) and RVEL (deg/s, +CCW), clamped to `limits` (the user's limits
    tightened by the CONFIGpac's TransVelMax/RotVelMax) keeping the direction of (u, omega), then
    rounded to the wire's 1 mm/s and 1 deg/s resolution, at most one pair per `command_cycle`.

    Attributes:
        limits: the effective limits. identity: the SYNC2 reply. config: the CONFIGpac, if one came.
        params: conversion factors for the robot's subclass. command_cycle: s between pairs, or "sip".
    """

    def __init__(
        self,
        port: serial.SerialBase,
        identity: Sync2Reply,
        spec: str,
        *,
        limits: Limits,
        command_timeout: float,
        link_timeout: float,
        pulse_interval: float,
        receiver: arcos.PacketReceiver,
        command_cycle: float | Literal["sip"] = 0.1,
    ) -> None:
        self.spec = spec
        self.limits = limits
        self.identity = identity
        self.params = arcos.ROBOT_PARAMS.get(identity.subclass.lower(), arcos.ROBOT_PARAMS["p3dx-sh"])
        self.config: ConfigPac | None = None
        self.command_timeout = command_timeout
        self.link_timeout = link_timeout
        self.pulse_interval = pulse_interval
        self.command_cycle = command_cycle
        self._port = port
        self._rx = receiver
        self._io = threading.Lock()  # serialises writes and the closing/lost/motion state
        self._wake = threading.Condition(self._io)  # the writer sleeps on it until a pair falls due
        self._state = threading.Lock()  # odometry and status
        self._stop_reader = threading.Event()
        self._reader_done = threading.Event()
        self._stop_writer = False
        self._config_event = threading.Event()
        self._sip_event = threading.Event()
        self._odometer = _Odometer(self.params)
        self._odom: Odometry | None = None
        self._status: RobotStatus | None = None
        self._first_sip_ns: int | None = None  # the odometry clock's zero
        now = time.monotonic()
        self._last_sip = self._last_write = self._last_command = self._last_rx = now
        self._last_sip_ns = time.monotonic_ns()
        self._sent: tuple[int, int] = (0, 0)  # the VEL/RVEL pair the robot has (it starts stopped)
        self._pending: tuple[int, int] | None = None  # the latest command, waiting for its cycle
        self._next_slot = -math.inf  # monotonic s from which the next motion pair may go
        self._sip_since_pair = True
        self._estopped = False
        self._closing = False
        self._closed = False
        self._lost: str | None = None
        self._counts = {
            "sips": 0,
            "malformed": 0,
            "other_packets": 0,
            "commands": 0,
            "timeout_stops": 0,
            "pulses": 0,
            "pairs": 0,
            "coalesced": 0,
        }
        self._reader = threading.Thread(target=self._read_loop, name="arcos-reader", daemon=True)
        self._watchdog = threading.Thread(target=self._watch_loop, name="arcos-watchdog", daemon=True)

    # -- connection --------------------------------------------------------------------------------

    @classmethod
    def connect(
        cls,
        spec: str,
        *,
        limits: Limits = DEFAULT_LIMITS,
        baud: int = 9600,
        bauds: Sequence[int] | None = None,
        hostbaud: int | None = None,
        connect_timeout: float = 10.0,
        sync_timeout: float = 1.0,
        retries: int = 5,
        config_timeout: float = 1.0,
        enable_timeout: float = 1.0,
        command_timeout: float = 0.5,
        command_cycle: float | Literal["sip"] = 0.1,
        link_timeout: float = 1.0,
        pulse_interval: float = 0.5,
        write_timeout: float = 1.0,
    ) -> ArcosRobot:
        """Open `spec`, run the ARCOS handshake and enable the motors.

        Args:
            spec: a device path or a pyserial URL.
            limits: the user's limits (m/s, rad/s).
            baud: the first baud rate tried; `bauds` (e.g. (9600, 38400, 115200, 19200, 57600)) makes
                the handshake scan them in turn, one per try. Ignored by socket:// URLs.
            hostbaud: after connecting, ask the controller to switch to this baud (HOSTBAUD), if its
                CONFIGpac allows it; reverts when nothing arrives at the new speed within 0.9 s.
            connect_timeout: seconds a URL that refuses the connection is retried (0: once).
            sync_timeout: seconds to wait for each SYNC reply; retries: SYNC attempts before giving up.
            config_timeout: seconds to wait for the CONFIGpac (without one the user limits stand).
            enable_timeout: seconds to wait for a SIP with the motors-enabled flag after ENABLE 1.
            command_timeout: seconds without command() before the driver sends VEL 0, RVEL 0.
            command_cycle: seconds between two VEL/RVEL pairs (the robot's 100 ms input cycle), or
                "sip": one pair per SIP received.
            link_timeout: seconds without a SIP before the link is declared lost.
            pulse_interval: seconds of write silence before a PULSE.
            write_timeout: seconds a write may block (a stuck serial port) before the link is lost.
        """
        check_limits(limits)
        if retries < 1 or sync_timeout <= 0:
            raise BadInput(f"robot {spec}: retries must be >= 1 and sync_timeout > 0")
        if hostbaud is not None and hostbaud not in HOSTBAUD_CODES:
            raise BadInput(f"robot {spec}: hostbaud must be one of {sorted(HOSTBAUD_CODES)}, got {hostbaud}")
        if not (connect_timeout >= 0):
            raise BadInput(f"robot {spec}: connect_timeout must be >= 0 s, got {connect_timeout}")
        if command_cycle != "sip" and not (isinstance(command_cycle, int | float) and 0 <= command_cycle < 1):
            raise BadInput(f"robot {spec}: command_cycle must be 'sip' or 0 to 1 s, got {command_cycle!r}")
        port = _open_port(spec, baud, write_timeout, connect_timeout)
        rx = arcos.PacketReceiver()
        try:
            identity = _handshake(
                port, rx, spec, bauds=tuple(bauds or (baud,)), sync_timeout=sync_timeout, retries=retries
            )
        except BaseException:
            port.close()
            raise
        robot = cls(
            port,
            identity,
            spec,
            limits=limits,
            command_timeout=command_timeout,
            link_timeout=link_timeout,
            pulse_interval=pulse_interval,
            receiver=rx,
            command_cycle=command_cycle,
        )
        try:
            robot._start(config_timeout=config_timeout, enable_timeout=enable_timeout, hostbaud=hostbaud)
        except BaseException:
            robot.close()
            raise
        return robot

    def _start(self, *, config_timeout: float, enable_timeout: float, hostbaud: int | None) -> None:
        self._reader.start()
        with self._io:
            self._send(arcos.encode(Command.OPEN, 1))
        if not self._sip_event.wait(self.link_timeout):
            raise RunFailure(f"robot {self.spec}: no SIP within {self.link_timeout:g} s after OPEN")
        with self._io:
            self._send(arcos.encode(Command.CONFIG, 1))
        if self._config_event.wait(config_timeout) and self.config is not None:
            self._apply_config(self.config)
        else:
            log.warning("robot %s: no CONFIGpac in %g s; keeping the user limits", self.spec, config_timeout)
        if hostbaud is not None:
            self._switch_baud(hostbaud)
        enable_ns = time.monotonic_ns()
        with self._io:
            self._send(arcos.encode(Command.ENABLE, 1))
        self._wait_enabled(enable_timeout, since=enable_ns)
        self._last_command = time.monotonic()
        self._watchdog.start()
        atexit.register(self.close)

    def _apply_config(self, config: ConfigPac) -> None:
        tv, rv = config.trans_vel_max, config.rot_vel_max
        if tv and rv:
            self.limits = self.limits.intersect(Limits(tv / 1000.0, math.radians(rv)))
        log.info("robot %s: CONFIGpac %s, limits %s", self.spec, dict(config.fields), self.limits)

    def _wait_enabled(self, timeout: float, *, since: int) -> None:
        """Wait for a SIP received after `since` (monotonic ns) with the motors-enabled flag set."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = self._status
            if status is not None and status.motors_enabled and self._last_sip_ns > since:
                return
            self._sip_event.clear()
            self._sip_event.wait(0.05)
        status = self._status
        why = " (e-stop pressed)" if status is not None and status.estop_pressed else ""
        raise RunFailure(f"robot {self.spec}: motors not enabled {timeout:g} s after ENABLE 1{why}")

    def _switch_baud(self, target: int) -> None:
        if not isinstance(self._port, serial.Serial) or self.config is None:
            log.warning("robot %s: HOSTBAUD needs a serial device and a CONFIGpac; skipped", self.spec)
            return
        if self.config.get("reset_baud") != 2:
            log.warning(
                "robot %s: the controller does not allow HOSTBAUD; staying at %d", self.spec, self._port.baudrate
            )
            return
        old = self._port.baudrate
        before = self._rx.packets
        with self._io:
            self._send(arcos.encode(Command.HOSTBAUD, HOSTBAUD_CODES[target]))
            self._port.flush()
            self._port.baudrate = target
            self._send(arcos.encode(Command.PULSE))
        deadline = time.monotonic() + _HOSTBAUD_WAIT
        while time.monotonic() < deadline and self._rx.packets == before:
            time.sleep(0.02)
        if self._rx.packets == before:
            log.warning("robot %s: nothing at %d baud; reverting to %d", self.spec, target, old)
            self._port.baudrate = old

    def _send(self, data: bytes) -> None:
        """Write under `self._io`; remembers when, for the PULSE logic."""
        self._port.write(data)
        self._last_write = time.monotonic()

    # -- pacing (all under self._io) ----------------------------------------------------------------

    def _slot_open(self, now: float) -> bool:
        """May a motion pair go out now? One per command_cycle, or one per SIP received."""
        if self.command_cycle == "sip":
            return self._sip_since_pair
        return now >= self._next_slot

    def _send_pair(self, pair: tuple[int, int], now: float, *, motion: bool = True, due: bool = False) -> None:
        """Write VEL, RVEL. A motion pair uses up the cycle; a stop is never held back and does not.

        `due`: the writer sends a pending pair at its slot; the next slot then follows on the grid,
        so a writer woken late does not slow the rate below 1 / cycle. A pair sent by `command()` into
        an idle cycle starts the grid anew.
        """
        self._send(arcos.encode(Command.VEL, pair[0]) + arcos.encode(Command.RVEL, pair[1]))
        self._sent = pair
        if motion:
            if self.command_cycle != "sip":
                cycle = float(self.command_cycle)
                on_grid = due and now - self._next_slot < cycle
                self._next_slot = self._next_slot + cycle if on_grid else now + cycle
            self._sip_since_pair = False
            self._counts["pairs"] += 1

    def _moving(self) -> bool:
        return self._sent != (0, 0) or self._pending not in (None, (0, 0))

    def _writer_wait(self, now: float) -> float:
        """Seconds the writer may sleep: its watchdog period, or less when a pending pair falls due."""
        if self._pending is not None and self.command_cycle != "sip":
            return max(0.0, min(_WATCHDOG_PERIOD, self._next_slot - now))
        return _WATCHDOG_PERIOD

    # -- threads -----------------------------------------------------------------------------------

    def _read_loop(self) -> None:
        try:
            while not self._stop_reader.is_set():
                try:
                    bodies = _read_bodies(self._port, self._rx)
                except (serial.SerialException, OSError, TypeError, AttributeError) as err:
                    # TypeError/AttributeError: pyserial's handlers after the port was closed under them.
                    if not self._stop_reader.is_set():
                        self._lose(f"connection dropped ({err})")
                    return
                t_ns = time.monotonic_ns()
                if bodies:
                    self._last_rx = t_ns / 1e9
                for body in bodies:
                    self._handle(body, t_ns)
        except Exception as err:  # a bug here must stop the robot now, not a link timeout later
            log.exception("robot %s: reader thread failed", self.spec)
            self._lose(f"reader thread failed ({type(err).__name__}: {err})")
        finally:
            self._reader_done.set()

    def _handle(self, body: bytes, t_ns: int) -> None:
        kind = body[0]
        if kind in arcos.SIP_TYPES:
            try:
                sip = arcos.decode_sip(body)
            except arcos.MalformedPacketError:
                self._counts["malformed"] += 1
                return
            self._on_sip(sip, t_ns)
        elif kind == PacketType.CONFIG:
            try:
                self.config = arcos.decode_config(body)
            except arcos.MalformedPacketError:
                self._counts["malformed"] += 1
                return
            self._config_event.set()
        elif kind in arcos.RESET_TYPES:
            self._lose(f"controller reset (packet type {kind:#04x})")
        else:
            self._counts["other_packets"] += 1

    def _on_sip(self, sip: Sip, t_ns: int) -> None:
        with self._state:
            x, y, theta, u, omega = self._odometer.update(sip)
            if self._first_sip_ns is None:
                self._first_sip_ns = t_ns
            stamp = t_ns - self._first_sip_ns
            self._odom = Odometry(stamp, x, y, math.remainder(theta, 2 * math.pi), u, omega)
            self._status = RobotStatus(
                stamp,
                sip.battery / 10.0,
                sip.motors_enabled,
                sip.estop,
                sip.left_stall,
                sip.right_stall,
                sip.front_bumpers,
                sip.rear_bumpers,
                sip,
            )
            self._last_sip = t_ns / 1e9
            self._last_sip_ns = t_ns
            self._counts["sips"] += 1
        self._sip_event.set()
        if self.command_cycle == "sip":
            with self._io:
                self._sip_since_pair = True
                self._wake.notify()

    def _watch_loop(self) -> None:
        while True:
            with self._io:
                if self._stop_writer:
                    return
                self._wake.wait(self._writer_wait(time.monotonic()))
                if self._stop_writer:
                    return
                lost = self._watch_tick(time.monotonic())
            if lost is not None:
                self._lose(lost)

    def _watch_tick(self, now: float) -> str | None:
        """One writer step under self._io: link timeout, command timeout, a due pair, or a PULSE.

        Returns why the link is lost (the caller declares it outside the lock), or None.
        """
        if self._lost is None and now - self._last_sip > self.link_timeout:
            return f"no SIP for {now - self._last_sip:.2f} s (link timeout {self.link_timeout:g} s)"
        if self._closing or self._lost is not None:
            return None
        try:
            if self._moving() and now - self._last_command > self.command_timeout:
                self._pending = None
                self._send_pair((0, 0), now, motion=False)
                self._counts["timeout_stops"] += 1
                log.warning("robot %s: no command for %.2f s; stopped", self.spec, now - self._last_command)
            elif self._pending is not None and self._slot_open(now):
                pair, self._pending = self._pending, None
                self._send_pair(pair, now, due=True)
            elif now - self._last_write > self.pulse_interval:
                self._send(arcos.encode(Command.PULSE))
                self._counts["pulses"] += 1
        except (serial.SerialException, OSError) as err:
            self._lost = f"write failed ({err})"
        return None

    def _lose(self, reason: str) -> None:
        """Declare the link lost: stop the motors (best effort) and refuse further commands."""
        with self._io:
            if self._lost is not None or self._closing:
                return
            self._lost = reason
            self._pending = None
            with contextlib.suppress(serial.SerialException, OSError, AttributeError, TypeError):
                self._send_pair((0, 0), time.monotonic(), motion=False)
        log.error("robot %s: link lost: %s", self.spec, reason)

    # -- the Robot protocol ------------------------------------------------------------------------

    def _wire(self, u: float, omega: float) -> tuple[int, int]:
        """Clamped (u m/s, omega rad/s) as VEL mm/s and RVEL deg/s, never rounding past a limit."""
        u_c, w_c = (0.0, 0.0) if self._estopped else clamp(u, omega, self.limits)
        max_vel = math.floor(self.limits.max_u * 1000.0)
        max_rvel = math.floor(math.degrees(self.limits.max_omega) + 1e-9)
        vel = max(-max_vel, min(max_vel, round(u_c * 1000.0)))
        rvel = max(-max_rvel, min(max_rvel, round(math.degrees(w_c))))
        return vel, rvel

    def command(self, u: float, omega: float, stamp: int) -> CmdVel:
        """Command (u m/s, omega rad/s); return the pair the robot has been sent, as a CmdVel.

        The pair goes out now when this cycle has no pair yet (and at once when it stops a moving
        robot); otherwise it waits for the next cycle, replaced by any newer command. The return
        value is what the robot is executing after this call: this command when it went out, else
        the last one that did. `stamp` (ns) is not used by the driver (odometry has its own clock).

        Raises:
            RunFailure: the link is lost, or the robot is closed.
        """
        pair = self._wire(u, omega)
        with self._io:
            if self._closing:
                raise RunFailure(f"robot {self.spec} is closed")
            if self._lost is not None:
                raise RunFailure(f"robot {self.spec}: link lost: {self._lost}")
            now = time.monotonic()
            self._last_command = now
            self._counts["commands"] += 1
            stopping = pair == (0, 0) and self._moving()
            try:
                if stopping:
                    self._pending = None
                    self._send_pair(pair, now, motion=False)
                elif self._slot_open(now):
                    self._pending = None
                    self._send_pair(pair, now)
                else:
                    self._counts["coalesced"] += self._pending is not None
                    self._pending = pair
                    self._wake.notify()
            except (serial.SerialException, OSError) as err:
                self._lost = f"write failed ({err})"
                raise RunFailure(f"robot {self.spec}: link lost: {self._lost}") from err
            vel, rvel = self._sent
        return CmdVel(vel / 1000.0, math.radians(rvel))

    def odometry(self) -> Odometry | None:
        """The pose and twist of the latest SIP (m, rad, m/s, rad/s; frame `odom`), None before one.

        The stamp is the SIP's receive time in ns since the first SIP (time.monotonic): one clock
        from the first SIP on, so stamps never go backwards.
        """
        with self._state:
            return self._odom

    def status(self) -> RobotStatus | None:
        """Battery, motors-enabled, e-stop, stall and bumper state of the latest SIP."""
        with self._state:
            return self._status

    def counters(self) -> LinkCounters:
        """Link statistics so far."""
        c = self._counts
        return LinkCounters(
            self._rx.packets,
            c["sips"],
            self._rx.bad_checksums,
            self._rx.dropped_bytes,
            c["malformed"],
            c["other_packets"],
            c["commands"],
            c["timeout_stops"],
            c["pulses"],
            c["pairs"],
            c["coalesced"],
        )

    @property
    def lost(self) -> str | None:
        """Why the link was lost, or None while it is up."""
        return self._lost

    def stop(self) -> None:
        """Send VEL 0, RVEL 0 now. Does nothing once closed or lost (the loss already sent them)."""
        with self._io:
            if self._closing or self._lost is not None:
                return
            self._pending = None
            try:
                self._send_pair((0, 0), time.monotonic(), motion=False)
            except (serial.SerialException, OSError) as err:
                self._lost = f"write failed ({err})"

    def estop(self) -> None:
        """Send ESTOP (maximum deceleration) then VEL 0, RVEL 0; later commands send zeros."""
        self._estopped = True
        with self._io:
            if self._closing:
                return
            self._pending = None
            with contextlib.suppress(serial.SerialException, OSError):
                self._send(arcos.encode(Command.ESTOP) + _STOP_PACKETS)
                self._sent = (0, 0)

    def close(self) -> None:
        """VEL 0, RVEL 0, ENABLE 0, CLOSE; read until the peer is done; release the port.

        Idempotent, never raises on I/O. Ctrl-C, SIGTERM or SIGHUP arriving during close waits until the
        sequence is delivered (it is raised after), so a signal can never leave the robot enabled.
        """
        with _signals_deferred():
            with self._io:
                if self._closing:
                    return
                self._closing = True  # from here on no thread and no caller writes a motion command
                self._pending = None
                self._stop_writer = True
                self._wake.notify_all()
            if self._watchdog.is_alive() and threading.current_thread() is not self._watchdog:
                self._watchdog.join()
            t_close = self._send_shutdown()
            if t_close is not None:
                self._wait_peer_done(t_close)
            self._stop_reader.set()
            if self._reader.is_alive() and threading.current_thread() is not self._reader:
                self._reader.join(timeout=1.0)
            self._release_port()
            atexit.unregister(self.close)

    def _send_shutdown(self) -> float | None:
        """Write VEL 0, RVEL 0, ENABLE 0, pause, CLOSE (flushed); the monotonic time of CLOSE, or None.

        No lock is held through the pause: `_closing` already keeps every other writer out, and the
        reader must not wait on the lock (it keeps reading meanwhile).
        """
        try:
            with self._io:
                self._port.write(_STOP_PACKETS + arcos.encode(Command.ENABLE, 0))
                self._port.flush()  # a serial port: drained onto the line before the pause
                self._sent = (0, 0)
            time.sleep(_CLOSE_DELAY)
            with self._io:
                self._port.write(arcos.encode(Command.CLOSE, 1))
                self._port.flush()
        except (serial.SerialException, OSError, AttributeError, TypeError) as err:
            log.warning("robot %s: shutdown sequence not sent: %s", self.spec, err)
            return None
        return time.monotonic()

    def _wait_peer_done(self, t_close: float) -> None:
        """Keep the reader reading (and discarding) after CLOSE until the peer closes the connection,
        falls silent for `_CLOSE_QUIET`, or `_CLOSE_WAIT` has passed: a peer that still sends SIPs
        has not handled CLOSE yet, and a SIP hitting a closed socket resets the connection."""
        deadline = t_close + _CLOSE_WAIT
        while not self._reader_done.is_set():
            now = time.monotonic()
            if now >= deadline or now - max(self._last_rx, t_close) >= _CLOSE_QUIET:
                return
            self._reader_done.wait(min(_POLL, deadline - now))

    def _release_port(self) -> None:
        """Read what is left in the receive buffer (so the close sends FIN, not a reset), then close."""
        with contextlib.suppress(serial.SerialException, OSError, AttributeError, TypeError):
            for _ in range(100):
                waiting = self._port.in_waiting
                if not waiting:
                    break
                self._port.read(waiting)
        with contextlib.suppress(serial.SerialException, OSError, AttributeError, TypeError):
            self._port.close()
        self._closed = True


_STOP_PACKETS = arcos.encode(Command.VEL, 0) + arcos.encode(Command.RVEL, 0)
_DEFERRED = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back for the duration, then deliver them.

    A signal mask would not do: the kernel hands a process signal to any thread that does not block
    it, and Python then runs the handler in the main thread anyway. So the handlers are swapped for
    ones that only note the signal (possible in the main thread only; elsewhere nothing changes).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in _DEFERRED}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        for s in pending:
            signal.raise_signal(s)
