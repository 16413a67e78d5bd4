"""The closed loop in the simulated room: determinism, replay by `track`, and reaching the goal,
asserted from the simulator's truth, not from the controller's own view."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from soundservo.log.reader import LogReader
from soundservo.sim.loop import SimRun
from soundservo.sim.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "data" / "scenarios"
A = 0.31 / 343


def _by_topic(path):
    out: dict[str, list] = {}
    for m in LogReader(path):
        out.setdefault(m.topic, []).append(m)
    return out


@pytest.fixture(scope="module")
def paper_a_log(tmp_path_factory):
    from click.testing import CliRunner

    from soundservo.cli.main import cli

    path = tmp_path_factory.mktemp("sim") / "a.mcap"
    res = CliRunner().invoke(cli, ["sim", str(SCENARIOS / "paper-a.toml"), "--duration", "6", "-o", str(path)])
    assert res.exit_code == 0, res.output
    return path


def test_paper_a_faces_the_source(paper_a_log):
    truth = [m.record for m in LogReader(paper_a_log, topics={"/sim/truth/tdoa"})]
    bearings = np.degrees(np.arcsin(np.clip([t.tdoa[0] / A for t in truth], -1, 1)))
    assert abs(bearings[0]) > 20  # the seed's start heading is well off the source
    t = np.array([r.stamp for r in truth]) * 1e-9
    last_second = bearings[t > t[-1] - 1.0]
    assert np.all(np.abs(last_second) < 5.0), last_second  # converged and held, from the truth


def test_log_holds_every_live_topic_and_the_truth(paper_a_log):
    topics = _by_topic(paper_a_log)
    for name in ("/audio", "/tdoa/peaks", "/tdoa/init", "/track", "/cmd_vel", "/odom", "/tf",
                 "/sim/truth/robot", "/sim/truth/sources", "/sim/truth/tdoa"):  # fmt: skip
        assert name in topics, name
    steps = len(topics["/tdoa/peaks"])
    assert len(topics["/sim/truth/tdoa"]) >= steps - 1  # truth at least once per control step
    assert len(topics["/audio"]) == 10 * steps
    # odometry and the simulator's pose agree: the robot in the loop is the one that moved
    odom, truth = topics["/odom"][-1].record, topics["/sim/truth/robot"][-1].record
    assert math.hypot(odom.x - truth.x, odom.y - truth.y) < 0.05


def test_same_seed_same_log(tmp_path):
    s = load_scenario(SCENARIOS / "paper-a.toml")
    a = list(SimRun(s, duration=1.0).messages())
    b = list(SimRun(s, duration=1.0).messages())
    assert len(a) == len(b) and all(x == y for x, y in zip(a, b, strict=True))
    import dataclasses

    c = list(SimRun(dataclasses.replace(s, seed=7), duration=1.0).messages())
    assert any(x != y for x, y in zip(a, c, strict=False))  # another seed: another start heading, noise


def test_track_replays_the_sim_log(paper_a_log, tmp_path, run_cli):
    replay = tmp_path / "replay.mcap"
    res = run_cli("track", paper_a_log, "--init", paper_a_log, "--desired", "0", "--no-passthrough", "-o", replay)
    assert res.exit_code == 0, res.output
    sim = [m.record for m in LogReader(paper_a_log, topics={"/track"})]
    again = [m.record for m in LogReader(replay, topics={"/track"})]
    assert len(sim) > 50 and len(again) == len(sim)
    assert all(a == b for a, b in zip(sim, again, strict=True))


def test_bad_scenario(run_cli, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS / "paper-a.toml").read_text().replace("rt60 = 0.58", "rt60 = -1"))
    res = run_cli("sim", bad, "-o", tmp_path / "x.mcap")
    assert res.exit_code == 2 and "bad.toml" in res.stderr and "rt60" in res.stderr
    assert not (tmp_path / "x.mcap").exists()
