"""The whole live path but the sound card: the simulated world streams the room's audio for a robot
behind the ARCOS emulator; `tdoa` and `servo` in a pipe chain drive that robot through the real
driver, and the world's truth says the robot turned to face the speaker.

The chain is the README's, run by a shell as written: all three stages start at once, so `servo`
may try the robot before the world listens (it retries), and the world waits for the controller to
enable the robot before its audio starts. The world's robot moves on the world's clock (the audio
rendered so far), so a loaded machine on which the chain falls behind real time slows the world,
the robot and the chain together, and what is asserted depends on the scenario and the durations the
test sets, not on the machine's speed.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

from soundservo.log.reader import LogReader

ROOT = Path(__file__).resolve().parents[2]
A = 0.31 / 343


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def readme_chain() -> str:
    """The live chain's command line as the README shows it (one shell line)."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```\n(soundservo sim data/scenarios/paper-a\.toml --serve-robot[^`]*)```", text)
    assert block, "the README's live chain is missing"
    return " ".join(block.group(1).split())


def test_the_readme_shows_the_chain_this_test_runs() -> None:
    assert readme_chain() == (
        "soundservo sim data/scenarios/paper-a.toml --serve-robot 8101 -o - | soundservo tdoa - -o - | "
        "soundservo servo - --robot socket://127.0.0.1:8101 --desired 0 -o run.mcap"
    )


def test_live_chain_as_written_faces_the_speaker(tmp_path: Path) -> None:
    port = str(_free_port())
    # As written, but for a free port, and 6 s of world (the source starts moving at 6 s): the audio
    # ends, tdoa and servo see the end of their input, servo stops and closes the robot, all exit 0.
    chain = readme_chain().replace("8101", port).replace("-o run.mcap", f"-o {tmp_path / 'run.mcap'}")
    chain = chain.replace("paper-a.toml ", "paper-a.toml --duration 6 ", 1)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    script = f"{chain}\necho status ${{PIPESTATUS[*]}} >&2\n"
    res = subprocess.run(["bash", "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert "status 0 0 0" in res.stderr, res.stderr
    assert "Error" not in res.stderr and "Traceback" not in res.stderr, res.stderr
    by: dict[str, list] = {}
    for m in LogReader(tmp_path / "run.mcap"):
        by.setdefault(m.topic, []).append(m.record)
    assert {"/audio", "/tdoa/peaks", "/tdoa/init", "/track", "/cmd_vel", "/odom", "/sim/truth/tdoa"} <= set(by)
    bearings = np.degrees(np.arcsin(np.clip([t.tdoa[0] / A for t in by["/sim/truth/tdoa"]], -1, 1)))
    assert len(bearings) == 113  # the whole 6 s of world reached the log: ceil(6 * 48000 / 2560) blocks
    assert abs(bearings[0]) > 20
    assert np.all(np.abs(bearings[-10:]) < 8), bearings[-10:]  # faced the speaker, from the world's truth
    assert any(abs(c.omega) > 0.1 for c in by["/cmd_vel"])  # and it was the servo's commands that turned it
    stamps = [o.stamp for o in by["/odom"]]
    assert stamps == sorted(stamps)


def _world_audio(scenario, pose) -> tuple[np.ndarray, list[str]]:
    """The audio (n, 2) and the topics, in order, of 0.16 s of a live world at `pose`."""
    import io

    from soundservo.log.writer import LogWriter
    from soundservo.sim.live import _Room, _stream_world
    from soundservo.stages.capture import CaptureConfig, CaptureStage

    buf, world = io.BytesIO(), [0]
    labels = np.argsort(scenario.true_tdoa(scenario.start_pose(), 0.0), kind="stable")
    room = _Room(scenario, scenario.renderer(rate=16000), CaptureStage(16000, 2, CaptureConfig()), labels, ())
    with LogWriter(buf) as w:
        steps = _stream_world(room, w, lambda: pose, world, rate=16000, block=640, duration=0.16)
    assert steps == 4 and world == [160_000_000]  # the world's clock: the audio rendered so far
    messages = list(LogReader(io.BytesIO(buf.getvalue())))
    audio = np.concatenate([m.record.samples for m in messages if m.topic == "/audio"])
    return audio, [m.topic for m in messages]


def test_both_live_worlds_render_the_card_s_faults():
    """The world loop the ARCOS and the ROS 2 worlds share renders each block at the robot's pose and
    delivers it as the scenario's sound card would (here: its channels swapped)."""
    import dataclasses

    from soundservo.sim.scenario import RigSpec, load_scenario

    scenario = load_scenario(ROOT / "data/scenarios/paper-a.toml")
    pose = scenario.start_pose()
    plain, topics = _world_audio(scenario, pose)
    swapped, _ = _world_audio(dataclasses.replace(scenario, rig=RigSpec(swapped=True)), pose)
    assert plain.shape == (2560, 2) and np.abs(plain).max() > 0
    np.testing.assert_array_equal(swapped, plain[:, ::-1])
    assert topics.index("/audio") > 0 and topics[0].startswith("/sim/truth/")  # the truth of a block first
