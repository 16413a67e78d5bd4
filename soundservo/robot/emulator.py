"""An ARCOS server emulator (a Pioneer 3-DX controller in a thread), for tests and benches.

It serves one client at a time on a TCP socket on 127.0.0.1 (ephemeral port; the driver reaches it
as `emulator.url` = socket://127.0.0.1:PORT) or on a pty pair (`transport="pty"`; `emulator.url` is
then the slave device path, opened by pyserial as a real serial port). It behaves as the reference
describes a real ARCOS robot (`arcos-protocol.md` sections 4 and 6), not as AMRISim where they differ:

- wait mode: echoes SYNC0 and SYNC1 verbatim, answers SYNC2 with name, class and subclass strings;
  an out-of-order SYNC restarts the handshake (no reply);
- OPEN starts the server cycle (`sip_period`, 100 ms): each cycle the packets that arrived since the
  last one are handled, in order, then a standard SIP goes out, from a `Unicycle` with acceleration
  limits. So a burst is handled at once and only its latest VEL/RVEL counts, as on the robot;
- CONFIG answers a CONFIGpac; VEL/RVEL set the velocity (clamped to TransVelMax/RotVelMax); ENABLE
  switches the motors (no motion while disabled); ESTOP stops at once; CLOSE stops and ends the
  session (on TCP the emulator then closes the connection, as AMRISim); the 2 s watchdog halts motion
  when no command arrives, and motion resumes with the next command (the firmware's behaviour, 4.2);
- a TCP reset drops what is queued: a client that closes its socket with SIPs unread makes its kernel
  send RST, and the packets that arrived but were not handled yet are lost (`dropped`), as with the
  vendor simulator; a pty has no reset (its bytes stay queued until handled);
- every packet is recorded when it arrives (`wire()`: the bytes on the wire) and when it is handled
  (`received()`: what the robot acted on, with both times); bad checksums are counted.

Faults on request: `corrupt(n)` (the next n packets sent get bad checksums), `inject_garbage(data)`,
`silence()` / `resume()` (SIPs stop, the connection stays), `drop()` (the connection is cut),
`press_estop()` (FLAGS bit 5, no motion), and
constructor options `motors_enabled=False` (motors start disabled), `refuse_enable=True` (ENABLE is
ignored, as with the motor switch off), `start_open=True` (streaming SIPs before any handshake, as
after a client that died), `behaviour="mute"` (reads, never answers) or `"garbage"` (answers every
read with random bytes). Use it as a context manager: it always shuts down.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import queue
import random
import select
import socket
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Self

from soundservo.robot import arcos
from soundservo.robot.arcos import Command, Sip, Sync2Reply
from soundservo.robot.base import Limits
from soundservo.robot.unicycle import Accel, Unicycle

__all__ = ["ArcosEmulator", "Received"]

_NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class Received:
    """A packet the emulator received: when it arrived (time.monotonic s, perf_counter ns), what, the
    bytes, and when the server handled it (time.monotonic s; None while it waits for its cycle).

    `name` is the command as the server understood it: SYNC0/1/2 during the handshake, PULSE, OPEN
    and CLOSE for the same numbers once open (OPEN also when it follows SYNC2).
    """

    t: float
    t_ns: int
    cmd: int
    arg: int | str | None
    raw: bytes
    name: str = ""
    handled: float | None = None


_EOF, _RESET = "eof", "reset"


class _Link:
    """One byte pipe to the client: a TCP connection or the master side of a pty."""

    def __init__(self, fd_obj: socket.socket | int) -> None:
        self._obj = fd_obj

    def fileno(self) -> int:
        return self._obj if isinstance(self._obj, int) else self._obj.fileno()

    def recv(self, timeout: float) -> bytes | str:
        """Bytes received within timeout (b"" if none); `_EOF` once the client has closed, `_RESET`
        when the connection was reset (the client closed with data unread)."""
        try:
            ready, _, _ = select.select([self.fileno()], [], [], max(0.0, timeout))
            if not ready:
                return b""
            data = os.read(self._obj, 4096) if isinstance(self._obj, int) else self._obj.recv(4096)
        except ConnectionResetError:
            return _RESET
        except OSError:
            return _EOF
        return data or _EOF

    def was_reset(self) -> bool:
        """Has the client reset the connection? A reset after its FIN shows only as the socket's
        pending error (EPIPE or ECONNRESET), not to recv(); a pty has no reset."""
        if isinstance(self._obj, int):
            return False
        try:
            return self._obj.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0
        except OSError:
            return True

    def send(self, data: bytes) -> bool:
        try:
            if isinstance(self._obj, int):
                os.write(self._obj, data)
            else:
                self._obj.sendall(data)
        except OSError:
            return False
        return True

    def close(self) -> None:
        with contextlib.suppress(OSError):
            if isinstance(self._obj, int):
                os.close(self._obj)
            else:
                self._obj.shutdown(socket.SHUT_RDWR)
                self._obj.close()


class ArcosEmulator:
    """A simulated ARCOS controller; see the module docstring. All times in seconds.

    Args:
        transport: "tcp" (socket on 127.0.0.1) or "pty".
        name, subclass: strings of the SYNC2 reply (class is "Pioneer").
        sip_period: the server cycle (s): input handled, then a SIP sent. watchdog: firmware watchdog (s).
        input_cycle: handle input once per cycle (True, as the robot) or as soon as it arrives.
        trans_vel_max, rot_vel_max: CONFIGpac maxima (mm/s, deg/s), also the emulator's clamps.
        accel: acceleration limits of the simulated robot.
        motors_enabled, refuse_enable, start_open, behaviour: faults, see the module docstring.
        send_config: answer CONFIG (False: ignore it, as very old firmware).
        battery: decivolts reported.
        pose: the robot's initial (x m, y m, theta rad) in the controller's frame, e.g. near the
            15-bit wrap of XPOS at 32.767 m.
        port: TCP port on 127.0.0.1 (0: an ephemeral one; 8101 is the vendor simulator's).
        clock: the simulated robot's time (ns, never decreasing), e.g. a world's audio clock; None:
            the wall clock. The server's cycle, watchdog and SIPs always run on the wall clock.
    """

    def __init__(
        self,
        *,
        transport: Literal["tcp", "pty"] = "tcp",
        name: str = "Emulator",
        subclass: str = "p3dx-sh",
        sip_period: float = 0.1,
        input_cycle: bool = True,
        watchdog: float = 2.0,
        trans_vel_max: int = 1500,
        rot_vel_max: int = 300,
        accel: Accel | None = None,
        motors_enabled: bool = True,
        refuse_enable: bool = False,
        start_open: bool = False,
        behaviour: Literal["arcos", "mute", "garbage"] = "arcos",
        send_config: bool = True,
        battery: int = 130,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        port: int = 0,
        clock: Callable[[], int] | None = None,
    ) -> None:
        self.identity = Sync2Reply(name, "Pioneer", subclass)
        self.params = arcos.ROBOT_PARAMS[subclass]
        self.sip_period = sip_period
        self.input_cycle = input_cycle
        self.watchdog = watchdog
        self.trans_vel_max, self.rot_vel_max = trans_vel_max, rot_vel_max
        self.accel = accel or Accel(0.3, math.radians(100))
        self.motors_start_enabled = motors_enabled
        self.refuse_enable = refuse_enable
        self.start_open = start_open
        self.behaviour = behaviour
        self.send_config = send_config
        self.battery = battery
        self.start_pose = pose
        self.transport = transport
        self.port = port
        self.rx = arcos.PacketReceiver()
        self.sips_sent = 0
        self.sessions = 0
        self.watchdog_halts = 0
        self.resets = 0
        self._lock = threading.Lock()
        self._received: list[Received] = []
        self._wire: list[Received] = []
        self._queue: list[Received] = []  # arrived, waiting for the next cycle
        self.dropped: list[Received] = []  # arrived, lost when the connection was reset
        self._outbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._corrupt = 0
        self._silent = False
        self._drop = threading.Event()
        self._running = threading.Event()
        self._idle = threading.Event()  # no client session in progress
        self._idle.set()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._pty: tuple[int, int] | None = None
        self.url = ""
        self._t0 = time.monotonic()
        self._clock = clock
        self._enabled = threading.Event()  # a client has enabled the motors in this session
        self._estop_button = False
        self._reset_robot()

    # -- lifetime ------------------------------------------------------------------------------------

    def __enter__(self) -> Self:
        if self.transport == "tcp":
            self._listener = socket.create_server(("127.0.0.1", self.port))
            self._listener.settimeout(0.05)
            self.url = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
        else:
            master, slave = os.openpty()
            tty.setraw(slave)
            self._pty = (master, slave)
            self.url = os.ttyname(slave)
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name="arcos-emulator", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving and release the socket or pty; idempotent."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._pty is not None:
            for fd in self._pty:
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._pty = None

    # -- what the tests look at ----------------------------------------------------------------------

    def received(self) -> list[Received]:
        """Every valid packet the server handled so far (what the robot acted on), in order."""
        with self._lock:
            return list(self._received)

    def wire(self) -> list[Received]:
        """Every valid packet as it arrived (handled or not), in order: the bytes on the wire.

        Their `name` is empty and `handled` None: the server names a packet when it handles it.
        """
        with self._lock:
            return list(self._wire)

    def names(self) -> list[str]:
        """Names of the commands received, in order (handshake packets as SYNC0/1/2)."""
        return [r.name for r in self.received()]

    def wait_for(self, predicate: object, timeout: float = 2.0) -> bool:
        """Wait until predicate(received list) is true; return whether it became true."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self.received()):  # type: ignore[operator]
                return True
            time.sleep(0.005)
        return False

    def wait_client_gone(self, timeout: float) -> bool:
        """Wait until a client has had its session and ended it (CLOSE, or the connection went away)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.sessions and self._idle.is_set():
                return True
            self._idle.wait(0.05)
        return False

    @property
    def client_gone(self) -> bool:
        """A client had a session and it has ended (CLOSE, or the connection went away)."""
        return bool(self.sessions) and self._idle.is_set()

    def wait_enabled(self, timeout: float) -> bool:
        """Wait until a client has opened a session and enabled the motors; whether it did."""
        return self._enabled.wait(timeout)

    @property
    def pose(self) -> tuple[float, float, float]:
        """The simulated robot's (x m, y m, theta rad), now (on its clock)."""
        with self._lock:
            self._robot.advance_to(self._now_ns())
            return self._robot.x, self._robot.y, self._robot.theta

    @property
    def velocity(self) -> tuple[float, float]:
        """The simulated robot's actual (u m/s, omega rad/s)."""
        with self._lock:
            return self._robot.u, self._robot.omega

    # -- faults --------------------------------------------------------------------------------------

    def corrupt(self, n: int = 1) -> None:
        """Give the next n packets sent a wrong checksum."""
        with self._lock:
            self._corrupt += n

    def inject_garbage(self, data: bytes) -> None:
        """Send raw bytes between two packets."""
        self._outbox.put(bytes(data))

    def silence(self) -> None:
        """Stop sending SIPs (the connection stays up and commands are still read)."""
        self._silent = True

    def resume(self) -> None:
        self._silent = False

    def press_estop(self, pressed: bool = True) -> None:
        """Press (or release) the robot's e-stop button: FLAGS bit 5 set, no motion."""
        self._estop_button = pressed

    def drop(self) -> None:
        """Cut the connection to the client now."""
        self._drop.set()

    # -- the server ----------------------------------------------------------------------------------

    def _reset_robot(self) -> None:
        limits = Limits(self.trans_vel_max / 1000.0, math.radians(self.rot_vel_max))
        self._robot = Unicycle(self.start_pose, limits, self.accel, start=self._now_ns())
        self._setpoint = (0.0, 0.0)
        self._motors = self.motors_start_enabled
        self._halted = False
        self._sync = 0  # handshake step expected next; 3 = ready for OPEN
        self._open = self.start_open
        self._last_cmd = time.monotonic()
        self._next_sip = time.monotonic()

    def _now_ns(self) -> int:
        if self._clock is not None:
            return self._clock()
        return round((time.monotonic() - self._t0) * _NS)

    def _serve(self) -> None:
        while self._running.is_set():
            link = self._accept()
            if link is None:
                continue
            self.sessions += 1
            self._drop.clear()
            self._idle.clear()
            with self._lock:
                self._reset_robot()
            try:
                self._session(link)
            finally:
                if self.transport == "tcp":
                    link.close()
                self._idle.set()

    def _accept(self) -> _Link | None:
        if self._pty is not None:
            if self.sessions:  # a pty carries one session; after a drop it stays closed
                time.sleep(0.05)
                return None
            return _Link(self._pty[0])
        assert self._listener is not None
        try:
            conn, _ = self._listener.accept()
        except (TimeoutError, OSError):
            return None
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return _Link(conn)

    def _session(self, link: _Link) -> None:
        with self._lock:
            self._queue = []
        eof = False  # the client has closed: what it sent is handled at the next cycle, unless reset
        while self._running.is_set():
            if self._drop.is_set():
                if self._pty is not None:
                    link.close()
                    self._pty = (-1, self._pty[1])
                return
            now = time.monotonic()
            wait = min(0.01, max(0.0, self._next_sip - now)) if self._open else 0.01
            if eof:
                time.sleep(wait)
                data: bytes | str = b""
            else:
                data = link.recv(wait)
            if data == _RESET:
                self._on_reset()
                return
            if data == _EOF:
                eof, data = True, b""
            if data:
                self._on_bytes(link, data)  # type: ignore[arg-type]
            while not eof and not self._outbox.empty():
                link.send(self._outbox.get())
            if eof and not (self._open and self.input_cycle):
                self._handle_queue(link)
                return  # stop, as AMRISim does on a dropped connection
            if not self._tick(link, eof):
                return

    def _on_reset(self) -> None:
        """The robot drops what it has not handled yet."""
        with self._lock:
            self.resets += 1
            self.dropped += self._queue
            self._queue = []

    def _on_bytes(self, link: _Link, data: bytes) -> None:
        if self.behaviour == "mute":
            return
        if self.behaviour == "garbage":
            link.send(random.randbytes(len(data) + 7))
            return
        t, t_ns = time.monotonic(), time.perf_counter_ns()
        for body in self.rx.feed(data):
            try:
                cmd, arg = arcos.decode_command(body)
            except arcos.MalformedPacketError:
                continue
            packet = Received(t, t_ns, cmd, arg, arcos.frame(body))
            with self._lock:
                self._wire.append(packet)
                self._queue.append(packet)
            if not (self._open and self.input_cycle):  # wait mode answers at once
                self._handle_queue(link)

    def _handle_queue(self, link: _Link) -> bool:
        """Handle the packets that arrived, in order; False once a reset or a CLOSE ended a TCP session."""
        if link.was_reset():
            self._on_reset()
            return False
        cycle = time.monotonic()
        while True:
            with self._lock:
                if not self._queue:
                    return True
                packet = self._queue.pop(0)
                handled = dataclasses.replace(packet, name=self._name(packet.cmd), handled=cycle)
                self._received.append(handled)
            self._on_command(link, packet.cmd, packet.arg)
            if handled.name == "CLOSE" and self._pty is None:  # TCP: the server hangs up
                with self._lock:
                    self._queue = []
                return False

    def _name(self, cmd: int) -> str:
        if cmd <= Command.SYNC2:
            if self._open or (self._sync == 3 and cmd == Command.OPEN):
                return ("PULSE", "OPEN", "CLOSE")[cmd]
            return f"SYNC{cmd}"
        try:
            return Command(cmd).name
        except ValueError:
            return f"CMD{cmd}"

    def _send(self, link: _Link, packet: bytes) -> None:
        with self._lock:
            if self._corrupt:
                self._corrupt -= 1
                packet = packet[:-1] + bytes([packet[-1] ^ 0x5A])
        link.send(packet)

    def _on_command(self, link: _Link, cmd: int, arg: int | str | None) -> None:
        if not self._open:
            self._handshake(link, cmd, arg)
            return
        self._last_cmd = time.monotonic()
        with self._lock:
            self._halted = False  # any command restores communication (and motion, like the firmware)
            if cmd == Command.VEL and isinstance(arg, int):
                self._setpoint = (arg / 1000.0, self._setpoint[1])
            elif cmd == Command.RVEL and isinstance(arg, int):
                self._setpoint = (self._setpoint[0], math.radians(arg))
            elif cmd == Command.ENABLE and isinstance(arg, int):
                self._motors = bool(arg) and not self.refuse_enable
                if self._motors:
                    self._enabled.set()
            elif cmd in (Command.ESTOP, Command.STOP):
                self._setpoint = (0.0, 0.0)
                if cmd == Command.ESTOP:  # maximum deceleration: stop now
                    self._robot = Unicycle(
                        (self._robot.x, self._robot.y, self._robot.theta),
                        self._robot.limits,
                        self.accel,
                        start=self._robot.time,
                    )
            elif cmd == Command.SETO:
                self._robot.x = self._robot.y = self._robot.theta = 0.0
            elif cmd == Command.CLOSE:
                self._setpoint = (0.0, 0.0)
                self._open, self._sync = False, 0
        if cmd == Command.CONFIG and self.send_config:
            self._send(link, arcos.encode_config(self._config_fields()))

    def _handshake(self, link: _Link, cmd: int, arg: int | str | None) -> None:
        if cmd == Command.SYNC0 and arg is None:
            self._sync = 1
            self._send(link, arcos.encode(Command.SYNC0))
        elif self._sync == 1 and cmd == Command.SYNC1 and arg is None:
            self._sync = 2
            self._send(link, arcos.encode(Command.SYNC1))
        elif self._sync == 2 and cmd == Command.SYNC2 and arg is None:
            self._sync = 3
            self._send(link, arcos.encode_sync2_reply(self.identity))
        elif self._sync == 3 and cmd == Command.OPEN:
            self._open = True
            self._last_cmd = time.monotonic()
            self._next_sip = time.monotonic()
        else:
            self._sync = 0  # out of sequence: back to the start, no reply

    def _config_fields(self) -> dict[str, int | str]:
        return {
            "type": "Pioneer",
            "subtype": self.identity.subclass,
            "serial_num": "EMU",
            "rot_vel_top": 9999,
            "trans_vel_top": 9999,
            "rot_acc_top": 9999,
            "trans_acc_top": 9999,
            "pwm_max": 400,
            "name": self.identity.name,
            "sip_cycle": round(self.sip_period * 1000),
            "host_baud": 0,
            "watchdog": round(self.watchdog * 1000),
            "rot_vel_max": self.rot_vel_max,
            "trans_vel_max": self.trans_vel_max,
            "rot_accel": round(math.degrees(self.accel.angular)),
            "rot_decel": round(math.degrees(self.accel.angular)),
            "trans_accel": round(self.accel.linear * 1000),
            "trans_decel": round(self.accel.linear * 1000),
            "reset_baud": 2,
            "firmware_version": "E.0",
        }

    def _tick(self, link: _Link, eof: bool = False) -> bool:
        """Advance the robot; at each cycle handle the input, then send the SIP. False: session over."""
        now = time.monotonic()
        if self._open and now >= self._next_sip and (not self._handle_queue(link) or eof):
            return False
        with self._lock:
            if self._open and not self._halted and now - self._last_cmd > self.watchdog:
                self._halted = True
                self.watchdog_halts += 1
            moving = self._motors and not self._halted and not self._estop_button
            u, w = self._setpoint if moving else (0.0, 0.0)
            self._robot.command(u, w, self._now_ns())
            sip_due = self._open and now >= self._next_sip
            sip = self._sip() if sip_due else None
        if sip_due:
            self._next_sip = max(self._next_sip + self.sip_period, now)
            if not self._silent:
                self._send(link, arcos.encode_sip(sip))
                self.sips_sent += 1
        return True

    def _sip(self) -> Sip:
        """The standard SIP of the robot's current state (raw units; 15-bit positions)."""
        r, p = self._robot, self.params
        r.advance_to(self._now_ns())
        u_mm = r.u * 1000.0 / p.vel_conv
        half_diff = r.omega / p.diff_conv  # (R - L) / 2 in mm/s
        left, right = round(u_mm - half_diff), round(u_mm + half_diff)
        rot_x10 = round(math.degrees(r.omega) * 10)
        flags = (0x01 if self._motors else 0) | (0x20 if self._estop_button else 0)
        return Sip(
            x=round(r.x * 1000.0 / p.dist_conv) & 0x7FFF,
            y=round(r.y * 1000.0 / p.dist_conv) & 0x7FFF,
            theta=arcos.heading_units(r.theta, p),
            left_vel=left,
            right_vel=right,
            battery=self.battery,
            flags=flags,
            grip_state=0,
            anport=0,
            analog=0,
            digin=0xFF,
            digout=0xFF,
            tail=(
                ("battery_x10", self.battery),
                ("charge_state", 0),
                ("rot_vel_x10", rot_x10),
                ("fault_flags", 0),
                ("lat_vel", 0),
                ("temperature", -127),
                ("state_of_charge", 0),
            ),
            moving=(left, right) != (0, 0),
        )
