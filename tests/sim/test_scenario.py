"""Scenarios: the shipped files, motion, random start, and errors that name the file and the key."""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.sim.acoustics import RenderOptions
from soundservo.sim.geometry import bearing, mic_midpoint
from soundservo.sim.scenario import Motion, Waypoint, load_scenario, parse_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "data" / "scenarios"
SHIPPED = sorted(SCENARIOS.glob("*.toml"))


def _data(name: str = "paper-a") -> dict:
    return tomllib.loads((SCENARIOS / f"{name}.toml").read_text())


# ------------------------------------------------------------------------------ the shipped files


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_scenario_loads_and_renders(path: Path) -> None:
    s = load_scenario(path)
    r = s.renderer(rate=16000, options=RenderOptions(tail_length=0.3))
    pose = s.start_pose()
    y = r.render(0, 853, pose, s.source_positions(0.0))
    assert y.shape == (853, 2) and np.all(np.isfinite(y)) and np.std(y) > 0
    assert len(s.true_tdoa(pose, 0.0)) == len(s.sources)


def test_paper_a_is_the_papers_first_experiment() -> None:
    s = load_scenario(SCENARIOS / "paper-a.toml")
    assert (s.room.rt60, s.room.snr_db) == (0.58, 20.0)
    assert len(s.sources) == 1 and s.task.desired_tdoa == (0.0,)
    assert s.robot.heading is None  # randomly oriented
    assert math.dist(s.robot.position, s.source_positions(0.0)[0]) == pytest.approx(1.5)
    assert any(n.signal.kind == "fan" for n in s.noises)
    # the source moves after a few seconds, to one side and to other distances
    m0 = mic_midpoint(s.start_pose(), s.robot.d_x)
    dists = [math.dist(m0, s.source_positions(t)[0]) for t in np.arange(0, s.task.duration, 0.5)]
    assert s.sources[0].motion.position(5.0).tolist() == s.sources[0].motion.position(0.0).tolist()
    assert max(dists) - min(dists) > 0.8


def test_paper_b_goal_pose_gives_tau1_minus_tau2_at_alpha1_50_deg() -> None:
    s = load_scenario(SCENARIOS / "paper-b.toml")
    goal = s.task.goal_pose
    assert s.task.desired_tdoa is None and goal is not None
    beta = np.degrees(bearing(goal, s.source_positions(0.0), s.robot.d_x))
    np.testing.assert_allclose(beta, [40.0, -40.0], atol=0.01)  # alpha = 90 - beta = 50 and 130 deg
    tau = s.true_tdoa(goal, 0.0)
    assert tau[0] > 0 and tau[0] == pytest.approx(-tau[1], rel=1e-6)
    start = s.start_pose()
    middle = s.source_positions(0.0).mean(axis=0)
    assert 2.5 < math.dist(start[:2], middle) < 3.5
    assert {src.signal.kind for src in s.sources} == {"file", "bursts"}


def test_hard_scenario_puts_the_source_behind_the_robot() -> None:
    s = load_scenario(SCENARIOS / "hard-behind.toml")
    assert (s.room.rt60, s.room.snr_db) == (0.9, 10.0)
    beta = bearing(s.start_pose(), s.source_positions(0.0)[0], s.robot.d_x)
    assert abs(beta) > math.radians(90)


def test_fast_target_walks_near_the_robots_turn_rate_beside_a_weaker_talker() -> None:
    s = load_scenario(SCENARIOS / "fast-target.toml")
    assert len(s.sources) == 1 and s.task.desired_tdoa == (0.0,)  # one target: face it
    talker = next(n for n in s.noises if n.name == "talker")
    assert talker.signal.kind == "file" and talker.frame == "room"  # a voice, never a target
    axle = np.array(s.robot.position)
    start, end = s.sources[0].motion.start_time, s.sources[0].motion.end_time
    t = np.arange(start, end, 0.01)
    pos = s.sources[0].motion.position(t)
    angle = np.unwrap(np.arctan2(pos[:, 1] - axle[1], pos[:, 0] - axle[0]))
    rate = np.degrees(np.abs(np.gradient(angle, t)))
    speed = np.linalg.norm(np.gradient(pos, t, axis=0), axis=1)
    moving = speed > 0.5
    assert np.max(speed) < 1.0 + 1e-6 and np.mean(np.abs(speed[moving] - 1.0) < 0.01) > 0.97  # 1 m/s, corners
    ranges = np.linalg.norm(pos - axle, axis=1)
    assert np.min(ranges) > 1.05 and np.max(ranges) < 1.55
    assert np.median(rate[moving]) == pytest.approx(38.0, abs=3.0)  # about 38 deg/s seen from the robot
    beyond = np.mean(rate[moving] > math.degrees(s.robot.max_omega))
    assert 0.0 < beyond < 0.15  # one stretch faster than the robot can turn
    # the talker is about 3 dB under the target at the microphones (direct sound, from the start)
    gap = -talker.level_db + 20 * math.log10(math.dist(talker.position, axle) / math.dist(pos[0], axle))
    assert gap == pytest.approx(3.0, abs=0.5)


