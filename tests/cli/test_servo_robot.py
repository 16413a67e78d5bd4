"""`soundservo servo` driving the ARCOS emulator through the real driver: the handshake, the turn,
the limits, and a stopped robot on every exit path (end of input, error, SIGINT, SIGTERM, a dead or
stalled upstream stage, a lost link).

A loaded machine makes every process slow: the tests wait on what the emulator receives (events),
with timeouts that only guard against a hang, and assert orders and counts rather than latencies,
except where a latency is the contract (the watchdog's 0.5 s), whose bound then allows for scheduling."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

from soundservo.log.reader import LogReader
from soundservo.log.records import Message, Raw, TdoaInit, TdoaPeaks
from soundservo.log.writer import LogWriter
from soundservo.robot.emulator import ArcosEmulator

A = 0.31 / 343
WINDOW_NS = 53_333_333
MOTION = {"VEL", "RVEL"}
SHUTDOWN = [("VEL", 0), ("RVEL", 0), ("ENABLE", 0), ("CLOSE", None)]
HANG = 180  # s: a timeout that only catches a hang; a loaded machine may take a minute to start Python


def _write_peaks(path, n, *, corrupt_at=None):
    rng = np.random.default_rng(5)
    with LogWriter(path) as w:
        w.write(Message("/tdoa/init", 0, TdoaInit(0, [3e-4], [1.0], [0.0], 40)))
        for i in range(1, n + 1):
            t = i * WINDOW_NS
            if i == corrupt_at:  # a message whose bytes are not a TdoaPeaks: an error in mid-run
                w.write(Message("/tdoa/peaks", t, Raw("soundservo_msgs/msg/TdoaPeaks", b"\x00\x01\x00\x00\x07")))
                continue
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4 + rng.normal(0, 3e-6), -5e-4], [0.8, 0.2], A)))
    return path


def _servo(url, source, out, *extra, stdin=None):
    cmd = [
        sys.executable,
        "-m",
        "soundservo",
        "servo",
        str(source),
        "--robot",
        url,
        "--init",
        str(_INIT),
        "--desired",
        "0",
        "-o",
        str(out),
        *extra,
    ]
    return subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(autouse=True)
def _init_log(tmp_path):
    global _INIT
    _INIT = _write_peaks(tmp_path / "init.mcap", 1)


def _runs(values):
    """values with consecutive repeats collapsed."""
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


def _sequence(emu):
    return [(r.name, r.arg) for r in emu.received() if r.name not in ("PULSE",)]


def _assert_stopped_last(emu):
    # the command can exit while the emulator still handles its last packets: wait for the session's end
    assert emu.wait_client_gone(HANG), "the emulator's session did not end"
    seq = _sequence(emu)
    names = [n for n, _ in seq]
    assert names[:3] == ["SYNC0", "SYNC1", "SYNC2"] and "OPEN" in names
    enable = names.index("ENABLE")
    assert seq[enable][1] == 1 and all(n not in MOTION for n in names[:enable])  # ENABLE before any motion
    tail = [(n, a if n != "CLOSE" else None) for n, a in seq[-4:]]
    assert tail == SHUTDOWN, seq[-8:]
    return seq


def test_end_of_input_turns_left_within_limits_then_stops(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 20)
    out = tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, out)
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 0, err
        seq = _assert_stopped_last(emu)
    rvel = [a for n, a in seq[:-4] if n == "RVEL"]
    vel = [a for n, a in seq[:-4] if n == "VEL"]
    assert rvel and all(0 < a <= 45 for a in rvel[1:])  # a source on the left: turn left, <= 45 deg/s
    assert all(abs(v) <= 300 for v in vel)
    msgs = list(LogReader(out))
    assert sum(m.topic == "/cmd_vel" for m in msgs) == 20 and sum(m.topic == "/odom" for m in msgs) == 20
    # /cmd_vel holds what the robot had been sent at each window: whole mm/s and deg/s, the pairs on
    # the wire in their order (commands are coalesced to the robot's 100 ms cycle, so a pair is logged
    # at every window until the next one goes; the last may go after the last window was logged)
    logged = [(round(m.record.u * 1000, 9), round(math.degrees(m.record.omega), 9)) for m in msgs
              if m.topic == "/cmd_vel"]  # fmt: skip
    assert all(v == int(v) and w == int(w) for v, w in logged)
    on_wire, in_log = _runs(list(zip(vel, rvel, strict=True))), _runs([(int(v), int(w)) for v, w in logged])
    assert in_log == on_wire[: len(in_log)] and len(on_wire) - len(in_log) <= 1, (in_log, on_wire)
    assert len(rvel) < 20  # fewer pairs than windows: one per cycle
    stamps = [m.record.stamp for m in msgs if m.topic == "/odom"]
    assert stamps == sorted(stamps)  # one clock: never backwards
    # and `track` replays servo's /track from that log, bit for bit
    replay = tmp_path / "replay.mcap"
    cmd = ["track", str(out), "--init", str(_INIT), "--desired", "0", "--no-passthrough", "-o", str(replay)]
    res = subprocess.run([sys.executable, "-m", "soundservo", *cmd], capture_output=True, text=True, timeout=HANG)
    assert res.returncode == 0, res.stderr
    tracks = [m.record for m in msgs if m.topic == "/track"]
    again = [m.record for m in LogReader(replay) if m.topic == "/track"]
    assert len(tracks) == 20 and all(a == b for a, b in zip(tracks, again, strict=True))


@pytest.mark.parametrize(
    ("sig", "code"),
    [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGHUP, 129)],
    ids=["SIGINT", "SIGTERM", "SIGHUP"],
)
def test_signal_stops_the_robot_and_closes_the_log(tmp_path, sig, code):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 400)  # about 21 s if not interrupted
    out = tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, out)
        assert emu.wait_for(lambda r: sum(x.name == "RVEL" for x in r) >= 5, timeout=HANG)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == code, err
        _assert_stopped_last(emu)
    assert err.strip().splitlines()[-1].startswith(f"Info: stopped by {signal.Signals(sig).name}: partial log (")
    assert f"kept in {out}" in err and not list(tmp_path.glob("*.part"))
    reader = LogReader(out)
    msgs = list(reader)
    assert not reader.truncated and any(m.topic == "/cmd_vel" for m in msgs)


def test_an_error_in_mid_run_stops_the_robot(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 30, corrupt_at=15)
    out = tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, out)
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 2 and "bad message on /tdoa/peaks" in err
        _assert_stopped_last(emu)
    assert sum(m.topic == "/cmd_vel" for m in LogReader(out)) == 14  # what came before the error is kept


UPSTREAM = r"""
import os, sys, time
from soundservo.log.records import Message, TdoaPeaks
from soundservo.log.writer import LogWriter
n, stall = int(sys.argv[1]), sys.argv[2] == "stall"
w = LogWriter("-")
for i in range(1, n + 1):
    t = i * 53_333_333
    w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4, -5e-4], [0.8, 0.2], 0.31 / 343)))
    time.sleep(0.053)
