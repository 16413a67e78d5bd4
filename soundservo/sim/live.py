"""The simulated world for an external controller: the room's sound, live, for a robot behind ARCOS.

`serve_world` plays the part of the sound card and of the robot at once. The robot is an ARCOS
emulator on 127.0.0.1:PORT (the vendor simulator's protocol), which any `soundservo servo --robot
socket://127.0.0.1:PORT` drives through the real driver; every 53 ms the room's audio is rendered
for the emulated robot's current pose and written as `/audio`, paced like a sound card, with the
ground truth. So the whole live path except the sound card is exercised, all three started at once:

    soundservo sim paper-a.toml --serve-robot 8101 -o - | soundservo tdoa - -o - |
        soundservo servo - --robot socket://127.0.0.1:8101 --desired 0 -o run.mcap

The world's time is its own (see `serve_world`): it starts when the controller has enabled the robot,
the robot moves on it, and it waits for the chain rather than run ahead of it.
"""

from __future__ import annotations

import array
import contextlib
import errno
import fcntl
import logging
import math
import os
import select
import stat
import sys
import termios
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from soundservo.errors import BadInput, RunFailure
from soundservo.log.writer import LogWriter, stage_metadata
from soundservo.robot.emulator import ArcosEmulator
from soundservo.sim.scenario import Scenario
from soundservo.sim.truth import truth_messages
from soundservo.stages.capture import CaptureConfig, CaptureStage

__all__ = ["serve_world"]

_NS = 1_000_000_000
Pose = tuple[float, float, float]  # (x m, y m, theta rad) in the room
_CLIENT_GONE_TIMEOUT = 30.0  # s the robot is served after the audio ended, for the client to CLOSE it
_MAX_UNREAD_BLOCKS = 1  # blocks of audio the world may have in its output pipe, unread by the chain

log = logging.getLogger(__name__)


def serve_world(
    scenario: Scenario,
    writer: LogWriter,
    *,
    port: int,
    duration: float,
    rate: int = 48000,
    block: int = 2560,
    on_ready: object = None,
    wait_controller: float = 60.0,
) -> int:
    """Serve the robot on `port` and stream the room's audio for `duration` s; returns the blocks written.

    The emulator's frame is the room's: it starts at the scenario's start pose. Its robot moves on the
    world's clock (the audio rendered so far), not the wall clock: when the chain downstream cannot
    keep up with real time, the pipes fill, the world waits on them, and the robot waits with it, so
    the scenario plays out the same (up to the loop's delay) however loaded the machine. The audio
    starts once a controller has enabled the robot (RunFailure if none did within `wait_controller`
    s), and ends early (RunFailure) when the controller disconnects. After the audio the robot is
    still served until its client has closed it, so the controller can stop it.

    Raises:
        BadInput: `port` is taken by another program.
    """
    desired = tuple(scenario.task.desired_tdoa or ())
    labels = np.argsort(scenario.true_tdoa(scenario.start_pose(), 0.0), kind="stable")
    writer.write_metadata(
        stage_metadata(
            "sim", {"scenario": str(scenario.path), "seed": scenario.seed, "serve_robot": port, "rate": rate}
        )
    )
    world = [0]  # ns: the world's clock, the audio rendered so far; the robot moves on it
    with _serving(ArcosEmulator(port=port, pose=scenario.start_pose(), clock=lambda: world[0]), port) as emu:
        if callable(on_ready):
            on_ready(emu)
        renderer = scenario.renderer(rate=rate)
        capture = CaptureStage(rate, 2, CaptureConfig())
        # The world starts when a controller has enabled the robot: a controller that is slow to
        # start (a loaded machine) then misses none of the scenario; one that never comes (it failed
        # to start) ends the world rather than leave it serving nobody.
        if not emu.wait_enabled(wait_controller):
            raise RunFailure(f"sim: no controller enabled the robot on port {port} within {wait_controller:g} s")

        def pose() -> Pose:
            if emu.client_gone:  # the controller closed the robot, or its connection went away
                raise RunFailure(f"sim: the controller on port {port} disconnected; the world ends")
            return emu.pose

        room = _Room(scenario, renderer, capture, labels, desired)
        steps = _stream_world(room, writer, pose, world, rate=rate, block=block, duration=duration)
        # The audio ends here, the robot does not: the chain downstream is still working through what
        # is in the pipes, and its controller must be able to stop and CLOSE the robot. So end the
        # stream (downstream sees the end of its input) and keep serving until the client has gone.
        writer.close()
        if emu.sessions and not emu.wait_client_gone(_CLIENT_GONE_TIMEOUT):
            log.warning("sim: the robot's client did not close within %g s of the end", _CLIENT_GONE_TIMEOUT)
    return steps


