"""`init-cluster` with /audio in its input: the voiced anchor from the command line."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import soundfile as sf

from soundservo.log.reader import LogReader

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stages"))
from test_harmonic import SAMPLE, scene


def _init(path: Path) -> np.ndarray:
    with LogReader(path, topics={"/tdoa/init"}) as r:
        (entry,) = list(r.entries())
    return np.asarray(entry.message.record.tdoa)


def test_init_cluster_anchors_on_the_voice_of_the_logs_audio(run_cli, tmp_path, caplog):
    """capture --wav -> tdoa (which keeps /audio) -> init-cluster --sources 2: the voice (+6 samples,
    next to a white noise 3 dB louder at -9) and the noise; the table says the anchor. Without /audio
    (tdoa --no-passthrough) a warning says the peaks alone decide, and --selection coactivity is the same."""
    wav = tmp_path / "scene.wav"
    sf.write(wav, scene(seconds=9.0, rate=48000), 48000, subtype="PCM_16")
    audio, peaks, bare = tmp_path / "a.mcap", tmp_path / "p.mcap", tmp_path / "bare.mcap"
    assert run_cli("capture", "--wav", wav, "-o", audio).exit_code == 0
    assert run_cli("tdoa", audio, "-o", peaks).exit_code == 0
    assert run_cli("tdoa", audio, "--no-passthrough", "-o", bare).exit_code == 0
    res = run_cli("init-cluster", peaks, "--sources", "2", "-o", tmp_path / "i.mcap")
    assert res.exit_code == 0 and "voiced anchor: +3" in res.stderr  # +375 us
    np.testing.assert_allclose(_init(tmp_path / "i.mcap"), [-9 * SAMPLE, 6 * SAMPLE], atol=0.5 * SAMPLE)
    assert "no /audio" not in caplog.text
    res = run_cli("init-cluster", bare, "--sources", "2", "-o", tmp_path / "j.mcap")
    assert res.exit_code == 0 and "no /audio" in caplog.text and "bare.mcap" in caplog.text
    caplog.clear()
    res = run_cli("init-cluster", peaks, "--sources", "2", "--selection", "coactivity", "-o", tmp_path / "k.mcap")
    assert res.exit_code == 0 and "no /audio" not in caplog.text and "anchor" not in res.stderr
    np.testing.assert_array_equal(_init(tmp_path / "j.mcap"), _init(tmp_path / "k.mcap"))
    assert "--selection [best|coactivity|anchored]" in run_cli("init-cluster", "--help").output


def test_init_cluster_shows_and_takes_the_onset_cue(run_cli, tmp_path):
    """The table gives each cluster's onset correlation when a voice was heard (a dash without /audio);
    a --config file's anchored_onset_weight sets the cue's power (0 = off) and is in the log's metadata;
    a bad one is refused in one line naming the file, the table and the key. Settings beyond the run's
    few live in --config files: the command line has no option for them."""
    wav = tmp_path / "scene.wav"
    sf.write(wav, scene(seconds=9.0), 16000, subtype="PCM_16")
    audio, peaks, bare = tmp_path / "a.mcap", tmp_path / "p.mcap", tmp_path / "bare.mcap"
    assert run_cli("capture", "--wav", wav, "-o", audio).exit_code == 0
    assert run_cli("tdoa", audio, "-o", peaks).exit_code == 0
    assert run_cli("tdoa", audio, "--no-passthrough", "-o", bare).exit_code == 0
    off, bad = tmp_path / "off.toml", tmp_path / "bad.toml"
    off.write_text("[init_cluster]\nanchored_onset_weight = 0.0\n")
    bad.write_text("[init_cluster]\nanchored_onset_weight = -1.0\n")
    res = run_cli("init-cluster", peaks, "--sources", "2", "--config", off, "-o", tmp_path / "i.mcap")
    assert res.exit_code == 0 and "onset" in res.stderr
    rows = [line for line in res.stderr.splitlines() if "yes" in line]
    assert len(rows) == 1 and "-" not in rows[0].split("│")[7]  # a number in the onset column
    np.testing.assert_allclose(_init(tmp_path / "i.mcap"), [-9 * SAMPLE, 6 * SAMPLE], atol=0.5 * SAMPLE)
    with LogReader(tmp_path / "i.mcap") as r:
        list(r.entries())  # the metadata records are read with the log
        params = [dict(v)["parameters"] for _, v in r.metadata if dict(v).get("stage") == "init_cluster"]
    assert len(params) == 1 and '"anchored_onset_weight": 0.0' in params[0]
    res = run_cli("init-cluster", bare, "--sources", "2", "-o", tmp_path / "j.mcap")
    rows = [line for line in res.stderr.splitlines() if "yes" in line]
    assert rows and all(row.split("│")[7].strip() == "-" for row in rows)
    res = run_cli("init-cluster", peaks, "--sources", "2", "--config", bad, "-o", tmp_path / "k.mcap")
    assert res.exit_code == 2 and not (tmp_path / "k.mcap").exists()
    (line,) = res.stderr.strip().splitlines()
    assert line == f"Error: {bad}: [init_cluster]: anchored_onset_weight must be >= 0, got -1.0"
    usage = run_cli("init-cluster", "--help").output
    assert "--anchored-onset-weight" not in usage and "--multi-windows" not in usage and "--keep-zero" in usage


def test_init_cluster_reads_a_turn_from_the_logs_odometry(run_cli, tmp_path):
    """A log with /audio and /odom whose heading turns after the still windows (as a servo log has
    them): init-cluster takes the turn into account and its table reads the onset evidence at each
    turn's TDOA (it raised before the table knew A). The scene is still, so a 3 deg turn read from /odom
    moves its pooled TDOAs by under a sample."""
    import math

    from soundservo.log.records import Message, Odometry
    from soundservo.log.writer import LogWriter

    wav = tmp_path / "scene.wav"
    sf.write(wav, scene(seconds=9.0, rate=48000), 48000, subtype="PCM_16")
    audio, peaks, turned = tmp_path / "a.mcap", tmp_path / "p.mcap", tmp_path / "t.mcap"
    assert run_cli("capture", "--wav", wav, "-o", audio).exit_code == 0
    assert run_cli("tdoa", audio, "-o", peaks).exit_code == 0
    with LogReader(peaks) as r, LogWriter(turned) as w:
        windows = 0
        for m in r:
            if m.topic == "/tdoa/peaks":
                windows += 1
                theta = math.radians(3.0) * math.sin(math.pi * max(0, windows - 100) / 60)
                w.write(Message("/odom", m.log_time, Odometry(m.log_time, 0.0, 0.0, theta)))
            w.write(m)
    config = tmp_path / "first.toml"
    config.write_text("[init_cluster]\nmulti_windows = 100\nturn_windows = 60\n")
    res = run_cli("init-cluster", turned, "--sources", "2", "--config", config, "-o", tmp_path / "i.mcap")
    assert res.exit_code == 0, res.stderr
    np.testing.assert_allclose(_init(tmp_path / "i.mcap"), [-9 * SAMPLE, 6 * SAMPLE], atol=1.0 * SAMPLE)
    onset_column = [line.split("│")[7].strip() for line in res.stderr.splitlines() if line.count("│") >= 9]
    assert onset_column and all(v != "-" for v in onset_column), onset_column  # the onset evidence, per turn
