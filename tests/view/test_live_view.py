"""--view, end to end: a Foxglove WebSocket client that is not soundservo's code (websockets +
mcap-ros2-support, see foxglove_ws_client.py) watches `sim` and `servo` run, and what it receives is
what the log holds: same topics, schemas, CDR bytes and log times."""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_ws_client import SUBPROTOCOLS, Session, Viewer, view_url

from soundservo.log.reader import LogReader
from soundservo.log.records import Message, TdoaInit, TdoaPeaks
from soundservo.log.schemas import schema_text
from soundservo.log.writer import LogWriter
from soundservo.robot.emulator import ArcosEmulator
from soundservo.view.replay import log_channels

pytest.importorskip("foxglove")

SCENARIOS = Path(__file__).resolve().parents[2] / "data" / "scenarios"
A = 0.31 / 343
WINDOW_NS = 53_333_333
WATCHED = {"/track", "/cmd_vel"}


def _soundservo(*args: object) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "soundservo", *(str(a) for a in args)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _watch(proc: subprocess.Popen, topics: set[str]) -> Session:
    """Connect once the command says where it serves, subscribe, collect until it stops serving."""
    viewer = Viewer(view_url(proc))
    viewer.subscribe(topics)
    session = viewer.collect()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return session


def _logged(path: Path, topic: str) -> list[tuple[int, bytes]]:
    return [(e.log_time, e.data) for e in LogReader(path, topics={topic}).entries()]


def _assert_served_as_logged(session: Session, log: Path) -> None:
    assert session.subprotocol in SUBPROTOCOLS
    for topic in WATCHED:
        ch = session.channels[topic]
        # the log's schema (the shipped .msg files) and encoding, the same ros2msg text
        logged = {t: (name, data) for t, name, data in log_channels(str(log))}
        assert (ch["encoding"], ch["schemaEncoding"]) == ("cdr", "ros2msg")
        assert (ch["schemaName"], ch["schema"].encode()) == logged[topic]
        assert ch["schema"].encode() == schema_text(ch["schemaName"])
        got = [(m.log_time, m.data) for m in session.on(topic)]
        assert got == _logged(log, topic) and len(got) > 5, topic  # every message, in order, same stamp and bytes
    # decoded with the advertised schema by an independent decoder, the fields are the log's records
    records = {(m.topic, m.log_time): m.record for m in LogReader(log) if m.topic in WATCHED}
    for m in session.messages:
        decoded, record = session.decode(m), records[(m.topic, m.log_time)]
        if m.topic == "/track":
            assert (decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec) == record.stamp
            assert np.array_equal(decoded.tdoa, record.tdoa) and list(decoded.measured) == list(record.measured)
            assert np.array_equal(decoded.desired, record.desired, equal_nan=True)
        else:
            assert (decoded.linear.x, decoded.angular.z) == (record.u, record.omega)


def test_sim_view_serves_track_and_cmd_vel_as_logged(tmp_path):
    out = tmp_path / "sim.mcap"
    proc = _soundservo("sim", SCENARIOS / "paper-a.toml", "--duration", 3, "--view", "127.0.0.1:0", "--view-wait",
                       "-o", out)  # fmt: skip
    session = _watch(proc, WATCHED)
    _assert_served_as_logged(session, out)
    # every topic the command writes is offered, each with its log type
    logged = {topic: (name, data) for topic, name, data in log_channels(str(out))}
    assert {t: (ch["schemaName"], ch["schema"].encode()) for t, ch in session.channels.items()} == logged


def _write_peaks(path: Path, n: int) -> Path:
    rng = np.random.default_rng(5)
    with LogWriter(path) as w:
        w.write(Message("/tdoa/init", 0, TdoaInit(0, [3e-4], [1.0], [0.0], 40)))
        for i in range(1, n + 1):
            t = i * WINDOW_NS
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4 + rng.normal(0, 3e-6), -5e-4], [0.8, 0.2], A)))
    return path


def _servo(url: str, peaks: Path, out: Path, *extra: object) -> subprocess.Popen:
    return _soundservo("servo", peaks, "--robot", url, "--init", peaks, "--desired", 0, "-o", out, *extra)


