"""The closed loop in the simulated room: determinism, replay by `track`, and reaching the goal,
asserted from the simulator's truth, not from the controller's own view."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from soundservo.log import topics
from soundservo.log.reader import LogReader
from soundservo.sim.loop import SimRun, desired_from_goal_pose, sim_config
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
    # one window per step (850 samples at 16 kHz = 2550 at 48 kHz), in whole 256-sample frames
    assert abs(len(topics["/audio"]) * 256 - steps * 2550) <= 2 * 2560
    # odometry and the simulator's pose agree: the robot in the loop is the one that moved
    odom, truth = topics["/odom"][-1].record, topics["/sim/truth/robot"][-1].record
    assert math.hypot(odom.x - truth.x, odom.y - truth.y) < 0.05


def test_same_seed_same_log(tmp_path):
    s = load_scenario(SCENARIOS / "paper-a.toml")
    a = list(SimRun(s, duration=1.0).messages())
    b = list(SimRun(s, duration=1.0).messages())
    assert len(a) == len(b) and all(x == y for x, y in zip(a, b, strict=True))
    c = list(SimRun(dataclasses.replace(s, seed=7), duration=1.0).messages())
    assert any(x != y for x, y in zip(a, c, strict=False))  # another seed: another start heading, noise


def test_track_replays_the_sim_log(paper_a_log, tmp_path, run_cli):
    replay = tmp_path / "replay.mcap"
    # no --config: `track` takes the run's tracker settings from the log; run at the paper preset,
    # whose tracker is not the default, it still replays the default preset's run
    res = run_cli("track", paper_a_log, "--init", paper_a_log, "--desired", "0", "--no-passthrough", "--preset",
                  "paper", "-o", replay)  # fmt: skip
    assert res.exit_code == 0, res.output
    sim = [m.record for m in LogReader(paper_a_log, topics={"/track"})]
    again = [m.record for m in LogReader(replay, topics={"/track"})]
    assert len(sim) > 50 and len(again) == len(sim)
    assert all(a == b for a, b in zip(sim, again, strict=True))
    # and an option still changes them: the paper's tracker instead gives another /track
    other = tmp_path / "paper.mcap"
    res = run_cli("track", paper_a_log, "--init", paper_a_log, "--desired", "0", "--filter", "paper", "-o", other)
    assert res.exit_code == 0, res.output
    changed = [m.record for m in LogReader(other, topics={"/track"})]
    assert any(a != b for a, b in zip(sim, changed, strict=True))


def test_bad_scenario(run_cli, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS / "paper-a.toml").read_text().replace("rt60 = 0.58", "rt60 = -1"))
    res = run_cli("sim", bad, "-o", tmp_path / "x.mcap")
    assert res.exit_code == 2 and "bad.toml" in res.stderr and "rt60" in res.stderr
    assert not (tmp_path / "x.mcap").exists()


# ------------------------------------------------------------------ the robust preset, from the truth


def _truth_bearing_error(messages, d_x: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t s, |bearing error| deg of the source seen from M, source moving?) per truth sample."""
    robot = [m.record for m in messages if m.topic == "/sim/truth/robot"]
    src = np.array([m.record.poses[0][:2] for m in messages if m.topic == "/sim/truth/sources"])
    pose = np.array([(r.x, r.y, r.theta) for r in robot])
    t = np.array([r.stamp for r in robot]) * 1e-9
    mx, my = pose[:, 0] + d_x * np.cos(pose[:, 2]), pose[:, 1] + d_x * np.sin(pose[:, 2])
    b = np.arctan2(src[:, 1] - my, src[:, 0] - mx) - pose[:, 2]
    err = np.degrees(np.abs(np.arctan2(np.sin(b), np.cos(b))))
    moving = np.r_[False, np.linalg.norm(np.diff(src, axis=0), axis=1) > 1e-4]
    return t, err, moving


def test_paper_a_keeps_facing_the_walking_source():
    """The shipped preset: converged before the source walks (6 s), then the bearing error from the
    truth stays small along the first leg (1.3 m at 0.25 m/s, about 10 deg/s seen from the robot)."""
    s = load_scenario(SCENARIOS / "paper-a.toml")
    messages = [m for m in SimRun(s, duration=12.0).messages() if m.topic.startswith("/sim/truth")]
    t, err, moving = _truth_bearing_error(messages)
    assert np.all(err[(t > 5.0) & (t < 6.0)] < 5.0)  # facing the still source
    lag = err[moving & (t > 6.5)]
    assert lag.size > 50
    # measured (seed 1): mean 4.0 deg, 95th percentile 10.8 deg; the paper's tracker: 20-70 deg (bench)
    assert np.percentile(lag, 95) < 15.0 and lag.mean() < 6.0, (np.percentile(lag, 95), lag.mean())


