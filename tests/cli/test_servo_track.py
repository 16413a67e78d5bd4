"""`servo` with a kinematic or no robot, `track`'s bit-exact replay of it, `init-cluster`, bad inputs."""

from __future__ import annotations

import pytest

from soundservo.log.reader import LogReader
from soundservo.log.records import CmdVel, Message
from soundservo.log.writer import LogWriter

A = 0.31 / 343


def _topic(path, topic):
    return [m.record for m in LogReader(path) if m.topic == topic]


def test_servo_then_track_replays_bit_for_bit(run_cli, peaks_log, tmp_path):
    run = tmp_path / "run.mcap"
    res = run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "-o", run)
    assert res.exit_code == 0, res.output
    cmds, tracks = _topic(run, "/cmd_vel"), _topic(run, "/track")
    # 39 still windows, the 40th completes init-cluster and is the first tracked one
    assert len(cmds) == 60 and len(tracks) == 21
    assert all(c == CmdVel(0.0, 0.0) for c in cmds[:39]) and all(c.omega > 0 for c in cmds[39:])  # turn left
    assert len(_topic(run, "/odom")) == 60 and len(_topic(run, "/tdoa/peaks")) == 60  # input passed through
    replay = tmp_path / "replay.mcap"
    res = run_cli("track", run, "--init", run, "--desired", "0", "--no-passthrough", "-o", replay)
    assert res.exit_code == 0, res.output
    again = _topic(replay, "/track")
    assert len(again) == len(tracks) and all(a == b for a, b in zip(tracks, again, strict=True))


def test_servo_turns_in_place_during_a_two_source_first_step(run_cli, tmp_path, caplog, monkeypatch):
    """Two sources and no --init: the robot listens still, then turns in place (its heading read back
    from the robot's odometry, which the command feeds to the stage) and says so; --turn 0 keeps it still."""
    import math

    import numpy as np

    from soundservo.log.records import TdoaPeaks

    rng = np.random.default_rng(5)
    peaks = tmp_path / "two.mcap"
    with LogWriter(peaks) as w:
        for i in range(1, 121):
            t = i * 53_333_333
            taus = [-4e-4 + rng.normal(0, 4e-6), 3e-4 + rng.normal(0, 4e-6), *rng.uniform(-A, A, 3)]
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, taus, [0.9, 0.8, 0.2, 0.1, 0.05], A)))
    config = tmp_path / "first.toml"
    config.write_text("[init_cluster]\nmulti_windows = 20\nturn_windows = 80\n")  # 28 deg/s, under max_omega
    from soundservo.stages.servo import ServoStage

    heard = []  # what the command feeds the stage (the turn's heading comes from it)
    original = ServoStage.odometry
    monkeypatch.setattr(ServoStage, "odometry", lambda self, odom: (heard.append(odom.theta), original(self, odom)))
    runs = {}
    for turn in ("30", "0"):
        run = tmp_path / f"run-{turn}.mcap"
        caplog.clear()
        with caplog.at_level("INFO", logger="soundservo"):
            res = run_cli("servo", peaks, "--robot", "sim", "--desired", "-4e-4,3e-4", "--sources", "2", "--config",
                          config, "--turn", turn, "-o", run)  # fmt: skip
        assert res.exit_code == 0, res.output
        runs[turn] = (_topic(run, "/cmd_vel"), [o.theta for o in _topic(run, "/odom")], caplog.text)
    cmds, theta, said = runs["30"]
    assert all(c == CmdVel(0.0, 0.0) for c in cmds[:19])  # still for the first step's 20 windows
    assert all(c.u == 0.0 and c.omega != 0.0 for c in cmds[20:99])  # then the turn in place
    assert math.degrees(max(theta)) > 25 and math.degrees(min(theta)) < -25
    assert "turning in place +-30 deg and back" in said
    assert np.allclose(heard[: len(theta)], theta, rtol=0, atol=1e-12)  # every window's odometry, as logged
    # offline, init-cluster reads the servo log's /odom in the same order: the same init
    again = tmp_path / "again.mcap"
    res = run_cli("init-cluster", tmp_path / "run-30.mcap", "--sources", "2", "--config", config, "-o", again)
    assert res.exit_code == 0, res.output
    (live,), (offline,) = _topic(tmp_path / "run-30.mcap", "/tdoa/init"), _topic(again, "/tdoa/init")
    assert offline.windows == live.windows == 100 and np.array_equal(offline.tdoa, live.tdoa), (live, offline)
    cmds, theta, said = runs["0"]
    assert all(c == CmdVel(0.0, 0.0) for c in cmds[:19]) and max(abs(v) for v in theta[:20]) == 0.0
    assert "with the robot still" in said and "turning" not in said


def test_servo_with_init_log_and_no_robot(run_cli, peaks_log, tmp_path):
    init = tmp_path / "init.mcap"
    res = run_cli("init-cluster", peaks_log, "--sources", "1", "--no-passthrough", "-o", init)
    assert res.exit_code == 0, res.output
    (rec,) = _topic(init, "/tdoa/init")
    assert rec.tdoa[0] == pytest.approx(3e-4, abs=5e-6) and rec.windows == 40
    run = tmp_path / "run.mcap"
    res = run_cli("servo", peaks_log, "--robot", "none", "--init", init, "--desired-bearing", "0", "-o", run)
    assert res.exit_code == 0, res.output
    assert len(_topic(run, "/track")) == 60 and _topic(run, "/odom") == []
    reader = LogReader(run)
    list(reader)
    stages = [v["stage"] for n, v in reader.metadata if n == "soundservo"]
    assert stages == ["servo"]  # the peaks log was written without metadata by this test


