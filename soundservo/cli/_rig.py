"""What `check` and `calibrate` share: the rig's /audio from a log, a stream or a sound card, and the
loop that runs a stage over it while the robot carries out the stage's commands."""

from __future__ import annotations

import contextlib
import queue
import time
from collections.abc import Callable, Iterator
from typing import Any

from soundservo.errors import BadInput, RunFailure
from soundservo.log.records import Audio, CmdVel, Message
from soundservo.log.topics import AUDIO

__all__ = ["LIVE_RATE", "audio_messages", "run_with_robot"]

LIVE_RATE = 48000  # Hz: the rate a sound card is opened at, as `soundservo capture --device` does
_DEVICE_TIMEOUT = 2.0  # s without a block from the card: it is gone


@contextlib.contextmanager
def audio_messages(source: str | None, device: str | None, *, rate: int, channels: tuple[int, int],
                   frame: int = 256) -> Iterator[Iterator[Message]]:  # fmt: skip
    """The `/audio` messages of the log `source` ('-': standard input) or of the sound card `device`
    (opened at `rate` Hz with the channels the pair needs, read as int16).

    Raises:
        BadInput: neither or both given; a device that does not exist or does not open that way.
    """
    if (source is None) == (device is None):
        raise BadInput("give the rig's audio: a LOG ('-' for a stream) or --device, not both")
    if source is not None:
        from soundservo.log.reader import LogReader

        with LogReader(source, topics={AUDIO}) as reader:
            yield (m for m in reader if m.topic == AUDIO)
        return
    assert device is not None
    with _device_messages(device, rate=rate, channels=channels, frame=frame) as messages:
        yield messages


@contextlib.contextmanager
def _device_messages(spec: str, *, rate: int, channels: tuple[int, int], frame: int) -> Iterator[Iterator[Message]]:
    from soundservo.cli._live import _device, import_sounddevice
    from soundservo.stages.capture import CaptureConfig, CaptureStage

    sd = import_sounddevice()
    index = _device(sd, spec)
    n_ch = max(channels) + 1
    have = int(sd.query_devices(index, "input")["max_input_channels"])
    if have < 2 or have < n_ch:
        raise BadInput(f"--device {spec}: it has {have} input channel(s); the pair needs {max(2, n_ch)} (left, right)")
    blocks: queue.Queue[Any] = queue.Queue()

    def callback(indata: Any, frames: int, time_info: Any, status: Any) -> None:
        blocks.put(indata.copy())

    stage = CaptureStage(rate, n_ch, CaptureConfig(frame=frame, channels=channels), start_ns=time.time_ns(),
                         where=f"device {spec}")  # fmt: skip
    try:
        stream = sd.InputStream(device=index, channels=n_ch, samplerate=rate, dtype="int16", blocksize=frame,
                                callback=callback)  # fmt: skip
    except sd.PortAudioError as err:
        raise BadInput(f"--device {spec}: does not open at {rate} Hz with {n_ch} channels ({err})") from err

    def messages() -> Iterator[Message]:
        while True:
            try:
                block = blocks.get(timeout=_DEVICE_TIMEOUT)
            except queue.Empty:
                raise RunFailure(f"device {spec}: no audio for {_DEVICE_TIMEOUT:g} s (device gone?)") from None
            yield from stage.push(block)

    with stream:
        yield messages()


def _sent(msg: Message, robot: Any) -> Message:
    """The command as the robot was sent it (clamped to its limits, rounded to its units)."""
    cmd = msg.record
    return Message(msg.topic, msg.log_time, robot.command(cmd.u, cmd.omega, msg.log_time))


def run_with_robot(
    stage: Any,
    messages: Iterator[Message],
    robot: Any | None,
    write: Callable[[Message], None],
    *,
    on_progress: Callable[[Message], None] | None = None,
) -> int:
    """Feed `stage` the audio until it is done, sending its `/cmd_vel` to `robot` (what the robot was
    sent is what is written) and giving it back the robot's odometry, stamped with the audio's time.

    Returns the number of /audio messages read. The robot is stopped at the end (closing it is the caller's).
    """
    from soundservo.robot.drive import odometry_messages

    count = 0
    try:
        for msg in messages:
            if not isinstance(msg.record, Audio):
                continue
            count += 1
            write(msg)
            for out in stage.process(msg):
                write(_sent(out, robot) if isinstance(out.record, CmdVel) and robot is not None else out)
            odom = robot.odometry() if robot is not None else None
            if odom is not None:
                stage.odometry(odom, msg.log_time)
                for out in odometry_messages(odom, msg.log_time):
                    write(out)
            if on_progress is not None:
                on_progress(msg)
            if stage.done:
                break
    finally:
        if robot is not None:
            robot.stop()
    return count