@pytest.fixture(scope="module")
def paper_b():
    """paper-b with its tau* filled in: init-cluster at the goal pose, computed once for this module's two
    35 s runs (SimRun computes it the same way, with the same config, when the scenario leaves it out)."""
    s = load_scenario(SCENARIOS / "paper-b.toml")
    assert s.task.desired_tdoa is None  # taken from the goal pose, as the runs below would take it
    config = sim_config(s)
    desired = desired_from_goal_pose(s, config.tdoa, config.init_cluster, 48000)
    return dataclasses.replace(s, task=dataclasses.replace(s.task, desired_tdoa=desired))


def test_paper_b_reaches_tau_star_from_a_good_init(paper_b):
    """paper-b's tracker and control law with the preset: started on the true TDOAs, the robot ends
    with every true TDOA within one sample (62.5 us) of tau*, tau* taken at the goal pose."""
    s = paper_b
    start = tuple(np.sort(s.true_tdoa(s.start_pose(), 0.0)))
    run = SimRun(s, duration=35.0, initial_tdoa=start)
    truth = [m.record for m in run.messages() if m.topic == "/sim/truth/tdoa"]
    final = truth[-1]
    assert np.all(np.abs(final.tdoa - final.desired) < 62.5e-6), (final.tdoa - final.desired) * 1e6
    assert final.desired[0] == pytest.approx(-final.desired[1], abs=30e-6)  # tau1* = -tau2*


def test_paper_b_reaches_its_goal_with_its_own_init(paper_b):
    """The whole loop: the init at the start pose takes a reflection cluster for the bursts here
    (seed 1: +454 us where the bursts are at -586 us); the motion-consistency test moves the track
    onto them while the robot approaches, and the true TDOAs end within one sample of tau*."""
    s = paper_b
    truth = [m.record for m in SimRun(s, duration=35.0).messages() if m.topic == "/sim/truth/tdoa"]
    assert np.all(np.abs(truth[-1].tdoa - truth[-1].desired) < 62.5e-6), (truth[-1].tdoa - truth[-1].desired) * 1e6


def test_the_scenarios_stage_tables_and_a_config_file_reach_the_stages(tmp_path, run_cli):
    s = load_scenario(SCENARIOS / "paper-a.toml")
    run = SimRun(s, duration=0.2)  # the scenario names the default preset
    assert run.tdoa.pooling == "sum" and run.config.servo.inputs == s.task.tables["servo"]["inputs"] == "omega"
    assert run.config.track.filter == "grid" and run.config.track.min_score == 0.35
    params = run.parameters()
    assert params["preset"] == "default" and params["tdoa"]["pooling"] == "sum"
    assert params["track"]["grid"]["gate_confidence"] == 0.44 and params["track"]["nearest"]["reacquire_windows"] == 10
    paper = SimRun(s, duration=0.2, preset="paper")
    assert (paper.tdoa.pooling, paper.config.track.filter, paper.config.servo.inputs) == ("max", "paper", "omega")
    config = tmp_path / "c.toml"
    config.write_text('[tdoa]\npooling = "max"\n[track]\nfilter = "paper"\ngate = 1.5\n[servo]\ngain_scale = 3.0\n')
    out = tmp_path / "x.mcap"
    res = run_cli("sim", SCENARIOS / "paper-a.toml", "--duration", "0.5", "--config", config, "-o", out)
    assert res.exit_code == 0, res.output
    from soundservo.analysis.metrics import load_log

    d = load_log(out)
    assert d.parameter("tdoa.pooling") == "max" and d.parameter("track.filter") == "paper"
    assert d.parameter("servo.gain_scale") == 3.0 and d.parameter("track.min_score") == 0.35
    config.write_text("[trak]\ngate = 2\n")
    res = run_cli("sim", SCENARIOS / "paper-a.toml", "--config", config, "-o", tmp_path / "y.mcap")
    assert res.exit_code == 2 and "c.toml" in res.stderr and "trak" in res.stderr
    assert not (tmp_path / "y.mcap").exists()