# ------------------------------------------------------------------------------ motion and start


waypoint = st.builds(
    Waypoint,
    st.tuples(st.floats(0, 5), st.floats(0, 5)),
    st.floats(0.05, 1.0),
    st.floats(0, 2),
)


@given(st.tuples(st.floats(0, 5), st.floats(0, 5)), st.lists(waypoint, max_size=5), st.floats(0, 5))
def test_motion_is_continuous_respects_speeds_and_reaches_each_waypoint(start, wps, t0) -> None:
    m = Motion(start, tuple(wps), t0)
    np.testing.assert_allclose(m.position(0.0), start, atol=1e-9)
    np.testing.assert_allclose(m.position(t0), start, atol=1e-9)
    t = np.linspace(0, m.end_time + 1, 4001)
    p = m.position(t)
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
    assert np.all(speed <= max([w.speed for w in wps], default=0.0) * (1 + 1e-6) + 1e-9)
    arrive = t0
    prev = start
    for w in wps:
        arrive += math.dist(prev, w.position) / w.speed
        np.testing.assert_allclose(m.position(arrive), w.position, atol=1e-9)
        np.testing.assert_allclose(m.position(arrive + w.pause), w.position, atol=1e-9)
        arrive += w.pause
        prev = w.position
    np.testing.assert_allclose(m.position(m.end_time + 100.0), prev, atol=1e-9)


def test_random_heading_is_seeded_and_spread() -> None:
    s = load_scenario(SCENARIOS / "paper-a.toml")
    assert s.start_pose() == s.start_pose()
    headings = np.array([replace(s, seed=k).start_pose()[2] for k in range(400)])
    assert np.all((-math.pi <= headings) & (headings < math.pi))
    counts, _ = np.histogram(headings, bins=4, range=(-math.pi, math.pi))
    assert counts.min() > 70  # uniform: 100 expected per quarter


def test_signal_paths_are_relative_to_the_scenario_file(tmp_path: Path) -> None:
    s = load_scenario(SCENARIOS / "paper-a.toml")
    assert s.sources[0].signal.path == (SCENARIOS.parent / "speech" / "librispeech_198-209-0000.ogg")
    (tmp_path / "x.toml").write_text((SCENARIOS / "paper-a.toml").read_text())
    with pytest.raises(BadInput, match=r"x\.toml: \[source 1\] signal: no such file"):
        load_scenario(tmp_path / "x.toml")


# ------------------------------------------------------------------------------ errors


def _set(data: dict, dotted: str, value: object) -> dict:
    d = copy.deepcopy(data)
    *path, last = dotted.split(".")
    node = d
    for k in path:
        node = node[int(k)] if k.isdigit() else node.setdefault(k, {})
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return d


_DELETE = object()