def test_init_cluster_not_enough_sources(run_cli, peaks_log, tmp_path):
    res = run_cli("init-cluster", peaks_log, "--sources", "2", "-o", tmp_path / "i.mcap")
    assert res.exit_code == 2
    # Two sources listen multi_windows (150) windows: the log's 60 are all clustered.
    assert "1 consistent TDOA in 60 windows" in res.stderr and "second source playing" in res.stderr
    shorter, turning = tmp_path / "shorter.toml", tmp_path / "turning.toml"
    shorter.write_text("[init_cluster]\nmulti_windows = 40\n")
    turning.write_text("[init_cluster]\nmulti_windows = 40\nturn_windows = 10\n")
    res = run_cli("init-cluster", peaks_log, "--sources", "2", "--config", shorter, "--turn", "0",
                  "-o", tmp_path / "j.mcap")  # fmt: skip
    assert res.exit_code == 2 and "1 consistent TDOA in 40 windows" in res.stderr
    res = run_cli("init-cluster", peaks_log, "--sources", "2", "--config", turning, "-o", tmp_path / "k.mcap")
    assert res.exit_code == 2 and "1 consistent TDOA in 50 windows" in res.stderr


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--desired", "0.01"], "outside [-A, A]"),
        (["--desired", "-1e-4,1e-4"], "2 desired"),  # with a one-source init
        (["--max-u", "5"], "exceed the Pioneer 3-DX"),
        (["--desired", "0", "--desired-bearing", "0"], "only one of"),
        (["--desired", "x"], "comma-separated numbers"),
    ],
    ids=["outside-A", "wrong-count", "limits", "two-desired", "not-numbers"],
)
def test_servo_bad_input(run_cli, peaks_log, tmp_path, args, expected):
    init = tmp_path / "init.mcap"
    assert run_cli("init-cluster", peaks_log, "-o", init).exit_code == 0
    res = run_cli("servo", peaks_log, "--robot", "sim", "--init", init, *args, "-o", tmp_path / "run.mcap")
    assert res.exit_code == 2, res.output
    assert expected in res.stderr and "Traceback" not in res.output


def test_no_peaks_in_the_log(run_cli, tmp_path):
    path = tmp_path / "cmd.mcap"
    with LogWriter(path) as w:
        w.write(Message("/cmd_vel", 0, CmdVel(0.0, 0.0)))
    for cmd in (["tdoa", path], ["init-cluster", path], ["servo", path, "--robot", "none"]):
        res = run_cli(*cmd, "-o", tmp_path / f"{cmd[0]}.mcap")
        assert res.exit_code == 2, (cmd, res.output)
        assert str(path) in res.stderr and ("no /tdoa/peaks" in res.stderr or "no /audio" in res.stderr)


def test_robot_device_that_does_not_exist(run_cli, peaks_log, tmp_path):
    res = run_cli("servo", peaks_log, "--robot", "/dev/ttyNOPE9", "-o", tmp_path / "run.mcap")
    assert res.exit_code == 2 and "/dev/ttyNOPE9" in res.stderr


def test_track_bad_inputs(run_cli, peaks_log, tmp_path):
    init = tmp_path / "init.mcap"
    assert run_cli("init-cluster", peaks_log, "-o", init).exit_code == 0
    res = run_cli("track", peaks_log, "--init", init, "--desired", "0,1e-4", "-o", tmp_path / "t.mcap")
    assert res.exit_code == 2 and "2 desired" in res.stderr
    res = run_cli("track", peaks_log, "--init", peaks_log, "-o", tmp_path / "t2.mcap")
    assert res.exit_code == 2 and "no /tdoa/init" in res.stderr
    res = run_cli("track", peaks_log, "--init", init, "--desired", "1", "-o", tmp_path / "t3.mcap")
    assert res.exit_code == 2 and "outside" in res.stderr


@pytest.mark.parametrize(
    ("args", "table", "key"),
    [
        (["--gate", "0"], None, "gate"),
        (["--gate", "nan"], None, "gate"),
        ([], "[track.grid]\ngate_confidence = 2\n", "gate_confidence"),
        ([], "[track.grid]\ngate_confidence = -0.5\n", "gate_confidence"),
        ([], "[track.nearest]\nreacquire_count = 0\n", "reacquire_count"),
    ],
)
def test_track_bad_tracker_setting_is_one_line_exit_2_and_no_output(run_cli, peaks_log, tmp_path, args, table, key):
    init = tmp_path / "init.mcap"
    assert run_cli("init-cluster", peaks_log, "-o", init).exit_code == 0
    if table is not None:
        (tmp_path / "c.toml").write_text(table)
        args = [*args, "--config", tmp_path / "c.toml"]
    out = tmp_path / "t.mcap"
    res = run_cli("track", peaks_log, "--init", init, *args, "-o", out)
    assert res.exit_code == 2, res.output
    assert key in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not out.exists()


def test_track_keeps_only_filter_and_gate_of_the_tracker_on_the_command_line(run_cli, peaks_log, tmp_path):
    res = run_cli("track", "--help")
    assert res.exit_code == 0 and "--filter [paper|alpha-beta|kalman|grid]" in res.output and "--gate" in res.output
    for gone in ("--max-lost", "--max-rate", "--rate-decay", "--gate-confidence"):
        assert gone not in res.output
    res = run_cli("track", peaks_log, "--init", peaks_log, "--filter", "particle", "-o", tmp_path / "t.mcap")
    assert res.exit_code == 2 and "particle" in res.stderr
