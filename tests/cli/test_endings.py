"""However a run ends, nothing is lost: the ending rules, on real child processes sent real signals.

Each test waits on events it can see (a `.part` file appearing or growing, a line on standard error,
the bytes it fed a child's standard input), with timeouts that only catch a hang; none sleeps.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soundservo.log.reader import LogReader
from soundservo.log.records import Audio, Message, TdoaInit, TdoaPeaks
from soundservo.log.writer import LogWriter
from soundservo.robot.emulator import ArcosEmulator

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "data/scenarios/paper-a.toml"
A = 0.31 / 343
WINDOW_NS = 53_333_333
HANG = 120  # s: only catches a hang (a loaded machine is slow to start Python)
CODES = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}
CONTRACT = re.compile(r"^(Error|Warning|Info): ")


# ---------------------------------------------------------------- inputs, fed message by message


def _stream(messages: list[Message]) -> tuple[bytes, list[int]]:
    """An MCAP stream of `messages` and the byte offset where each message's record ends."""
    buf = io.BytesIO()
    ends = []
    w = LogWriter(buf)
    for m in messages:
        w.write(m)
        ends.append(buf.tell())
    w.close()
    return buf.getvalue(), ends


def _audio(n: int) -> list[Message]:
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        t = i * 100_000_000
        out.append(Message("/audio", t, Audio(t, 48000, rng.integers(-3000, 3000, (4800, 2), dtype=np.int16))))
    return out


def _peaks(n: int) -> list[Message]:
    rng = np.random.default_rng(5)
    return [
        Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4 + rng.normal(0, 3e-6), -5e-4], [0.8, 0.2], A)) for t in
        (i * WINDOW_NS for i in range(1, n + 1))
    ]  # fmt: skip


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    where = tmp_path_factory.mktemp("inputs")
    init = where / "init.mcap"
    with LogWriter(init) as w:
        w.write(Message("/tdoa/init", 0, TdoaInit(0, [3e-4], [1.0], [0.0], 40)))
    return {"audio": _stream(_audio(60)), "peaks": _stream(_peaks(400)), "init": init}


def _soundservo(*args: object, **kw: object) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "soundservo", *map(str, args)],
        stdin=kw.pop("stdin", subprocess.DEVNULL), stdout=kw.pop("stdout", subprocess.DEVNULL), stderr=subprocess.PIPE,
        cwd=ROOT, **kw,
    )  # fmt: skip


def _wait(predicate, what: str, proc: subprocess.Popen | None = None) -> None:
    """Wait for an event the test can only see on the file system (a .part file, its growth)."""
    deadline = time.monotonic() + HANG
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the child ended ({proc.returncode}) before {what}: {proc.stderr.read().decode()}")
        assert time.monotonic() < deadline, f"no {what} within {HANG} s"
        time.sleep(0.005)


SIM_DATA = 200_000  # bytes of a sim's .part beyond its metadata (its parameters, ~50 kB): messages of its own


def _running(folder: Path) -> int:
    """Seeds whose log holds messages of their own (on disk: flushed within about a second)."""
    sizes = []
    for p in _parts(folder):
        with contextlib.suppress(FileNotFoundError):  # renamed meanwhile
            sizes.append(p.stat().st_size)
    return sum(size > SIM_DATA for size in sizes)


def _parts(folder: Path) -> list[Path]:
    return sorted(folder.glob("**/*.part"))


def _grown(folder: Path, size: int = 2048):
    return lambda: _running_over(folder, size)


def _running_over(folder: Path, size: int) -> bool:
    sizes = []
    for p in _parts(folder):
        with contextlib.suppress(FileNotFoundError):  # renamed meanwhile
            sizes.append(p.stat().st_size)
    return any(s > size for s in sizes)


def _errors(proc: subprocess.Popen) -> str:
    """Wait for the child; its standard error."""
    _, err = proc.communicate(timeout=HANG)
    return err.decode()


def _end(proc: subprocess.Popen, sig: int) -> str:
    proc.send_signal(sig)
    err = _errors(proc)
    lines = err.strip().splitlines()
    assert all(CONTRACT.match(line) for line in lines), err  # standard error keeps to the contract
    return err


# ---------------------------------------------------------------- the rule, per command and signal