@pytest.mark.parametrize(
    ("dotted", "value", "message"),
    [
        ("room.rt60", -1.0, r"\[room\] rt60: must be > 0"),
        ("room.rt60", 0.02, r"\[room\] rt60: .*cannot have rt60"),
        ("room.size", [6.0, 5.0], r"\[room\] size: must be 3 numbers"),
        ("room.snr_db", "loud", r"\[room\] snr_db: must be a number"),
        ("room.snr_db", _DELETE, r"\[room\] snr_db: missing"),
        ("room.colour", "red", r"\[room\] colour: unknown key"),
        ("robot.position", [0.1, 1.0], r"\[robot\] position: .*outside the room"),
        ("robot.heading_deg", "north", r"\[robot\] heading_deg: must be a number"),
        ("robot.d", 0.0, r"\[robot\] d: must be > 0"),
        ("source.0.position", [9.0, 1.0], r"\[source 1\] position: .*outside the room"),
        ("source.0.height", 4.0, r"\[source 1\] height: must be inside the room's height"),
        ("source.0.waypoint.1.speed", 0, r"\[source 1.waypoint 2\] speed: must be > 0"),
        ("source.0.spurts", [4.0], r"\[source 1\] spurts: must be 2 numbers"),
        ("source.0.spurts", [0.0, 3.0], r"\[source 1\] spurts: must be \[on > 0, off >= 0\] s"),
        ("source.0.spurts", [4.0, -1.0], r"\[source 1\] spurts: must be \[on > 0, off >= 0\] s"),
        ("noise.0.kind", "jet", r"\[noise 1\] kind: must be 'bursts' or 'fan'"),
        ("noise.0.frame", "world", r"\[noise 1\] frame: must be 'room' or 'robot'"),
        ("task.desired_tdoa_us", [0.0, 1.0], r"\[task\] desired_tdoa_us: must be 1 numbers"),
        ("task.desired", "from_goal_pose", r"\[task\] goal_pose: missing"),
        ("task.control.gain", "paper", r"\[task\] control: unknown key"),
        ("task.servo.gains", [1, 2], r"\[task.servo\]: unknown setting 'gains'"),
        ("task.servo.gain", "fast", r"\[task.servo\]: gain: expected one of 'paper', 'adaptive', 'constant'"),
        ("task.servo.l_hat", 2.0, r"\[task.servo\] l_hat: set it once in \[task.model\]"),
        ("task.model.d_x", 0.2, r"\[task.model\] d_x: the simulated robot's; set it in \[robot\]"),
        ("task.tdoa.poolng", "sum", r"\[task.tdoa\]: unknown setting 'poolng'"),
        ("task.tdoa.pooling", "avg", r"\[task.tdoa\]: pooling: expected one of 'max', 'sum', got 'avg'"),
        ("task.track.gate", "wide", r"\[task.track\]: gate: expected a number"),
        ("task.track.filter", "ukf", r"\[task.track\]: filter: expected one of 'paper', 'alpha-beta', 'kalman'"),
        ("task.track.nearest.reacquire_count", 0, r"\[task.track.nearest\]: reacquire_count must be >= 1"),
        ("task.track.grid.sigma", 0, r"\[task.track.grid\]: sigma must be > 0"),
        ("task.track.grid", 3, r"\[task.track.grid\] must be a table"),
        ("task.track.max_lost", 3, r"\[task.track\] max_lost is no longer a setting \(a named constant now"),
        ("task.track.gate_size", 3, r"\[task.track\]: unknown setting 'gate_size'"),
        ("task.tdaa.pooling", "sum", r"\[task\] tdaa: unknown key"),
        ("preset", "robust", r"unknown preset 'robust' \(known: default, paper\)"),
        ("seed", -3, r"seed: must be an integer"),
        ("source", [], r"source: a scenario needs at least one"),
    ],
)
def test_bad_values_raise_bad_input_naming_file_and_key(dotted, value, message) -> None:
    with pytest.raises(BadInput, match=r"paper-a\.toml: " + message):
        parse_scenario(_set(_data(), dotted, value), SCENARIOS / "paper-a.toml")


def test_unreadable_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match=r"nope\.toml: cannot read scenario"):
        load_scenario(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[room\nsize = 3")
    with pytest.raises(BadInput, match=r"bad\.toml: not valid TOML"):
        load_scenario(tmp_path / "bad.toml")


_leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-5, 20), st.floats(allow_nan=True), st.text(max_size=4),
    st.lists(st.floats(-1, 10), max_size=4),
)  # fmt: skip


def _paths(d: object, prefix: str = "") -> list[str]:
    if isinstance(d, dict):
        own = [prefix[:-1]] if prefix else []
        return [q for k, v in d.items() for q in _paths(v, f"{prefix}{k}.")] + own
    if isinstance(d, list):
        return [q for i, v in enumerate(d) for q in _paths(v, f"{prefix}{i}.")] + [prefix[:-1]]
    return [prefix[:-1]]


