"""Pass-through replaces the topics a stage writes: a stage run again on a log that holds its own
topics leaves one copy of each (its own), never two runs on one channel."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import soundfile as sf

from soundservo.log.reader import LogReader

A = 0.31 / 343


def _counts(path) -> Counter:
    return Counter(m.topic for m in LogReader(path))


def _records(path, topic):
    return [m.record for m in LogReader(path, topics={topic})]


def test_tdoa_again_replaces_the_peaks(run_cli, tmp_path):
    rng = np.random.default_rng(5)
    s = 0.1 * rng.standard_normal(48000 + 10)
    wav = tmp_path / "in.wav"
    sf.write(wav, np.stack([s[10:], s[:-10]], axis=1), 48000, subtype="PCM_16")
    audio, once, twice = tmp_path / "a.mcap", tmp_path / "p1.mcap", tmp_path / "p2.mcap"
    assert run_cli("capture", "--wav", wav, "-o", audio).exit_code == 0
    assert run_cli("tdoa", audio, "-o", once).exit_code == 0
    three = tmp_path / "three.toml"
    three.write_text("[tdoa]\npeaks = 3\n")
    res = run_cli("tdoa", once, "--config", three, "-o", twice)
    assert res.exit_code == 0, res.output
    first, second = _counts(once), _counts(twice)
    assert second == first and second["/tdoa/peaks"] == 18  # 1 s / 53.3 ms, once
    assert all(len(p.tdoa) <= 3 for p in _records(twice, "/tdoa/peaks"))  # and they are the new run's


def test_init_cluster_again_replaces_the_init(run_cli, peaks_log, tmp_path):
    once, twice = tmp_path / "i1.mcap", tmp_path / "i2.mcap"
    assert run_cli("init-cluster", peaks_log, "-o", once).exit_code == 0
    res = run_cli("init-cluster", once, "--windows", "20", "-o", twice)
    assert res.exit_code == 0, res.output
    assert _counts(twice) == {"/tdoa/peaks": 60, "/tdoa/init": 1}
    assert [i.windows for i in _records(twice, "/tdoa/init")] == [20]


def test_track_again_replaces_the_track(run_cli, peaks_log, tmp_path):
    init, once, twice = tmp_path / "i.mcap", tmp_path / "t1.mcap", tmp_path / "t2.mcap"
    assert run_cli("init-cluster", peaks_log, "-o", init).exit_code == 0
    assert run_cli("track", init, "--init", init, "--desired", "0", "-o", once).exit_code == 0
    res = run_cli("track", once, "--init", init, "--desired", "1e-4", "-o", twice)
    assert res.exit_code == 0, res.output
    assert _counts(once) == _counts(twice) and _counts(twice)["/track"] == 21
    assert {round(float(d[0]), 9) for d in (t.desired for t in _records(twice, "/track"))} == {1e-4}


def test_servo_again_drives_one_robot(run_cli, peaks_log, tmp_path):
    once, twice, logged = tmp_path / "r1.mcap", tmp_path / "r2.mcap", tmp_path / "r3.mcap"
    assert run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "-o", once).exit_code == 0
    res = run_cli("servo", once, "--robot", "sim", "--desired", "0", "-o", twice)
    assert res.exit_code == 0, res.output
    first = _counts(once)
    assert set(first) == {"/tdoa/peaks", "/tdoa/init", "/track", "/cmd_vel", "/odom", "/tf"}
    assert _counts(twice) == first  # one robot on /cmd_vel, /odom, /tf; one /track, one /tdoa/init
    # given an init, servo does not write /tdoa/init, so the input's passes through; with no robot
    # there is no odometry, and the first run's is not passed off as this one's
    res = run_cli("servo", once, "--robot", "none", "--init", once, "--desired", "0", "-o", logged)
    assert res.exit_code == 0, res.output
    assert _counts(logged) == {"/tdoa/peaks": 60, "/tdoa/init": 1, "/track": 60, "/cmd_vel": 60}


@pytest.mark.parametrize("command", ["tdoa", "init-cluster", "track", "servo"])
def test_help_says_it(run_cli, command):
    assert "replaced" in " ".join(run_cli(command, "--help").output.split())