@pytest.mark.parametrize("sig", list(CODES), ids=[s.name for s in CODES])
def test_a_signal_keeps_the_partial_log_under_the_target_name(tmp_path, inputs, sig):
    data, ends = inputs["audio"]
    out = tmp_path / "peaks.mcap"
    proc = _soundservo("tdoa", "-", "-o", out, stdin=subprocess.PIPE)
    _wait(lambda: _parts(tmp_path), "output opened", proc)
    proc.stdin.write(data[: ends[30]])  # the header and the first 31 messages
    proc.stdin.flush()
    _wait(_grown(tmp_path), "peaks on disk", proc)
    err = _end(proc, sig)
    assert proc.returncode == CODES[sig], err
    assert err.strip().splitlines()[-1].startswith(f"Info: stopped by {sig.name}: partial log (")
    assert f"kept in {out}" in err and not _parts(tmp_path)
    reader = LogReader(out)
    assert any(m.topic == "/tdoa/peaks" for m in reader) and not reader.truncated


def test_a_partial_log_never_replaces_a_complete_one_even_with_overwrite(tmp_path, inputs):
    data, ends = inputs["audio"]
    good = tmp_path / "good.mcap"
    with LogWriter(good) as w:
        for m in _peaks(5):
            w.write(m)
    before = good.read_bytes()
    proc = _soundservo("tdoa", "-", "-o", good, "--overwrite", stdin=subprocess.PIPE)
    _wait(lambda: _parts(tmp_path), "output opened", proc)
    proc.stdin.write(data[: ends[30]])
    proc.stdin.flush()
    _wait(_grown(tmp_path), "peaks on disk", proc)
    err = _end(proc, signal.SIGINT)
    assert proc.returncode == 130, err
    assert good.read_bytes() == before  # the complete log is untouched
    cut = tmp_path / "good.interrupted.mcap"
    assert f"kept in {cut}" in err and not _parts(tmp_path)
    assert any(m.topic == "/tdoa/peaks" for m in LogReader(cut))


def test_a_run_that_ends_replaces_with_overwrite(run_cli, tmp_path, inputs):
    data, _ = inputs["audio"]
    src, out = tmp_path / "audio.mcap", tmp_path / "out.mcap"
    src.write_bytes(data)
    out.write_bytes(b"old")
    res = run_cli("tdoa", src, "-o", out, "--overwrite")
    assert res.exit_code == 0 and res.stderr == "", res.stderr
    assert out.read_bytes() != b"old" and not (tmp_path / "out.interrupted.mcap").exists()


def test_sim_sigterm_keeps_its_partial_log(tmp_path):
    out = tmp_path / "sim.mcap"
    proc = _soundservo("sim", SCENARIO, "--duration", "600", "-o", out)
    _wait(_grown(tmp_path, SIM_DATA), "simulated data on disk", proc)
    err = _end(proc, signal.SIGTERM)
    assert proc.returncode == 143, err
    assert "Info: stopped by SIGTERM: partial log (" in err and f"kept in {out}" in err
    assert not _parts(tmp_path) and any(m.topic == "/sim/truth/tdoa" for m in LogReader(out))


def test_sigterm_before_any_data_leaves_nothing(tmp_path, inputs):
    out = tmp_path / "peaks.mcap"
    proc = _soundservo("tdoa", "-", "-o", out, stdin=subprocess.PIPE)
    _wait(lambda: _parts(tmp_path), "output opened", proc)
    err = _end(proc, signal.SIGTERM)  # blocked reading its input: nothing of its own written
    assert proc.returncode == 143, err
    assert err.strip() == f"Info: stopped by SIGTERM: nothing written ({out} left as it was)"
    assert not list(tmp_path.iterdir())


def test_a_stream_output_says_what_it_sent(tmp_path, inputs):
    proc = _soundservo("sim", SCENARIO, "--duration", "600", "-o", "-", stdout=subprocess.PIPE)
    proc.stdout.read(100_000)  # the child is writing its stream
    proc.send_signal(signal.SIGTERM)
    rest = proc.stdout.read()
    err = _errors(proc)
    assert proc.returncode == 143, err
    assert re.fullmatch(r"Info: stopped by SIGTERM: the output stream closed after \d+ messages\n", err), err
    assert rest.endswith(b"\x89MCAP0\r\n")  # the stream was closed whole: its footer and magic


# ---------------------------------------------------------------- sweeps


def _sweep(tmp_path: Path, **kw: object) -> subprocess.Popen:
    runs = tmp_path / "runs"
    return _soundservo("sim", SCENARIO, "--seeds", "1-4", "--jobs", "2", "--duration", "600", "-o", runs, **kw)


