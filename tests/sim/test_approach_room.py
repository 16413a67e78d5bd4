"""The distance feature in the simulated room (issue 17): monotone in distance for a still robot, the
fixed-gain recording, and the approach scenario's wiring (the switch, the goal's s*, the log)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from soundservo.errors import BadInput
from soundservo.log.records import Distance
from soundservo.pipeline import resolve_config
from soundservo.sim.approach import desired_distance, still_recording
from soundservo.sim.geometry import bearing, mic_midpoint
from soundservo.sim.loop import SimRun, sim_config
from soundservo.sim.scenario import load_scenario
from soundservo.stages.distance import DistanceConfig, distance_of_signal

SCENARIOS = Path(__file__).resolve().parents[2] / "data" / "scenarios"


def _facing(scenario, r: float) -> tuple[float, float, float]:
    """The axle pose with M at r (m) from the speaker on the line to the start position, facing it."""
    source, start, d_x = scenario.source_positions(0.0)[0], scenario.robot.position, scenario.robot.d_x
    toward = math.atan2(source[1] - start[1], source[0] - start[0])
    c, s = math.cos(toward), math.sin(toward)
    return (float(source[0]) - (r + d_x) * c, float(source[1]) - (r + d_x) * s, toward)


@pytest.fixture(scope="module")
def approach():
    return load_scenario(SCENARIOS / "approach.toml")


def test_feature_is_monotone_in_distance_in_the_paper_a_room(approach):
    """Still robot facing the speaker at 0.5 .. 3 m (RT60 0.58 s): the DRR, averaged over windows, falls
    with distance; the band level does not fall beyond about 1 m (the critical distance: the reverberant
    level is the same everywhere), which is why the DRR is the servo's feature."""
    drr, level = [], []
    for r in (0.5, 1.0, 2.0, 3.0):
        x = still_recording(approach, _facing(approach, r), 3.0)
        recs = [q for q in distance_of_signal(x, 48000, DistanceConfig()) if q.stamp > 1.5e9]
        drr.append(np.mean([q.drr for q in recs]))
        level.append(np.mean([q.level for q in recs]))
    assert np.all(np.diff(drr) < -0.3), drr
    assert drr[0] - drr[-1] > 4.0, drr
    assert level[1] - level[-1] < 2.5, level  # 1 m -> 3 m: far less than the 9.5 dB of a free field


def test_recording_gain_is_the_start_pose_s(approach):
    """Two poses recorded with one calibration differ in level as the geometry says; fresh renderers at
    each pose (the simulator's own normalisation of the speech to -30 dBFS) would hide that."""

    def db(x: np.ndarray) -> float:
        return 10 * math.log10(float(np.mean(x[12000:] ** 2)))  # after the first 0.25 s

    def fresh(pose: tuple[float, float, float]) -> np.ndarray:
        r, src = approach.renderer(), approach.source_positions(0.0)
        return np.concatenate([r.render(k, 2400, pose, src) for k in range(0, 48000, 2400)])

    near, far = _facing(approach, 0.5), _facing(approach, 2.9)
    fixed = db(still_recording(approach, near, 1.0)) - db(still_recording(approach, far, 1.0))
    normalised = db(fresh(near)) - db(fresh(far))
    assert fixed > 1.0 and fixed - normalised > 1.0, (fixed, normalised)


def test_switch_is_off_in_the_presets_and_on_in_the_scenario(approach):
    for preset in ("paper", "default"):
        assert resolve_config(preset=preset).distance.servo is False
    assert sim_config(approach).distance.servo is True
    assert sim_config(load_scenario(SCENARIOS / "paper-a.toml")).distance.servo is False


def test_goal_needs_a_goal_pose():
    paper_a = load_scenario(SCENARIOS / "paper-a.toml")
    with pytest.raises(BadInput, match="goal_pose"):
        desired_distance(paper_a, DistanceConfig(servo=True))


def test_run_logs_the_feature_and_takes_s_star_from_the_goal(approach):
    s = dataclasses.replace(approach, seed=3)
    run = SimRun(s, duration=2.0)
    assert run.config.distance.desired is not None and math.isfinite(run.config.distance.desired)
    assert run.parameters()["distance"]["servo"] is True
    got = [m for m in run.messages() if isinstance(m.record, Distance)]
    assert len(got) >= 35 and all(m.topic == "/distance" for m in got)
    assert run.servo.approach is not None and run.servo.approach.latest is not None


@pytest.mark.parametrize("name", ["approach", "approach-far", "approach-talker"])
def test_goal_pose_is_one_metre_in_front_of_the_speaker(name):
    """goal_pose as approach.toml measures it: M 1 m from the speaker on the line from the start, facing it."""
    s = load_scenario(SCENARIOS / f"{name}.toml")
    goal = np.array(s.task.goal_pose)
    np.testing.assert_allclose(goal, _facing(s, 1.0), atol=2e-3)
    speaker = s.source_positions(0.0)[0]
    assert math.dist(mic_midpoint(goal, s.robot.d_x), speaker) == pytest.approx(1.0, abs=2e-3)
    assert abs(math.degrees(float(bearing(goal, speaker, s.robot.d_x)))) < 0.1
    assert s.task.desired_tdoa == (0.0,) and sim_config(s).distance.servo is True


def test_edge_rooms_are_what_their_headers_say():
    far = load_scenario(SCENARIOS / "approach-far.toml")
    assert (far.room.rt60, far.room.snr_db) == (1.1, 5.0)
    assert 3.0 <= math.dist(far.robot.position, far.source_positions(0.0)[0]) <= 4.0
    talker = load_scenario(SCENARIOS / "approach-talker.toml")
    voice = [n for n in talker.noises if n.signal.path is not None and n.signal.path.suffix == ".wav"]
    assert len(voice) == 1 and voice[0].level_db == -6.0 and len(talker.sources) == 1


@pytest.mark.parametrize("name", ["approach-far", "approach-talker"])
def test_edge_rooms_run(name):
    """A short run of each (s* given, not measured, to keep it short): the feature flows, the robot turns."""
    s = dataclasses.replace(load_scenario(SCENARIOS / f"{name}.toml"), seed=5)
    run = SimRun(s, duration=1.5, layers=(("test", {"distance": {"desired": -3.0}}),))
    got = [m.record.value for m in run.messages() if isinstance(m.record, Distance)]
    assert len(got) >= 25 and np.isfinite(got).all()
    assert run.servo.approach is not None and run.servo.approach.latest is not None
