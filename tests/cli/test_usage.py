"""What the user sees: values refused with one line and exit 2, one message style, --debug anywhere,
and `devices` with no sound card."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from soundservo.log.records import Message, TdoaPeaks
from soundservo.log.writer import LogWriter

A = 0.31 / 343
SCENARIO = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "paper-a.toml"
SS = [sys.executable, "-m", "soundservo"]


@pytest.fixture
def peaks_log(tmp_path):
    path = tmp_path / "peaks.mcap"
    with LogWriter(path, chunk_size=1024) as w:
        for i in range(1, 61):
            t = i * 53_333_333
            w.write(Message("/tdoa/peaks", t, TdoaPeaks(t, [3e-4, -2e-4], [0.9, 0.3], A)))
    return path


@pytest.fixture
def wav(tmp_path):
    path = tmp_path / "in.wav"
    sf.write(path, np.zeros((4800, 2)), 48000, subtype="PCM_16")
    return path


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["sim", SCENARIO, "--duration", "-5"], "'-5' is not a positive, finite number of seconds"),
        (["sim", SCENARIO, "--duration", "0"], "'0' is not a positive, finite number of seconds"),
        (["sim", SCENARIO, "--duration", "nan"], "'nan' is not a positive, finite number of seconds"),
        (["sim", SCENARIO, "--seeds", "3-1"], "'3-1' is an empty range (A-B needs A <= B)"),
        (["sim", SCENARIO, "--jobs", "-1"], "Invalid value for '--jobs'"),
        (["servo", "PEAKS", "--robot", "sim", "--duration", "-1"], "'-1' is not a positive, finite number"),
        (["capture", "--wav", "WAV", "--duration", "-3"], "'-3' is not a positive, finite number"),
    ],
    ids=[
        "sim-duration-neg",
        "sim-duration-0",
        "sim-duration-nan",
        "sim-seeds-empty",
        "sim-jobs-neg",
        "servo-duration-neg",
        "capture-duration-neg",
    ],
)
def test_bad_values_are_one_line_and_exit_2(run_cli, tmp_path, peaks_log, wav, args, expected):
    args = [{"PEAKS": peaks_log, "WAV": wav}.get(a, a) for a in args]
    out = tmp_path / "out.mcap"
    res = run_cli(*args, "-o", out)
    assert res.exit_code == 2
    (line,) = res.stderr.splitlines()
    assert line.startswith("Error: ") and expected in line and f" {args[0]} -h'" in line
    assert not out.exists() and res.stdout == ""


def test_capture_duration_cuts_a_file(run_cli, tmp_path, wav):
    from soundservo.log.reader import LogReader

    out = tmp_path / "a.mcap"
    assert run_cli("capture", "--wav", wav, "--duration", "0.05", "-o", out).exit_code == 0
    assert sum(len(m.record.samples) for m in LogReader(out)) == 2400  # 0.05 s of the file's 0.1 s


def test_debug_works_after_the_subcommand(run_cli, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a log")
    plain = run_cli("tdoa", bad, "-o", tmp_path / "x.mcap")
    assert plain.exit_code == 2 and plain.stderr == f"Error: {bad}: not an MCAP file\n"
    for args in (["--debug", "tdoa", bad], ["tdoa", bad, "--debug"]):
        res = run_cli(*args, "-o", tmp_path / "x.mcap")
        assert res.exit_code == 2 and "Traceback" in res.stderr
        assert res.stderr.splitlines()[-1] == f"Error: {bad}: not an MCAP file"


def test_warnings_and_errors_share_one_style(tmp_path, peaks_log):
    data = peaks_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = subprocess.run(
        [*SS, "init-cluster", str(cut), "--sources", "1", "-o", str(tmp_path / "i.mcap")],
        capture_output=True, text=True,
    )  # fmt: skip
    lines = [line for line in res.stderr.splitlines() if ":" in line and line.split(":")[0].isalpha()]
    assert res.returncode == 0 and any(line.startswith("Warning: ") and "cut off" in line for line in lines)
    assert not any(line.split(":")[0] in ("WARNING", "ERROR", "INFO") for line in res.stderr.splitlines())


class _NoCards:
    @staticmethod
    def query_devices():
        return [{"name": "HDMI out", "max_input_channels": 0, "default_samplerate": 48000.0}]


def test_devices_says_when_there_is_no_sound_card(run_cli, monkeypatch):
    import soundservo.cli._live as live

    monkeypatch.setattr(live, "import_sounddevice", lambda: _NoCards)
    res = run_cli("devices")
    assert res.exit_code == 0 and res.stdout == ""
    assert res.stderr.startswith("Warning: PortAudio sees no sound input device") and "apt install" in res.stderr


def test_malloc_tuning_is_harmless_and_repeatable() -> None:
    """The heap settings the commands start with (glibc mallopt; a no-op elsewhere) can be applied
    twice, and memory then still comes and goes correctly (large arrays written, read and freed)."""
    import subprocess
    import sys

    code = (
        "import numpy as np; from soundservo.cli.main import _tune_malloc; _tune_malloc(); _tune_malloc(); "
        "t = sum(float(np.full(n, 1.0).sum()) for n in [1 << 17, 1 << 20, 1 << 22, 1 << 18] * 20); print(t)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(out.stdout) == 20.0 * ((1 << 17) + (1 << 20) + (1 << 22) + (1 << 18))