def _two_cut_two_not_started(tmp_path: Path, proc: subprocess.Popen, sig: int, err: str) -> None:
    assert proc.returncode == CODES[sig], err
    summary = [line for line in err.splitlines() if line.startswith("Info: sweep stopped")]
    assert len(summary) == 1 and f"by {sig.name}" in summary[0], err
    assert "cut 1-2" in summary[0] and "not started 3-4" in summary[0], summary
    assert not _parts(tmp_path)
    logs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert logs == ["paper-a-seed001.mcap", "paper-a-seed002.mcap"]
    for name in logs:
        assert any(m.topic == "/sim/truth/tdoa" for m in LogReader(tmp_path / "runs" / name))


def test_sigterm_to_a_sweep_stops_every_seed_and_starts_none(tmp_path):
    proc = _sweep(tmp_path)
    _wait(lambda: _running(tmp_path) == 2, "two seeds running", proc)
    err = _end(proc, signal.SIGTERM)  # to the parent only: it stops the workers
    _two_cut_two_not_started(tmp_path, proc, signal.SIGTERM, err)


def test_ctrl_c_to_a_sweep_s_process_group(tmp_path):
    proc = _sweep(tmp_path, start_new_session=True)
    _wait(lambda: _running(tmp_path) == 2, "two seeds running", proc)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: every process of the group
    err = _errors(proc)
    assert all(CONTRACT.match(line) for line in err.strip().splitlines()), err
    _two_cut_two_not_started(tmp_path, proc, signal.SIGINT, err)


def _stop_on_second(item: int) -> int:
    if item == 2:
        os.kill(os.getpid(), signal.SIGTERM)  # a real signal, as if sent while seed 2 runs
        for _ in range(10_000_000):
            pass  # the handler raises here, between two bytecodes
    return item


def test_an_in_process_sweep_keeps_finished_items_and_starts_no_new_one():
    from soundservo.analysis.batch import NOT_STARTED, SweepStopped, map_logs
    from soundservo.signals import stopping

    with stopping(), pytest.raises(SweepStopped) as stop:
        map_logs(_stop_on_second, [1, 2, 3, 4], jobs=1, progress=False)
    outcomes = stop.value.outcomes
    assert stop.value.exit_status == 143
    assert [o.value for o in outcomes] == [1, None, None, None]
    assert [o.stopped for o in outcomes] == [None, "SIGTERM", NOT_STARTED, NOT_STARTED]


