"""Live capture through PortAudio (sounddevice): the callback copies, the main thread logs."""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import sys
import tempfile
import time
from collections.abc import Iterator
from typing import Any

from soundservo.cli.runner import open_output, stage_metadata
from soundservo.cli.view import open_view
from soundservo.errors import BadInput, RunFailure
from soundservo.stages.capture import CaptureConfig, CaptureStage

__all__ = ["capture_live", "import_sounddevice"]

log = logging.getLogger("soundservo")


@contextlib.contextmanager
def _c_stderr_aside() -> Iterator[None]:
    """What C libraries print on file descriptor 2 meanwhile (PortAudio and ALSA probing devices)
    goes to a temporary file, shown at -vv only: standard error keeps to Error:/Warning:/Info: lines."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real descriptor 2 (an embedding host): nothing to set aside
        yield
        return
    with tempfile.TemporaryFile() as aside:
        os.dup2(aside.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            aside.seek(0)
            text = aside.read().decode(errors="replace").strip()
            if text:
                log.debug("PortAudio said: %s", " | ".join(text.splitlines()))


def import_sounddevice() -> Any:
    """sounddevice, or BadInput saying what to install when PortAudio is missing."""
    try:
        with _c_stderr_aside():
            import sounddevice
    except OSError as err:  # the module loads libportaudio at import time
        raise BadInput(
            f"PortAudio is not installed ({err}); install it (Debian/Ubuntu: apt install libportaudio2)"
        ) from err
    return sounddevice


def _device(sd: Any, spec: str, channels: tuple[int, ...] = ()) -> int | str:
    """The input device's index; its channel indices checked against what the device has."""
    dev: int | str = int(spec) if spec.isdigit() else spec
    try:
        with _c_stderr_aside():
            info = sd.query_devices(dev, "input")
    except (ValueError, sd.PortAudioError) as err:
        raise BadInput(f"--device {spec}: no such input device ({err}); see `soundservo devices`") from err
    have = int(info.get("max_input_channels", 0))
    if channels and max(channels) >= have:
        raise BadInput(
            f"--channels {','.join(map(str, channels))}: device {spec} has {have} input channel(s), "
            f"indices 0 to {have - 1}; see `soundservo devices`"
        )
    return int(info["index"])


def capture_live(
    spec: str,
    rate: int,
    duration: float | None,
    config: CaptureConfig,
    output: str,
    overwrite: bool,
    view: object = None,
    view_wait: bool = False,
) -> None:
    """Capture until `duration` seconds of samples (or Ctrl-C), then close the log."""
    sd = import_sounddevice()
    device = _device(sd, spec, tuple(config.channels))
    n_ch = max(config.channels) + 1
    blocks: queue.Queue[Any] = queue.Queue()  # unbounded: the callback must never block
    overflows = [0]

    def callback(indata: Any, frames: int, time_info: Any, status: Any) -> None:
        if status.input_overflow:
            overflows[0] += 1
        blocks.put(indata.copy())

    wanted = None if duration is None else round(duration * rate)
    with open_view(
        open_output(output, overwrite=overwrite, audio=True), view, command="capture", wait=view_wait
    ) as writer:
        stage = CaptureStage(rate, n_ch, config, start_ns=time.time_ns(), where=f"device {spec}")
        writer.write_metadata(stage_metadata("capture", stage.parameters(), source=f"device {spec}"))
        got = 0
        try:
            with _c_stderr_aside():
                stream = sd.InputStream(
                    device=device, channels=n_ch, samplerate=rate, dtype="int16", blocksize=config.frame,
                    callback=callback,
                )  # fmt: skip
            with stream:
                while wanted is None or got < wanted:
                    try:
                        block = blocks.get(timeout=2.0)
                    except queue.Empty:
                        raise RunFailure(f"device {spec}: no audio for 2 s (device gone?)") from None
                    if wanted is not None:
                        block = block[: wanted - got]
                    got += len(block)
                    for msg in stage.push(block):
                        writer.write(msg)
        except sd.PortAudioError as err:
            raise RunFailure(f"device {spec}: {err}") from err
        finally:
            for msg in stage.finish():
                writer.write(msg)
            writer.write_metadata(stage_metadata("capture", stage.parameters(), overflows=overflows[0], samples=got))
            if overflows[0]:
                log.warning("device %s: %d input overflows (samples lost)", spec, overflows[0])
