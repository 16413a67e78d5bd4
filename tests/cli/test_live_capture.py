"""The live path for real: PulseAudio null sink -> PortAudio -> `capture --device` -> `tdoa`.

The test starts its own PulseAudio server (null sink at 48 kHz, its monitor as the default source),
plays a stereo noise whose right channel lags the left by 7 samples with paplay, captures it through
sounddevice, and checks that `soundservo tdoa` finds tau = +7 samples (a source on the left). It stops
the server it started, by its pid.

A loaded machine may take many seconds to start a Python process: the sound plays in a loop until the
capture is done, and Ctrl-C is sent once the capture's log holds data (events, not a fixed sleep).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from soundservo.log.reader import LogReader

pytestmark = pytest.mark.live
DELAY = 7  # samples at 48 kHz; right lags left


def _need(tool: str) -> None:
    if shutil.which(tool) is None:
        if os.environ.get("CI"):
            pytest.fail(f"{tool} is not installed (.ci/run installs it)")
        pytest.skip(f"{tool} not installed")


@pytest.fixture
def pulse(tmp_path):
    _need("pulseaudio")
    _need("paplay")
    env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path / "xdg"), "HOME": str(tmp_path)}
    os.makedirs(env["XDG_RUNTIME_DIR"], mode=0o700)
    subprocess.run(
        [
            "pulseaudio",
            "--daemonize=yes",
            "--exit-idle-time=-1",
            "-n",
            "--load=module-null-sink sink_name=soundservo_test rate=48000 channels=2",
            "--load=module-native-protocol-unix",
        ],
        env=env,
        check=True,
        capture_output=True,
        timeout=30,
    )
    pid_file = os.path.join(env["XDG_RUNTIME_DIR"], "pulse", "pid")
    for _ in range(50):
        if os.path.exists(pid_file):
            break
        time.sleep(0.1)
    pid = int(open(pid_file).read().split()[0])
    try:
        for cmd in (
            ["pactl", "set-default-source", "soundservo_test.monitor"],
            ["pactl", "set-default-sink", "soundservo_test"],
        ):
            subprocess.run(cmd, env=env, check=True, timeout=30)
        yield env
    finally:
        os.kill(pid, signal.SIGTERM)
        for _ in range(50):
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)


HANG = 180  # s: only guards against a hang


@contextmanager
def _playing(wav: Path, env: dict[str, str]) -> Iterator[None]:
    """Play `wav` again and again until the block ends (a capture may start late on a loaded machine)."""
    player = subprocess.Popen(["sh", "-c", f"while paplay '{wav}'; do :; done"], env=env, start_new_session=True)
    try:
        yield
    finally:
        os.killpg(player.pid, signal.SIGTERM)
        player.wait(timeout=HANG)


def test_live_capture_recovers_the_delay(pulse, tmp_path):
    rng = np.random.default_rng(0)
    n = 48000 * 5  # looped by _playing until the capture is done
    s = 0.2 * rng.standard_normal(n + DELAY)
    wav = tmp_path / "delay.wav"
    sf.write(wav, np.stack([s[DELAY:], s[:n]], axis=1), 48000, subtype="PCM_16")  # right = left delayed
    audio, peaks = tmp_path / "audio.mcap", tmp_path / "peaks.mcap"
    with _playing(wav, pulse):
        time.sleep(0.5)  # let playback start: the first windows would be silence
        cap = subprocess.run(
            [sys.executable, "-m", "soundservo", "capture", "--device", "pulse", "--duration", "2", "-o", str(audio)],
            env=pulse,
            capture_output=True,
            text=True,
            timeout=HANG,
        )
    assert cap.returncode == 0, cap.stderr
    msgs = [m for m in LogReader(audio) if m.topic == "/audio"]
    assert sum(len(m.record.samples) for m in msgs) == 2 * 48000
    stamps = np.array([m.log_time for m in msgs])
    assert abs(stamps[0] / 1e9 - time.time()) < 60  # live logs are on wall time
    assert np.all(np.diff(stamps) > 0)
    tdoa = subprocess.run(
        [sys.executable, "-m", "soundservo", "tdoa", str(audio), "-o", str(peaks)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert tdoa.returncode == 0, tdoa.stderr
    best = np.array([m.record.tdoa[0] for m in LogReader(peaks) if m.topic == "/tdoa/peaks" and len(m.record.tdoa)])
    assert len(best) >= 30  # 2 s of windows of 53 ms, nearly all with sound
    assert np.median(best) * 48000 == pytest.approx(DELAY, abs=0.25)
    assert np.mean(np.abs(best * 48000 - DELAY) < 1) > 0.9


def test_device_that_does_not_exist(pulse, tmp_path, run_cli):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "soundservo",
            "capture",
            "--device",
            "no-such-card",
            "--duration",
            "1",
            "-o",
            str(tmp_path / "a.mcap"),
        ],
        env=pulse,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "no such input device" in res.stderr


def _wait_for_audio(path: Path, count: int, proc: subprocess.Popen) -> None:
    """Wait until the log being written beside `path` (its .part file) holds `count` /audio messages."""
    deadline = time.monotonic() + HANG
    while time.monotonic() < deadline and proc.poll() is None:
        for part in path.parent.glob(f"{path.name}.*.part"):
            try:
                if sum(1 for m in LogReader(part) if m.topic == "/audio") >= count:
                    return
            except Exception:  # the header is not written yet, or the file was just renamed
                pass
        time.sleep(0.1)
    raise AssertionError(f"no {count} /audio messages beside {path} (capture exit status {proc.poll()})")


def test_ctrl_c_ends_a_live_capture_with_the_log_complete(pulse, tmp_path):
    import signal as _signal

    wav = tmp_path / "noise.wav"
    sf.write(wav, 0.1 * np.random.default_rng(1).standard_normal((48000 * 6, 2)), 48000, subtype="PCM_16")
    out = tmp_path / "a.mcap"
    with _playing(wav, pulse):  # an idle null sink's monitor sends nothing
        proc = subprocess.Popen(
            [sys.executable, "-m", "soundservo", "capture", "--device", "pulse", "-o", str(out)],
            env=pulse,
            stderr=subprocess.PIPE,
            text=True,
        )
        _wait_for_audio(out, 60, proc)  # the capture runs (however long it took to start), then Ctrl-C
        proc.send_signal(_signal.SIGINT)
        _, err = proc.communicate(timeout=HANG)
    assert proc.returncode == 130, err
    reader = LogReader(out)
    n = sum(1 for m in reader if m.topic == "/audio")
    assert not reader.truncated and n > 50  # about 1.5 s of 256-sample frames at 48 kHz
    stages = [v["stage"] for name, v in reader.metadata]
    assert stages == ["capture", "capture"]  # the closing record (overflow count) was written too


def test_devices_lists_the_pulse_input(pulse):
    res = subprocess.run([sys.executable, "-m", "soundservo", "devices"], env=pulse, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert any("pulse" in line and "in," in line for line in res.stdout.splitlines())