# ---------------------------------------------------------------- sweep and sim options, checked first


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--seed", "-1", "-o", "{tmp}/x.mcap"], "Error: Invalid value for '--seed': -1 is not in the range x>=0."),
        (["--seeds", "1-2", "-o", "{tmp}/file"], "Error: -o {tmp}/file: is a file; --seeds writes one log per seed"),
        (["--seeds", "1-2", "-o", "{tmp}/x.mcap"], "Error: -o {tmp}/x.mcap: names a log file; --seeds writes"),
        (["--seeds", "1-2", "-o", "{tmp}/runs"], "Error: {tmp}/runs/paper-a-seed002.mcap: exists (use --overwrite"),
    ],
    ids=["negative-seed", "seeds-to-a-file", "seeds-to-a-log-name", "seeds-onto-logs"],
)
def test_sim_refuses_bad_values_and_outputs_before_running(run_cli, tmp_path, args, expected):
    (tmp_path / "file").write_text("keep")
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs/paper-a-seed002.mcap").write_text("keep")
    res = run_cli("sim", SCENARIO, *(a.format(tmp=tmp_path) for a in args))
    assert res.exit_code == 2 and res.stderr.startswith(expected.format(tmp=tmp_path)), res.stderr
    assert len(res.stderr.splitlines()) == 1
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["file", "paper-a-seed002.mcap", "runs"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_robot_refuses_a_busy_port(run_cli, tmp_path):
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        res = run_cli("sim", SCENARIO, "--serve-robot", port, "-o", tmp_path / "world.mcap")
    assert res.exit_code == 2, res.stderr
    assert res.stderr == f"Error: --serve-robot {port}: the port is not free (Address already in use); pick another\n"
    assert not list(tmp_path.iterdir())


def test_serve_robot_ends_when_no_controller_comes(run_cli, tmp_path):
    port = _free_port()
    res = run_cli("sim", SCENARIO, "--serve-robot", port, "--controller-timeout", "0.3", "-o", tmp_path / "w.mcap")
    assert res.exit_code == 1, res.stderr
    assert res.stderr == f"Error: sim: no controller enabled the robot on port {port} within 0.3 s\n"
    assert not list(tmp_path.iterdir())  # nothing of its own written: no log


def test_serve_robot_ends_when_its_controller_disconnects(tmp_path):
    from soundservo.robot.driver import ArcosRobot

    port, out = _free_port(), tmp_path / "world.mcap"
    proc = _soundservo("sim", SCENARIO, "--serve-robot", port, "--duration", "600", "-o", out)
    robot = ArcosRobot.connect(f"socket://127.0.0.1:{port}", connect_timeout=HANG)  # retries until it listens
    try:
        _wait(_grown(tmp_path, SIM_DATA), "the world's audio on disk", proc)
    finally:
        robot.close()  # VEL 0, RVEL 0, ENABLE 0, CLOSE: the controller is gone
    err = _errors(proc)
    assert proc.returncode == 1, err
    assert err.splitlines()[0].startswith(f"Error: sim: the controller on port {port} disconnected"), err
    assert err.splitlines()[1].startswith("Info: cut short: partial log (") and not _parts(tmp_path)
    assert any(m.topic == "/audio" for m in LogReader(out))


# ---------------------------------------------------------------- servo: everything checked before the robot


def test_servo_refuses_its_output_before_connecting_the_robot(tmp_path, inputs):
    peaks = tmp_path / "peaks.mcap"
    peaks.write_bytes(inputs["peaks"][0])
    out = tmp_path / "run.mcap"
    out.write_text("a complete log")
    with ArcosEmulator() as emu:
        proc = _soundservo("servo", peaks, "--robot", emu.url, "--init", inputs["init"], "--desired", "0", "-o", out)
        err = _errors(proc)
        assert proc.returncode == 2 and err == f"Error: {out}: exists (use --overwrite to replace it)\n"
        assert emu.sessions == 0 and emu.names() == []  # never connected, never enabled
    assert out.read_text() == "a complete log"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (
            ["--desired", "0,0"],
            "Error: --desired gives 2 values for 1 source; servoing 2 sources (the robot first "
            "turns in place to tell them apart) needs --sources 2",
        ),
        (["--sources", "2"], "Error: --sources 2 needs 2 desired values (--desired), one per source; got 1"),
        (["--sources", "2", "--desired", "0,0"], "Error: --desired 0,0: the values must be ascending"),
        (
            ["--desired-bearing", "120"],
            "Error: --desired-bearing 120: outside -90..90 deg (a TDOA does not tell "
            "front from back; 120 deg gives the same TDOA as 60 deg)",
        ),
        (["--desired-bearing", "-95"], "Error: --desired-bearing -95: outside -90..90 deg"),
    ],
    ids=[
        "two-desired-one-source",
        "sources-without-desired",
        "not-ascending",
        "bearing-behind",
        "bearing-behind-right",
    ],
)
def test_servo_refuses_goals_it_would_change(run_cli, tmp_path, inputs, args, expected):
    peaks = tmp_path / "peaks.mcap"
    peaks.write_bytes(inputs["peaks"][0])
    with ArcosEmulator() as emu:
        res = run_cli("servo", peaks, "--robot", emu.url, *args, "-o", tmp_path / "run.mcap")
        assert emu.sessions == 0
    assert res.exit_code == 2 and res.stderr.startswith(expected), res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["peaks.mcap"]


def test_servo_with_sources_two_takes_two_desired_values(run_cli, tmp_path, inputs):
    peaks = tmp_path / "peaks.mcap"
    peaks.write_bytes(inputs["peaks"][0])
    res = run_cli("servo", peaks, "--robot", "none", "--sources", "2", "--desired", "-5e-4,3e-4", "--turn", "0",
                  "-o", tmp_path / "run.mcap")  # fmt: skip
    assert res.exit_code == 0, res.stderr
    init = [m.record for m in LogReader(tmp_path / "run.mcap") if m.topic == "/tdoa/init"]
    assert len(init) == 1 and init[0].tdoa.size == 2


def test_track_refuses_a_bearing_behind(run_cli, tmp_path, inputs):
    peaks = tmp_path / "peaks.mcap"
    peaks.write_bytes(inputs["peaks"][0])
    res = run_cli("track", peaks, "--init", inputs["init"], "--desired-bearing", "120", "-o", tmp_path / "t.mcap")
    assert res.exit_code == 2 and res.stderr.startswith("Error: --desired-bearing 120: outside -90..90 deg")


