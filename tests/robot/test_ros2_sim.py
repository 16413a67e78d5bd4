"""`sim --serve-ros2` is a ROS 2 robot: the README's chain through DDS closes the loop (the world's
truth says the robot turned to face the speaker), in a private network namespace.

All three stages start at once, as a shell runs them; the world waits for the controller's cmd_vel
publisher before its audio starts, and the controller waits for the world's odometry. The robot
moves on the world's clock, so what is asserted does not depend on the machine's speed."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from soundservo.log.reader import LogReader
from tests.robot.ros2_peer import HANG, in_netns, netns_env

ROOT = Path(__file__).resolve().parents[2]
A = 0.31 / 343
# The test's additions to the README's chain: a short world, and (a loaded machine starts three Pythons
# and DDS discovery slowly) as long a wait for the first odometry as the world's for its controller.
TEST_ONLY = (" --duration 6", " --connect-timeout 60")
CHAIN = ("soundservo sim data/scenarios/paper-a.toml --serve-ros2 --duration 6 -o - | soundservo tdoa - -o - | "
         "soundservo servo - --robot ros2 --desired 0 --connect-timeout 60 -o {out}")  # fmt: skip


def test_the_readme_shows_the_chain_this_test_runs() -> None:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```\n(pip install[^\n]*)\n(soundservo sim [^`]*--serve-ros2[^`]*)```", text)
    assert block, "the README's ROS 2 chain is missing"
    chain = CHAIN
    for option in TEST_ONLY:
        chain = chain.replace(option, "")
    assert " ".join(block.group(2).split()) == chain.format(out="run.mcap")


@in_netns
def test_the_chain_through_dds_faces_the_speaker(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    env = {**netns_env(), "PATH": f"{Path(sys.executable).parent}:{netns_env()['PATH']}"}
    script = CHAIN.format(out=out) + "\necho status ${PIPESTATUS[*]} >&2\n"
    res = subprocess.run(["bash", "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=HANG)
    assert "status 0 0 0" in res.stderr, res.stderr
    assert "Error" not in res.stderr and "Traceback" not in res.stderr, res.stderr
    by: dict[str, list] = {}
    for m in LogReader(out):
        by.setdefault(m.topic, []).append(m.record)
    assert {"/audio", "/tdoa/peaks", "/track", "/cmd_vel", "/odom", "/tf", "/sim/truth/tdoa"} <= set(by)
    bearings = np.degrees(np.arcsin(np.clip([t.tdoa[0] / A for t in by["/sim/truth/tdoa"]], -1, 1)))
    assert len(bearings) == 113  # the whole 6 s of world: ceil(6 * 48000 / 2560) blocks
    assert abs(bearings[0]) > 20
    assert np.all(np.abs(bearings[-10:]) < 8), bearings[-10:]  # faced the speaker, from the world's truth
    assert any(abs(c.omega) > 0.1 for c in by["/cmd_vel"])  # turned by the servo's commands, over DDS
    odom = by["/odom"]
    assert [o.stamp for o in odom] == sorted(o.stamp for o in odom)
    # the odometry that came over DDS is the world's robot: its heading change is the truth's
    truth = by["/sim/truth/robot"]
    turned = np.angle(np.exp(1j * (odom[-1].theta - odom[0].theta)))
    assert abs(np.angle(np.exp(1j * (truth[-1].theta - truth[0].theta))) - turned) < np.radians(10)
    # and `analyze` reads the run as it reads an ARCOS one: converged, facing the speaker at the end
    cmd = [sys.executable, "-m", "soundservo", "analyze", str(out), "--format", "json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=HANG, env=env)
    assert res.returncode == 0, res.stderr
    metrics = json.loads(res.stdout)["logs"][0]["metrics"]
    assert metrics["success"] == 1 and abs(metrics["final_error_deg"]) < 5, metrics
