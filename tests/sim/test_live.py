"""The whole live path but the sound card: the simulated world streams the room's audio for a robot
behind the ARCOS emulator; `tdoa` and `servo` in a pipe chain drive that robot through the real
driver, and the world's truth says the robot turned to face the speaker."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from soundservo.log.reader import LogReader

SCENARIO = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "paper-a.toml"
SS = [sys.executable, "-m", "soundservo"]
A = 0.31 / 343


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on {port}")


def test_live_chain_faces_the_speaker(tmp_path):
    port = _free_port()
    run = tmp_path / "run.mcap"
    # the world outlives the controller: servo stops after 6 s of input and closes the robot itself
    world = subprocess.Popen(
        [*SS, "sim", str(SCENARIO), "--serve-robot", str(port), "--duration", "12", "-o", "-"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        _wait_listening(port)
        tdoa = subprocess.Popen([*SS, "tdoa", "-", "-o", "-"], stdin=world.stdout, stdout=subprocess.PIPE)
        world.stdout.close()
        servo = subprocess.run(
            [*SS, "servo", "-", "--robot", f"socket://127.0.0.1:{port}", "--desired", "0", "--duration", "6",
             "-o", str(run)],
            stdin=tdoa.stdout, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        tdoa.stdout.close()
        tdoa.kill()
    finally:
        world.kill()
    assert servo.returncode == 0, servo.stderr
    by = {}
    for m in LogReader(run):
        by.setdefault(m.topic, []).append(m.record)
    assert {"/audio", "/tdoa/peaks", "/tdoa/init", "/track", "/cmd_vel", "/odom", "/sim/truth/tdoa"} <= set(by)
    bearings = np.degrees(np.arcsin(np.clip([t.tdoa[0] / A for t in by["/sim/truth/tdoa"]], -1, 1)))
    assert abs(bearings[0]) > 20
    assert np.all(np.abs(bearings[-10:]) < 8), bearings[-10:]  # faced the speaker, from the world's truth
    assert any(abs(c.omega) > 0.1 for c in by["/cmd_vel"])  # and it was the servo's commands that turned it