def test_track_on_a_log_cut_before_the_init_says_why(run_cli, tmp_path):
    peaks, init = tmp_path / "cut.mcap", tmp_path / "init.mcap"
    with LogWriter(peaks) as w:
        for m in _peaks(18):
            w.write(m)
    stamp = 40 * WINDOW_NS  # the init was made from 40 windows; the log was cut at 18
    with LogWriter(init) as w:
        w.write(Message("/tdoa/init", stamp, TdoaInit(stamp, [3e-4], [1.0], [0.0], 40)))
    res = run_cli("track", peaks, "--init", init, "-o", tmp_path / "t.mcap")
    assert res.exit_code == 2
    assert res.stderr == (
        f"Error: {peaks}: its 18 /tdoa/peaks messages all come before the init's stamp (2.133 s), where tracking "
        "starts: nothing to track (a log cut short?)\n"
    )


# ---------------------------------------------------------------- sound devices: bad indices, C prints


class _FakeDevices:
    """sounddevice's query_devices for one stereo input (the code under test is soundservo's check)."""

    PortAudioError = RuntimeError

    @staticmethod
    def query_devices(device, kind):
        os.write(2, b"ALSA lib pcm.c: what PortAudio prints while probing\n")  # as the C library does
        return {"index": 3, "name": "pulse", "max_input_channels": 2}


def test_a_channel_the_device_does_not_have_is_bad_input(capfd):
    from soundservo.cli._live import _device
    from soundservo.errors import BadInput

    assert _device(_FakeDevices, "pulse", (0, 1)) == 3
    with pytest.raises(BadInput, match=r"--channels 0,40: device pulse has 2 input channel\(s\), indices 0 to 1"):
        _device(_FakeDevices, "pulse", (0, 40))
    assert capfd.readouterr().err == ""  # the C library's lines were kept off standard error


# ---------------------------------------------------------------- the view: one warning for refused viewers


def test_a_viewer_with_the_old_subprotocol_gets_one_warning(caplog):
    pytest.importorskip("foxglove")
    from soundservo.view.server import _REFUSED, LiveView, parse_address

    view = LiveView(parse_address("0"))
    try:
        for _ in range(3):  # a viewer retrying
            with socket.create_connection(("127.0.0.1", view.address.port)) as s:
                s.sendall(
                    b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: "
                    b"dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                    b"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n"
                )
                assert s.recv(100).startswith(b"HTTP/1.1 400")
        _wait(lambda: sum("handshake" in r.getMessage() for r in caplog.records) >= 1 and _REFUSED.said, "warning")
    finally:
        view.close()
    said = [r for r in caplog.records if "handshake" in r.getMessage()]
    assert len(said) == 1 and said[0].levelname == "WARNING" and "foxglove.sdk.v1 only" in said[0].getMessage()


# ---------------------------------------------------------------- no .part, whatever the moment


def _command(name: str, inputs: dict, out: Path) -> list[object]:
    return {
        "tdoa": ["tdoa", "-", "-o", out],
        "servo": ["servo", "-", "--robot", "none", "--init", inputs["init"], "--desired", "0", "-o", out],
        "track": ["track", "-", "--init", inputs["init"], "-o", out],
        "init-cluster": ["init-cluster", "-", "-o", out],
    }[name]


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(["tdoa", "servo", "track", "init-cluster"]),
    sig=st.sampled_from([signal.SIGINT, signal.SIGTERM]),
    fraction=st.floats(0.0, 1.0),
)
def test_no_command_leaves_a_part_file_whenever_the_signal_comes(tmp_path_factory, inputs, name, sig, fraction):
    folder = tmp_path_factory.mktemp("moment")
    out = folder / "out.mcap"
    data, ends = inputs["audio" if name == "tdoa" else "peaks"]
    upto = ends[int(fraction * (len(ends) - 1))]  # the moment: after this many messages of input
    proc = _soundservo(*_command(name, inputs, out), stdin=subprocess.PIPE)
    _wait(lambda: _parts(folder), "output opened", proc)
    proc.stdin.write(data[:upto])
    proc.stdin.flush()
    err = _end(proc, sig)
    assert proc.returncode == CODES[sig], err
    assert not _parts(folder), err
    assert err.strip().splitlines()[-1].startswith(f"Info: stopped by {sig.name}: ")
    if out.exists():
        assert not LogReader(out).truncated and f"kept in {out}" in err