def test_servo_view_serves_what_it_sends_the_robot(tmp_path):
    peaks, out = _write_peaks(tmp_path / "peaks.mcap", 40), tmp_path / "run.mcap"
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, out, "--no-realtime", "--view", "0", "--view-wait")
        session = _watch(proc, WATCHED)
        # the command has exited, but the emulator may still be handling its last packets (a loaded
        # machine): wait for the session's end (its CLOSE handled) before reading what it received
        assert emu.wait_client_gone(timeout=60)
        rvel = [r.arg for r in emu.received() if r.name == "RVEL"]
    _assert_served_as_logged(session, out)
    # what went down the wire is what the viewer saw on /cmd_vel (whole deg/s), in the same order: the
    # driver coalesces commands to the robot's cycle (the latest wins), so on a loaded machine a served
    # value may be superseded before it goes out, but nothing unserved is sent, the last one always is,
    # and then the final stop
    served = [round(math.degrees(session.decode(m).angular.z)) for m in session.on("/cmd_vel")]
    runs = [v for i, v in enumerate(served) if i == 0 or v != served[i - 1]]
    wire = [v for i, v in enumerate(rvel[:-1]) if i == 0 or v != rvel[i - 1]]
    rest = iter(runs)
    assert wire and all(any(v == r for r in rest) for v in wire), (wire, runs)  # a subsequence
    assert wire[-1] == runs[-1] and rvel[-1] == 0


def test_a_viewer_can_stop_servo_like_ctrl_c(tmp_path):
    peaks, out = _write_peaks(tmp_path / "peaks.mcap", 400), tmp_path / "run.mcap"  # ~21 s at the log's pace
    with ArcosEmulator() as emu:
        proc = _servo(emu.url, peaks, out, "--view", "0", "--view-stop")
        viewer = Viewer(view_url(proc))
        viewer.subscribe({"/cmd_vel"})
        while len(viewer.session.on("/cmd_vel")) < 3:  # the robot is moving
            viewer.collect(max_messages=len(viewer.session.messages) + 1)
        channel = {"id": 1, "topic": "/soundservo/stop", "encoding": "json", "schemaName": "std_msgs/msg/Empty"}
        viewer.send_json({"op": "advertise", "channels": [channel]})
        viewer.ws.send(struct.pack("<BI", 0x01, 1) + json.dumps({}).encode())  # client message data
        _, err = proc.communicate(timeout=60)
        viewer.close()
        assert proc.returncode == 130, err
        assert emu.wait_client_gone(timeout=60)  # its last packets handled (see above)
        names = [r.name for r in emu.received() if r.name != "PULSE"]
    assert names[-4:] == ["VEL", "RVEL", "ENABLE", "CLOSE"]  # stopped exactly as after Ctrl-C
    reader = LogReader(out)
    assert sum(m.topic == "/cmd_vel" for m in reader) < 400 and not reader.truncated


def test_stop_topic_is_ignored_without_view_stop(tmp_path):
    peaks, out = _write_peaks(tmp_path / "peaks.mcap", 30), tmp_path / "run.mcap"
    proc = _servo("sim", peaks, out, "--view", "0", "--view-wait")
    viewer = Viewer(view_url(proc))
    viewer.subscribe({"/cmd_vel"})
    assert "clientPublish" not in viewer.session.server_info["capabilities"]
    channel = {"id": 1, "topic": "/soundservo/stop", "encoding": "json", "schemaName": "std_msgs/msg/Empty"}
    viewer.send_json({"op": "advertise", "channels": [channel]})
    viewer.ws.send(struct.pack("<BI", 0x01, 1) + b"{}")
    viewer.collect()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert len(viewer.session.on("/cmd_vel")) == 30