@dataclass(frozen=True)
class _Room:
    """What a live world renders from: the scenario, its renderer and capture stage (made before the
    world waits for its controller), the sources' label order and the desired TDOAs (for the truth)."""

    scenario: Scenario
    renderer: Any
    capture: CaptureStage
    labels: np.ndarray
    desired: tuple[float, ...]


def _stream_world(
    room: _Room,
    writer: LogWriter,
    pose: Callable[[], Pose],
    world: list[int],
    *,
    rate: int,
    block: int,
    duration: float,
) -> int:
    """A live world's audio: `duration` s in blocks of `block` samples at `rate` Hz, each rendered at
    the robot's `pose()` then (the robot's server may end the world there by raising), with its truth
    messages, at a sound card's pace and no faster than the chain downstream reads. `world[0]` is the
    world's clock (ns, the audio rendered so far), which the robot moves on. Returns the blocks written."""
    scenario, renderer, capture = room.scenario, room.renderer, room.capture
    t0 = time.monotonic()
    steps = math.ceil(duration * rate / block)
    pipe = _output_pipe(writer)
    for k in range(steps):
        t_mid = ((2 * k + 1) * block * _NS) // (2 * rate)
        world[0] = (k * block * _NS) // rate
        _wait_drained(pipe, _MAX_UNREAD_BLOCKS * block * 4)  # 4 bytes a stereo int16 frame
        now = pose()
        for msg in truth_messages(scenario, t_mid, now, room.labels, room.desired):
            writer.write(msg)
        y = renderer.render(k * block, block, now, scenario.source_positions(t_mid / _NS))
        y = scenario.rig.apply(y, k * block, scenario.seed)  # the card's faults, if the scenario has any
        # a sound card delivers a block once its last sample has been captured
        time.sleep(max(0.0, t0 + (k + 1) * block / rate - time.monotonic()))
        for msg in capture.push(y):
            writer.write(msg)
        world[0] = ((k + 1) * block * _NS) // rate
    return steps


@contextlib.contextmanager
def _serving(emu: ArcosEmulator, port: int) -> Iterator[ArcosEmulator]:
    """The emulator, listening; a port another program holds is bad input (nothing served yet)."""
    try:
        emu.__enter__()
    except OSError as err:
        if err.errno in (errno.EADDRINUSE, errno.EACCES):
            why = os.strerror(err.errno)
            raise BadInput(f"--serve-robot {port}: the port is not free ({why}); pick another") from err
        raise
    try:
        yield emu
    finally:
        emu.close()


def _output_pipe(writer: LogWriter) -> int | None:
    """The file descriptor of the writer's output when it is a pipe (standard output), else None."""
    if not (writer.streaming and writer.name == "-"):
        return None
    try:
        fd = sys.stdout.fileno()
        return fd if stat.S_ISFIFO(os.fstat(fd).st_mode) else None
    except (OSError, ValueError):
        return None


def _wait_drained(fd: int | None, limit: int) -> None:
    """Wait until at most `limit` bytes written to the pipe `fd` are still unread downstream.

    Without it a chain that falls behind real time holds up to a pipe's worth (64 KiB, 0.33 s of
    48 kHz stereo) of old sound, and the controller steers from it: a loop delay that depends on the
    machine's load, not on the scenario. With it the world waits for the chain, as its robot does.
    """
    if fd is None:
        return
    unread = array.array("i", [0])
    gone = select.poll()  # a pipe whose reader has exited reports POLLERR on its write end
    gone.register(fd, select.POLLOUT)
    while True:
        try:
            fcntl.ioctl(fd, termios.FIONREAD, unread)
        except OSError:
            return
        if unread[0] <= limit:
            return
        if any(ev & (select.POLLERR | select.POLLHUP) for _, ev in gone.poll(0)):
            raise BrokenPipeError(errno.EPIPE, "the next stage closed its input")
        time.sleep(0.002)
