"""`soundservo calibrate` and `soundservo check` end to end: the sim's served world through the real
driver and pipes, the ARCOS emulator for a robot that refuses, and a PulseAudio null sink for the card.

Every wait is on an event (a process's end, the emulator's session); timeouts only guard a hang."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from test_live_capture import _playing, pulse  # noqa: F401  (the fixture)

from soundservo.log.records import Audio, Message
from soundservo.log.writer import LogWriter
from soundservo.pipeline import file_layer, resolve_config
from soundservo.robot.emulator import ArcosEmulator

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "data" / "scenarios"
HANG = 240
SOUNDSERVO = [sys.executable, "-m", "soundservo"]
SHUTDOWN = ["VEL", "RVEL", "ENABLE", "CLOSE"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _served(scenario: str, *client: str) -> subprocess.CompletedProcess:
    """`soundservo sim SCENARIO --serve-robot PORT -o - | soundservo CLIENT - --robot socket://...:PORT`."""
    port = _free_port()
    sim = subprocess.Popen([*SOUNDSERVO, "sim", str(SCENARIOS / scenario), "--serve-robot", str(port), "-o", "-"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        return subprocess.run([*SOUNDSERVO, *client[:1], "-", "--robot", f"socket://127.0.0.1:{port}", *client[1:]],
                              stdin=sim.stdout, capture_output=True, text=True, timeout=HANG)  # fmt: skip
    finally:
        sim.stdout.close()
        sim.wait(timeout=HANG)


def test_calibrate_against_the_served_world_writes_a_config_that_servo_reads(tmp_path):
    rig = tmp_path / "rig.toml"
    res = _served("rig-d025.toml", "calibrate", "--rate", "45", "--source-distance", "1.5", "-o", str(rig),
                  "--log", str(tmp_path / "cal.mcap"))  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "channels right" in res.stdout
    config = resolve_config(file_layer(rig))
    assert config.model.d == pytest.approx(0.25, rel=0.01)
    assert config.model.d_x == pytest.approx(0.05, abs=0.02)
    assert config.capture.channels == (0, 1)


def test_calibrate_finds_a_swapped_pair(tmp_path):
    rig = tmp_path / "rig.toml"
    res = _served("rig-swapped.toml", "calibrate", "--rate", "45", "-o", str(rig))
    assert res.returncode == 0, res.stderr
    config = resolve_config(file_layer(rig))
    assert config.capture.channels == (1, 0) and config.model.d == pytest.approx(0.31, rel=0.01)
    assert "d_x not estimated" in rig.read_text()


def _noise_log(path: Path, seconds: float = 4.0, channels: int = 2) -> Path:
    rng = np.random.default_rng(0)
    with LogWriter(path) as w:
        for k in range(int(seconds * 48000 / 4800)):
            t = k * 100_000_000
            samples = (300 * rng.standard_normal((4800, channels))).astype(np.int16)
            w.write(Message("/audio", t, Audio(t, 48000, samples)))
    return path


def test_calibrate_with_no_source_refuses_before_the_robot_moves(tmp_path):
    log = _noise_log(tmp_path / "noise.mcap")
    with ArcosEmulator() as emu:
        res = subprocess.run([*SOUNDSERVO, "calibrate", str(log), "--robot", emu.url, "-o", str(tmp_path / "r.toml")],
                             capture_output=True, text=True, timeout=HANG)  # fmt: skip
        assert emu.wait_client_gone(HANG)
        names = [r.name for r in emu.received() if r.name != "PULSE"]
        rvel = [r.arg for r in emu.received() if r.name == "RVEL"]
    assert res.returncode == 1 and res.stderr.strip().splitlines()[-1].startswith("Error: no steady source")
    assert names[-4:] == SHUTDOWN and all(a == 0 for a in rvel)
    assert not (tmp_path / "r.toml").exists()


def test_calibrate_with_a_robot_that_refuses_to_enable_is_one_line_exit_1(tmp_path):
    log = _noise_log(tmp_path / "noise.mcap", 1.0)
    with ArcosEmulator(refuse_enable=True) as emu:
        res = subprocess.run([*SOUNDSERVO, "calibrate", str(log), "--robot", emu.url, "-o", str(tmp_path / "r.toml")],
                             capture_output=True, text=True, timeout=HANG)  # fmt: skip
        assert emu.wait_client_gone(HANG)
        names = [r.name for r in emu.received() if r.name != "PULSE"]
    errors = [line for line in res.stderr.splitlines() if line.startswith("Error:")]
    assert res.returncode == 1 and len(errors) == 1 and "robot" in errors[0]
    assert "CLOSE" in names and "RVEL" not in names[: names.index("CLOSE") - 3]


def test_one_channel_audio_is_bad_input(tmp_path):
    log = _noise_log(tmp_path / "mono.mcap", 1.0, channels=1)
    with ArcosEmulator() as emu:
        res = subprocess.run([*SOUNDSERVO, "check", str(log), "-o", str(tmp_path / "c.mcap")],
                             capture_output=True, text=True, timeout=HANG)  # fmt: skip
        del emu
    assert res.returncode == 2 and "1 channel" in res.stderr and "Traceback" not in res.stderr


def test_check_against_the_served_world_fails_a_swapped_pair_and_checks_the_motion(tmp_path):
    res = _served("rig-swapped.toml", "check", "--move", "--countdown", "0", "--quiet-time", "1", "--prompt-time", "2",
                  "-o", str(tmp_path / "check.mcap"))  # fmt: skip
    assert res.returncode == 1, res.stderr
    lines = {line.split("  ")[0].strip(): line for line in res.stdout.splitlines() if not line.startswith(" ")}
    assert " fail " in lines["channels: order"]
    for item in ("robot: connection", "robot: turn", "robot: move", "robot: stop", "left (0): clipping"):
        assert " ok " in lines[item], res.stdout


def test_check_of_a_sound_card_through_pulseaudio(pulse, tmp_path):  # noqa: F811
    rng = np.random.default_rng(2)
    n, delay = 48000 * 4, 12
    s = 0.2 * rng.standard_normal(n + delay)
    wav = tmp_path / "left.wav"
    sf.write(wav, np.stack([s[delay:], s[:n]], axis=1), 48000, subtype="PCM_16")  # a source on the left
    with _playing(wav, pulse):
        res = subprocess.run([*SOUNDSERVO, "check", "--device", "pulse", "--quiet-time", "1", "--prompt-time", "1.5",
                              "-o", str(tmp_path / "c.mcap")], env=pulse, capture_output=True, text=True,
                             timeout=HANG)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "the left microphone is channel 0" in res.stdout and "+250 us" in res.stdout
    assert "NOW: clap a few times on the robot's LEFT side" in res.stderr


def test_check_with_no_such_device_is_bad_input(pulse, tmp_path):  # noqa: F811
    res = subprocess.run([*SOUNDSERVO, "check", "--device", "no-such-card"], env=pulse, capture_output=True,
                         text=True, timeout=HANG)  # fmt: skip
    assert res.returncode == 2 and "no such input device" in res.stderr