def test_tdoa_view_serves_its_peaks(tmp_path):
    import soundfile as sf

    wav, audio, out = tmp_path / "a.wav", tmp_path / "audio.mcap", tmp_path / "peaks.mcap"
    rng = np.random.default_rng(1)
    x = rng.normal(0, 3000, 48000)
    sf.write(wav, np.stack([x, np.roll(x, 10)], axis=1).astype(np.int16), 48000)  # 1 s, right mic 10 samples late
    assert _soundservo("capture", "--wav", wav, "-o", audio).wait(timeout=60) == 0
    session = _watch(_soundservo("tdoa", audio, "--view", "0", "--view-wait", "-o", out), {"/tdoa/peaks"})
    got = [(m.log_time, m.data) for m in session.on("/tdoa/peaks")]
    assert got == _logged(out, "/tdoa/peaks") and len(got) >= 15
    best = [session.decode(m).tdoa[0] for m in session.on("/tdoa/peaks")]
    assert np.median(best) == pytest.approx(10 / 48000, abs=1 / 48000)  # right later: tau = t_right - t_left > 0


def test_sim_serve_robot_view_serves_the_world(tmp_path):
    """The world serves its view while the real chain drives its robot (the world starts when a
    controller enables the robot and ends when the controller has closed it)."""
    out = tmp_path / "run.mcap"
    with socket.socket() as s:  # a free port for the world's ARCOS robot
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    py = f"'{sys.executable}' -m soundservo"
    chain = (f"{py} sim '{SCENARIOS / 'paper-a.toml'}' --serve-robot {port} --duration 1 --view 0 -o - | "
             f"{py} tdoa - -o - | {py} servo - --robot socket://127.0.0.1:{port} --desired 0 -o '{out}'")  # fmt: skip
    proc = subprocess.Popen(["bash", "-c", f"set -o pipefail; {chain}"], stderr=subprocess.PIPE, text=True)
    session = _watch(proc, {"/audio", "/sim/truth/robot"})
    for topic in ("/audio", "/sim/truth/robot"):  # passed through tdoa and servo as stored
        got = [(m.log_time, m.data) for m in session.on(topic)]
        assert got == _logged(out, topic) and got, topic
    assert "/track" not in session.channels  # the world writes no controller's topics


class _FakeSoundcard:
    """Stands in for sounddevice: one input device whose stream calls back with 256-frame blocks."""

    class PortAudioError(Exception):
        pass

    def __init__(self, blocks: list[np.ndarray]) -> None:
        self.blocks = blocks

    def query_devices(self, dev, kind):
        return {"index": 0, "max_input_channels": 2}

    def InputStream(self, *, callback, **kwargs):  # noqa: N802 (sounddevice's name)
        import threading
        from contextlib import contextmanager
        from types import SimpleNamespace

        @contextmanager
        def stream():
            status = SimpleNamespace(input_overflow=False)
            t = threading.Thread(target=lambda: [callback(b, len(b), None, status) for b in self.blocks], daemon=True)
            t.start()
            yield
            t.join()

        return stream()


def test_capture_device_view_serves_the_audio(tmp_path, monkeypatch, run_cli):
    import threading

    from soundservo.cli import _live

    rng = np.random.default_rng(2)
    blocks = [rng.integers(-1000, 1000, size=(256, 2), dtype=np.int16) for _ in range(40)]
    monkeypatch.setattr(_live, "import_sounddevice", lambda: _FakeSoundcard(blocks))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    seen: list[Session] = []

    def watch():
        viewer = Viewer(f"ws://127.0.0.1:{port}")
        viewer.subscribe({"/audio"})
        seen.append(viewer.collect())

    t = threading.Thread(target=watch)
    t.start()
    out = tmp_path / "live.mcap"
    res = run_cli("capture", "--device", "0", "--duration", 40 * 256 / 48000, "--view", port, "--view-wait", "-o", out)
    t.join(60)
    assert res.exit_code == 0, res.stderr
    got = [(m.log_time, m.data) for m in seen[0].on("/audio")]
    assert got == _logged(out, "/audio") and len(got) == 40
    samples = np.concatenate(
        [np.frombuffer(seen[0].decode(m).data, dtype="<i2").reshape(-1, 2) for m in seen[0].on("/audio")]
    )
    assert np.array_equal(samples, np.concatenate(blocks))