PATHS = sorted(set(_paths(_data())))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(PATHS), _leaves), min_size=1, max_size=3))
def test_any_mutation_gives_a_scenario_or_bad_input(mutations) -> None:
    """The parser never lets another exception out, whatever value lands on whatever key."""
    data = _data()
    for dotted, value in mutations:
        try:
            data = _set(data, dotted, value)
        except (KeyError, IndexError, TypeError, ValueError, AttributeError):
            continue  # the path no longer exists after an earlier mutation (e.g. its parent became None)
    try:
        parse_scenario(data, SCENARIOS / "paper-a.toml")
    except BadInput as err:
        assert "paper-a.toml" in str(err)


def test_stage_tables_are_kept_as_written_and_default_to_empty() -> None:
    s = load_scenario(SCENARIOS / "paper-b.toml")
    assert s.task.preset == "default" and dict(s.task.tables["servo"]) == {"inputs": "u-omega", "max_u": 0.15,
                                                                            "max_omega": 0.35}  # fmt: skip
    data = _data()
    del data["task"]["servo"], data["preset"]
    bare = parse_scenario(data, SCENARIOS / "paper-a.toml")
    assert dict(bare.task.tables) == {} and bare.task.preset is None


def test_goal_pose_may_come_with_stated_tdoas() -> None:
    """approach.toml: tau* stated, the goal pose only for the distance feature's s* (issue 17)."""
    s = load_scenario(SCENARIOS / "approach.toml")
    assert s.task.desired_tdoa == (0.0,)
    assert s.task.goal_pose == pytest.approx((3.499, 3.269, math.radians(35.0)))


# ------------------------------------------------------------------------------ the edge rooms


def test_the_pausing_talker_is_silent_between_spurts_at_the_microphones() -> None:
    """pauses.toml: 4 s heard, 3 s silent. Rendered (sources only, no noises, no sensor noise), the
    microphones' level 1 s into a pause is the reverberation's tail, far under the level while heard."""
    s = load_scenario(SCENARIOS / "pauses.toml")
    assert s.sources[0].spurts == (4.0, 3.0)
    quiet = replace(s, noises=(), room=replace(s.room, snr_db=200.0))
    r, pose, rate = quiet.renderer(rate=16000, options=RenderOptions(tail_length=1.0)), s.start_pose(), 16000
    y = r.render(0, 7 * rate, pose, s.source_positions(0.0))
    heard, silent = np.mean(y[rate : 3 * rate] ** 2), np.mean(y[5 * rate : 7 * rate] ** 2)
    assert 10 * np.log10(heard / silent) > 30.0  # RT60 0.58 s: 60 dB per 0.58 s, 1 s after the stop


def test_the_competing_talker_is_a_noise_not_a_source_of_the_task() -> None:
    """competing-talker.toml: one target (K = 1, one tau*); the other voice is a speech file in [[noise]]."""
    s = load_scenario(SCENARIOS / "competing-talker.toml")
    assert len(s.sources) == 1 and s.task.desired_tdoa == (0.0,)
    other = next(n for n in s.noises if n.name == "other-talker")
    assert other.signal.path is not None and other.signal.path.suffix == ".wav"
    assert other.level_db == s.sources[0].level_db - 6.0


EDGE = ("far-reverberant", "far-walking", "competing-talker", "pauses")


@pytest.mark.parametrize("name", EDGE)
def test_each_edge_room_runs_its_closed_loop(name: str) -> None:
    """A second of each runs: every window gives its peaks and its truth."""
    from soundservo.log.topics import PEAKS, TRUTH_TDOA
    from soundservo.sim.loop import SimRun

    topics = [m.topic for m in SimRun(load_scenario(SCENARIOS / f"{name}.toml"), duration=1.0).messages()]
    assert topics.count(PEAKS) == topics.count(TRUTH_TDOA) >= 18


def test_far_reverberant_is_the_edge_room() -> None:
    """far-reverberant.toml: RT60 1.5 s, 0 dB SNR, 9 x 7 m, the talker 3.8-4.0 m away walking at 0.3 m/s."""
    s = load_scenario(SCENARIOS / "far-reverberant.toml")
    assert (s.room.rt60, s.room.snr_db, s.room.size[:2]) == (1.5, 0.0, (9.0, 7.0))
    m = s.sources[0].motion
    t = np.linspace(0.0, m.end_time, 2001)
    ranges = np.hypot(*(m.position(t) - np.asarray(s.robot.position)).T)
    assert ranges.min() > 3.79 and ranges.max() < 4.03
    assert {w.speed for w in m.waypoints} == {0.3} and s.robot.heading is None
