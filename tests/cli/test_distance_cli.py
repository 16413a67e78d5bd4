"""`soundservo distance` and `servo --distance-desired/--distance-from` (issue 17 on the command line)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from soundservo.log.reader import LogReader
from soundservo.stages.base import run_stage
from soundservo.stages.distance import DistanceStage

SCENARIOS = Path(__file__).resolve().parents[2] / "data" / "scenarios"


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    from click.testing import CliRunner

    from soundservo.cli.main import cli

    path = tmp_path_factory.mktemp("dist") / "a.mcap"
    res = CliRunner().invoke(cli, ["sim", str(SCENARIOS / "paper-a.toml"), "--duration", "3", "-o", str(path)])
    assert res.exit_code == 0, res.output
    return path


def test_distance_command_is_the_stage_on_the_logs_audio(run_cli, sim_log, tmp_path):
    out = tmp_path / "d.mcap"
    res = run_cli("distance", sim_log, "-o", out)
    assert res.exit_code == 0, res.output
    got = [m.record for m in LogReader(out, topics={"/distance"})]
    audio = [m for m in LogReader(sim_log, topics={"/audio"})]
    want = [m.record for m in run_stage(DistanceStage(), audio)]
    assert len(got) > 40 and got == want  # one per 53 ms window, the stage's own values
    assert all(np.isfinite(r.drr) for r in got[20:])  # after the smoothing's first second
    topics = {m.topic for m in LogReader(out)}
    assert {"/audio", "/tdoa/peaks", "/distance"} <= topics  # its input passed through


def test_servo_takes_the_goal_distance_from_a_goal_log(run_cli, sim_log, tmp_path):
    feature = tmp_path / "d.mcap"
    assert run_cli("distance", sim_log, "-o", feature).exit_code == 0
    run = tmp_path / "r.mcap"
    res = run_cli("servo", feature, "--robot", "sim", "--desired", "0", "--distance-from", feature, "-o", run)
    assert res.exit_code == 0, res.output
    values = [m.record.value for m in LogReader(feature, topics={"/distance"}) if np.isfinite(m.record.value)]
    reader = LogReader(run)
    list(reader)
    params = next(json.loads(dict(v)["parameters"]) for n, v in reader.metadata if dict(v).get("stage") == "servo")
    assert params["distance"]["servo"] is True and params["distance"]["desired"] == pytest.approx(np.median(values))
    # a goal log without the feature, or both goals at once, is refused before any output
    args = ("servo", feature, "--robot", "sim", "--desired", "0")
    res = run_cli(*args, "--distance-from", sim_log, "-o", tmp_path / "x")
    assert res.exit_code == 2 and "no /distance values" in res.stderr and not (tmp_path / "x").exists()
    res = run_cli("servo", feature, "--robot", "sim", "--desired", "0", "--distance-desired", "-2",
                  "--distance-from", feature, "-o", tmp_path / "y")  # fmt: skip
    assert res.exit_code == 2 and not (tmp_path / "y").exists()