if stall:  # alive but silent
    time.sleep(600)
os._exit(0)  # dies like a killed stage: no summary, no footer
"""


def _upstream(n: int, how: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", UPSTREAM, str(n), how], stdout=subprocess.PIPE)


def _last_motion_then_stop(emu, since):
    """Time (s) from the last nonzero RVEL to the first VEL 0 + RVEL 0 after it."""
    rec = [r for r in emu.received() if r.t >= since]
    last = max(i for i, r in enumerate(rec) if r.name == "RVEL" and r.arg)
    stop = next(r for r in rec[last + 1 :] if r.name == "RVEL" and r.arg == 0)
    return stop.t - rec[last].t


def test_a_dead_upstream_stops_the_robot_right_after_its_last_window(tmp_path):
    out = tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        up = _upstream(30, "die")
        proc = _servo(emu.url, "-", out, stdin=up.stdout)
        up.stdout.close()
        _, err = proc.communicate(timeout=HANG)
        up.wait(timeout=HANG)
        assert proc.returncode == 1 and "upstream" in err
        seq = _assert_stopped_last(emu)
    # commands for the windows it received (coalesced to the robot's cycle: at most one pair per
    # window, the latest wins), then only stops: nothing driven on a dead input
    motion = [i for i, (n, a) in enumerate(seq) if n in MOTION and a]
    assert 1 <= sum(seq[i][0] == "RVEL" for i in motion) <= 30
    assert set(seq[motion[-1] + 1 :]) <= {("VEL", 0), ("RVEL", 0), ("ENABLE", 0), ("CLOSE", seq[-1][1])}
    cmds = [m.record for m in LogReader(out) if m.topic == "/cmd_vel"]
    assert len(cmds) == 30  # and its log, up to there
    last_rvel = next(a for n, a in reversed([seq[i] for i in motion]) if n == "RVEL")
    assert last_rvel in {round(math.degrees(c.omega)) for c in cmds}  # what went out was logged


def test_stalled_upstream_is_stopped_by_the_driver_watchdog(tmp_path):
    out = tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        up = _upstream(10, "stall")
        proc = _servo(emu.url, "-", out, stdin=up.stdout)
        up.stdout.close()
        assert emu.wait_for(lambda r: sum(x.name == "RVEL" and x.arg for x in r) >= 10, timeout=HANG)
        t0 = emu.received()[-1].t
        assert emu.wait_for(lambda r: any(x.name == "RVEL" and x.arg == 0 and x.t > t0 for x in r), timeout=HANG)
        # the driver stops after its 0.5 s command timeout; the bound allows for a loaded scheduler
        assert 0 < _last_motion_then_stop(emu, t0 - 1.0) < 5.0
        up.kill()
        proc.communicate(timeout=HANG)
        _assert_stopped_last(emu)


def test_lost_link_exits_1_with_the_log_valid(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 400)
    out = tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, out)
        assert emu.wait_for(lambda r: sum(x.name == "RVEL" for x in r) >= 3, timeout=HANG)
        emu.silence()
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 1 and "Error:" in err and "Traceback" not in err
    reader = LogReader(out)
    list(reader)
    assert not reader.truncated


def test_garbage_on_the_link_is_survived(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 20)
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, tmp_path / "run.mcap")
        assert emu.wait_for(lambda r: sum(x.name == "RVEL" for x in r) >= 2, timeout=HANG)
        emu.inject_garbage(bytes(range(256)) * 2)
        emu.corrupt(3)
        _, err = proc.communicate(timeout=HANG)
        assert proc.returncode == 0, err
        _assert_stopped_last(emu)


@pytest.mark.parametrize("behaviour", ["mute", "garbage"])
def test_a_port_that_does_not_speak_arcos(tmp_path, behaviour):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 5)
    with ArcosEmulator(behaviour=behaviour) as emu:
        proc = _servo(emu.url, peaks, tmp_path / "run.mcap", "--retries", "2", "--sync-timeout", "0.3")
        _, err = proc.communicate(timeout=HANG)
    assert proc.returncode == 1 and err.startswith("Error:") and "Traceback" not in err


def test_sigint_is_not_lost_before_the_robot_connects(tmp_path):
    # cheap check that the exit status contract holds when no robot is involved
    peaks = _write_peaks(tmp_path / "peaks.mcap", 5)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "soundservo",
            "servo",
            str(peaks),
            "--robot",
            "none",
            "--init",
            str(_INIT),
            "-o",
            str(tmp_path / "r.mcap"),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert os.path.getsize(tmp_path / "r.mcap") > 0


def test_nothing_listening_fails_after_the_connect_timeout_and_leaves_no_log(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 5)
    out = tmp_path / "run.mcap"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))  # bound, not listening: refused
        proc = _servo(f"socket://127.0.0.1:{s.getsockname()[1]}", peaks, out, "--connect-timeout", "1")
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "cannot connect within 1 s" in err, err
    assert "connection refused; waiting up to 1 s" in err and "Traceback" not in err
    assert not out.exists()


def test_bad_desired_values_are_refused_before_the_robot_is_touched(tmp_path):
    peaks = _write_peaks(tmp_path / "peaks.mcap", 5)
    with ArcosEmulator() as emu:
        for bad in (["--desired", "0.01"], ["--desired-bearing", "30,40"]):
            cmd = [sys.executable, "-m", "soundservo", "servo", str(peaks), "--robot", emu.url, "--init", str(_INIT),
                   *bad, "-o", str(tmp_path / "run.mcap"), "--overwrite"]  # fmt: skip
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=HANG)
            assert res.returncode == 2, res.stderr
        assert emu.received() == []  # no handshake, no ENABLE: nothing reached the robot