def test_a_step_batched_tdoa_gives_the_peaks_of_ten_frames_at_the_step_end():
    """SimRun batches a step's frames into the TDOA stage (its resampler costs per call): same peaks,
    and peaks come out only with a step's last frame. (A window that ends with a step needs the
    resampler's look-ahead, so it comes out one step later: a 53 ms delay of the loop.)"""
    from soundservo.stages.capture import CaptureConfig, CaptureStage
    from soundservo.stages.tdoa import TdoaConfig, TdoaStage

    s = load_scenario(SCENARIOS / "paper-b.toml")
    r = s.renderer(rate=48000)
    cap = CaptureStage(48000, 2, CaptureConfig())
    one, batched = TdoaStage(TdoaConfig()), TdoaStage(TdoaConfig(), batch=2560)
    a, b = [], []
    for k in range(12):
        frames = cap.push(r.render(k * 2560, 2560, s.start_pose(), s.source_positions(0.0)))
        a += [p for f in frames for p in one.process(f)]
        out = [batched.process(f) for f in frames]
        assert all(not o for o in out[:-1])  # nothing before the step's last frame
        b += out[-1]
    assert len(a) == len(b) >= 11 and all(x == y for x, y in zip(a, b, strict=True))


def test_each_window_is_acted_on_within_a_frame_of_its_end(paper_a_log):
    """The loop's steps end with the frame that completes a window (resampler look-ahead included):
    every window's peaks and command come out before the next step's audio, at most one 256-sample
    frame (5.3 ms) plus the look-ahead after the window's last sample. Fixed 2560-sample steps drifted
    against the 2550-sample windows, and a window waited up to 53 ms for the next step."""
    last_audio_end, waits, windows_per_step, in_step = None, [], [], 0
    for m in LogReader(paper_a_log):
        if m.topic == topics.TRUTH_ROBOT:  # one per step, before its audio
            windows_per_step.append(in_step)
            in_step = 0
        elif m.topic == "/audio":
            last_audio_end = m.record.end
        elif m.topic == "/tdoa/peaks":
            in_step += 1
            waits.append((last_audio_end - m.record.stamp) * 1e-9)
    assert len(waits) > 100
    assert max(waits) < 256 / 48000 + 1e-3 and min(waits) >= 0.0
    assert set(windows_per_step[1:]) == {1}  # exactly one window per step


def test_window_blocks_end_where_the_tdoa_stage_completes_a_window():
    """window_blocks against the TDOA stage itself: feeding each block frame by frame, the window
    comes out with the block's last frame and not before."""
    from soundservo.sim.loop import window_blocks
    from soundservo.stages.capture import CaptureConfig, CaptureStage
    from soundservo.stages.tdoa import TdoaConfig, TdoaStage

    rng = np.random.default_rng(0)
    cap, stage = CaptureStage(48000, 2, CaptureConfig()), TdoaStage(TdoaConfig())
    blocks = list(window_blocks(TdoaConfig(), 48000, 256, 48000 * 3))
    assert sum(n for _, n in blocks) >= 48000 * 3 and all(n % 256 == 0 for _, n in blocks)
    for start, n in blocks[:-1]:
        out = [stage.process(f) for f in cap.push(rng.normal(0, 0.1, (n, 2)))]
        assert [len(o) for o in out] == [0] * (len(out) - 1) + [1], start


def test_realtime_streams_audio_at_the_pace_of_a_sound_card():
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "soundservo", "sim", str(SCENARIOS / "paper-a.toml"), "--realtime", "--duration", "1.5",
         "-o", "-"],
        stdout=subprocess.PIPE,
    )  # fmt: skip
    arrivals = []
    t0 = None
    for msg in LogReader(proc.stdout):
        if msg.topic == "/audio":
            now = time.monotonic()
            t0 = t0 if t0 is not None else now - msg.log_time * 1e-9
            arrivals.append((msg.log_time * 1e-9, now - t0))
    assert proc.wait(timeout=60) == 0
    sample_t, wall_t = np.array(arrivals).T
    assert sample_t[-1] > 1.4
    # the frames arrive over the run's time, not all at once (unpaced, 1.5 s take ~0.2 s); a loaded
    # machine only delays arrivals, so the bound allows the first one to come up to 0.7 s late
    assert wall_t[-1] - wall_t[0] >= 0.5 * (sample_t[-1] - sample_t[0])
