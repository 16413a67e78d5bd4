"""The live view's parts: addresses, the missing extra, a view that never holds up the command (a
stalled publisher, a stalled client), and `soundservo view LOG` replaying a log as stored."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from foxglove_ws_client import Viewer, view_url
from hypothesis import given
from hypothesis import strategies as st

from soundservo.log.reader import LogReader
from soundservo.log.writer import LogWriter
from soundservo.view import replay as replay_module
from soundservo.view.server import LiveView, ViewAddress, parse_address

pytest.importorskip("foxglove")


@pytest.mark.parametrize(
    ("text", "host", "port"),
    [
        ("8765", "127.0.0.1", 8765),
        ("0.0.0.0:9000", "0.0.0.0", 9000),
        ("[::1]:0", "::1", 0),
        ("localhost:1", "localhost", 1),
    ],
)
def test_address(text, host, port):
    assert parse_address(text) == ViewAddress(host, port)


@given(st.sampled_from(["127.0.0.1", "0.0.0.0", "::1", "robot.local"]), st.integers(0, 65535))
def test_address_round_trips(host, port):
    assert parse_address(str(ViewAddress(host, port))) == ViewAddress(host, port)


@pytest.mark.parametrize("text", ["", "http", "127.0.0.1:", ":80", "65536", "1.2.3.4:-1", "host:80x"])
def test_bad_address(text):
    with pytest.raises(ValueError, match=r"\[HOST:\]PORT"):
        parse_address(text)


def _peaks_log(path):
    # tests/conftest.py by path: "conftest" alone may name another folder's conftest module
    import importlib.util

    spec = importlib.util.spec_from_file_location("_tests_conftest", Path(__file__).parents[1] / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sample_messages = module.sample_messages
    with LogWriter(path) as w:
        for m in sample_messages():
            w.write(m)
    return path


def test_missing_extra_is_one_line_naming_it(run_cli, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # as if foxglove-sdk were not installed
    log = _peaks_log(tmp_path / "in.mcap")
    for args in (["servo", log, "--robot", "none", "--view", "0", "-o", tmp_path / "out.mcap"], ["view", log]):
        res = CliRunnerResult(run_cli, args)
        assert res.exit_code == 2
        assert res.lines == ["Error: --view needs the optional extra soundservo[view] (foxglove-sdk): "
                             "pip install 'soundservo[view]'"]  # fmt: skip
    assert not (tmp_path / "out.mcap").exists()  # refused before any output is made


def CliRunnerResult(run_cli, args):  # noqa: N802
    """Run the CLI in-process; .exit_code and .lines (standard error)."""
    res = run_cli(*args)
    res.lines = res.stderr.splitlines()
    return res


def test_bad_view_option_and_busy_port(run_cli, tmp_path):
    log = _peaks_log(tmp_path / "in.mcap")
    res = CliRunnerResult(run_cli, ["tdoa", log, "--view", "nope", "-o", tmp_path / "a.mcap"])
    assert res.exit_code == 2 and "[HOST:]PORT" in res.lines[-1]
    busy = LiveView(ViewAddress("127.0.0.1", 0))
    try:
        res = CliRunnerResult(run_cli, ["servo", log, "--robot", "none", "--view", str(busy.address), "-o",
                                        tmp_path / "b.mcap"])  # fmt: skip
        assert res.exit_code == 2 and res.lines[-1].startswith(f"Error: --view {busy.address}: cannot serve there")
    finally:
        busy.close()
    res = CliRunnerResult(run_cli, ["sim", "data/scenarios/paper-a.toml", "--seeds", "1-2", "--view", "0", "-o",
                                    tmp_path / "sweep"])  # fmt: skip
    assert res.exit_code == 2 and res.lines[-1] == "Error: --view serves one run: it does not take --seeds"


def test_a_stalled_publisher_never_blocks_offer():
    view = LiveView(ViewAddress("127.0.0.1", 0), topics=["/cmd_vel"], queue_size=8)
    release, entered = threading.Event(), threading.Event()
    channel = view._channels[("/cmd_vel", "geometry_msgs/msg/Twist")]

    class Stuck:  # a channel whose log() blocks until released: the publisher thread is stalled
        def log(self, payload, log_time):
            entered.set()
            release.wait()
            channel.log(payload, log_time=log_time)

    view._channels[("/cmd_vel", "geometry_msgs/msg/Twist")] = Stuck()
    results = []
    view.offer("/cmd_vel", "geometry_msgs/msg/Twist", None, 0, b"\x00\x01\x00\x00" + bytes(48))
    assert entered.wait(30)  # the publisher holds message 0 and is stuck

    def offer_many():
        results.extend(view.offer("/cmd_vel", "geometry_msgs/msg/Twist", None, k, b"x") for k in range(1, 101))

    t = threading.Thread(target=offer_many)
    t.start()
    t.join(30)
    assert not t.is_alive()  # 100 offers returned although nobody takes them
    assert results == [True] * 8 + [False] * 92 and view.dropped == 92
    release.set()
    view.close()
    assert view.published == 9


def test_a_stalled_client_does_not_hold_up_the_command(tmp_path):
    wav, out = tmp_path / "noise.wav", tmp_path / "audio.mcap"
    rng = np.random.default_rng(0)
    sf.write(wav, rng.integers(-3000, 3000, size=(48000 * 60, 2)).astype(np.int16), 48000)  # 11 MB of /audio
    cmd = [
        sys.executable,
        "-m",
        "soundservo",
        "capture",
        "--wav",
        str(wav),
        "--view",
        "0",
        "--view-wait",
        "--file-frame",
        "256",  # many small messages, as a sound card gives them
        "-o",
        str(out),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    viewer = Viewer(view_url(proc))
    viewer.subscribe({"/audio"})  # ... and then reads nothing while the command runs
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    session = viewer.collect()  # what reached the client before the command ended
    n = sum(1 for _ in LogReader(out))
    assert n == 48000 * 60 // 256 and 0 < len(session.messages) < n  # the log has all; the stalled viewer lost some


def test_view_replays_a_log_as_stored(tmp_path):
    log = _peaks_log(tmp_path / "in.mcap")
    stored = [(e.topic, e.log_time, e.data) for e in LogReader(log).entries()]
    cmd = [sys.executable, "-m", "soundservo", "view", str(log), "--view", "127.0.0.1:0", "--rate", "100"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    viewer = Viewer(view_url(proc))
    viewer.subscribe({t for t, _, _ in stored})  # advertised from the log's summary before playing
    session = viewer.collect()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert [(m.topic, m.log_time, m.data) for m in session.messages] == stored
    assert f"served {len(stored)} messages" in err


def test_replay_paces_messages_at_their_log_times(tmp_path, monkeypatch):
    log = _peaks_log(tmp_path / "in.mcap")
    times = [e.log_time for e in LogReader(log).entries()]
    clock = [100.0]
    offered: list[float] = []
    monkeypatch.setattr(replay_module.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(replay_module.time, "sleep", lambda s: clock.__setitem__(0, clock[0] + s))

    class Recorder:
        def offer(self, *args, block):
            assert block  # a replay waits for the view rather than dropping
            offered.append(clock[0])

    assert replay_module.replay(str(log), Recorder(), rate=4.0) == len(times)
    expected = [100.0 + max((t - times[0]) * 1e-9 / 4.0 for t in times[: k + 1]) for k in range(len(times))]
    assert offered == pytest.approx(expected, abs=1e-9)
