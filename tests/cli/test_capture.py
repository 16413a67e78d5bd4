"""`soundservo capture --wav`: any readable file, the chosen pair, the sample clock, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from soundservo.log.reader import LogReader


def _tone(n=4800, channels=4, rate=48000):
    t = np.arange(n) / rate
    return np.stack([0.1 * (c + 1) * np.sin(2 * np.pi * 300 * (c + 1) * t) for c in range(channels)], axis=1)


@pytest.mark.parametrize(
    ("fmt", "subtype"), [("WAV", "PCM_16"), ("FLAC", "PCM_16"), ("OGG", "VORBIS"), ("WAV", "FLOAT")]
)
def test_capture_formats_and_channel_pair(run_cli, tmp_path, fmt, subtype):
    x = _tone()
    src = tmp_path / f"in.{fmt.lower()}"
    sf.write(src, x, 48000, format=fmt, subtype=subtype)
    out = tmp_path / "a.mcap"
    res = run_cli("capture", "--wav", src, "--channels", "3,1", "--file-frame", "256", "-o", out)
    assert res.exit_code == 0, res.output
    msgs = list(LogReader(out))
    assert [m.log_time for m in msgs[:3]] == [0, 5_333_333, 10_666_666]  # 256 samples at 48 kHz
    samples = np.concatenate([m.record.samples for m in msgs])
    assert samples.shape == (4800, 2) and all(m.record.rate == 48000 for m in msgs)
    if subtype == "PCM_16":
        assert np.array_equal(samples, sf.read(src, dtype="int16")[0][:, [3, 1]])  # bit exact
    else:  # float data: full scale 1.0 -> 32768, rounded
        decoded = sf.read(src, dtype="float64")[0][:, [3, 1]]
        assert np.max(np.abs(samples - np.rint(decoded * 32768))) <= 1


def test_capture_other_rate_and_frame(run_cli, tmp_path):
    src = tmp_path / "in.wav"
    sf.write(src, _tone(1000, 2, 16000), 16000)
    res = run_cli("capture", "--wav", src, "--frame", "300", "-o", tmp_path / "a.mcap")
    assert res.exit_code == 0
    msgs = list(LogReader(tmp_path / "a.mcap"))
    assert [len(m.record.samples) for m in msgs] == [300, 300, 300, 100]
    assert msgs[1].log_time == 300 * 1_000_000_000 // 16000


def test_file_messages_are_file_frame_long_unless_frame_is_given(run_cli, tmp_path):
    src = tmp_path / "in.wav"
    sf.write(src, _tone(100_000, 2), 48000)
    sizes = {}
    for args in ([], ["--file-frame", "30000"], ["--frame", "512"], ["--frame", "512", "--file-frame", "40000"]):
        out = tmp_path / f"{len(sizes)}.mcap"
        assert run_cli("capture", "--wav", src, *args, "-o", out).exit_code == 0
        reader = LogReader(out)
        sizes[" ".join(args)] = [len(m.record.samples) for m in reader]
        assert reader.metadata[0][1]["parameters"].count(f'"message_frames": {sizes[" ".join(args)][0]}') == 1
    assert sizes[""] == [48000, 48000, 4000]  # the default: 1 s messages from a file
    assert sizes["--file-frame 30000"] == [30000] * 3 + [10000]
    assert sizes["--frame 512"] == [512] * 195 + [160]
    assert sizes["--frame 512 --file-frame 40000"] == [40000, 40000, 20000]


@pytest.mark.parametrize(
    ("data", "rate", "args", "expected"),
    [
        (_tone(4800, 1), 48000, [], "1 channel(s)"),
        (_tone(4800, 2), 6000, [], "below 8000 Hz"),
        (_tone(4800, 2), 8000, [], "below the lowest accepted, 16000 Hz"),
        (_tone(4800, 2), 48000, ["--channels", "0,2"], "has 2"),
        (np.zeros((0, 2)), 48000, [], "no samples"),
    ],
    ids=["mono", "low-rate", "below-processing-rate", "missing-channel", "empty"],
)
def test_capture_bad_files(run_cli, tmp_path, data, rate, args, expected):
    src = tmp_path / "in.wav"
    sf.write(src, data, rate)
    out = tmp_path / "a.mcap"
    res = run_cli("capture", "--wav", src, *args, "-o", out)
    assert res.exit_code == 2
    assert res.stderr.startswith("Error: ") and str(src) in res.stderr and expected in res.stderr
    assert not out.exists()


def test_capture_nan_keeps_what_was_written(run_cli, tmp_path):
    x = _tone(48000 * 3, 2)
    x[48000 * 2 + 5, 1] = np.nan  # 2 s in: after the first two blocks (whole 1 s messages) were written
    src = tmp_path / "nan.wav"
    sf.write(src, x, 48000, subtype="FLOAT")
    out = tmp_path / "a.mcap"
    res = run_cli("capture", "--wav", src, "-o", out)
    assert res.exit_code == 2 and "NaN" in res.stderr and str(src) in res.stderr
    msgs = list(LogReader(out))  # the log is closed and valid, with the audio before the bad block
    # the file is read in whole messages (48000 samples): the two before the bad block's are there
    assert len(msgs) == 2 and all(len(m.record.samples) == 48000 for m in msgs)


def test_capture_unreadable_and_usage(run_cli, tmp_path):
    src = tmp_path / "x.wav"
    src.write_text("not audio")
    res = run_cli("capture", "--wav", src, "-o", tmp_path / "a.mcap")
    assert res.exit_code == 2 and "not a readable sound file" in res.stderr
    res = run_cli("capture", "-o", tmp_path / "a.mcap")
    assert res.exit_code == 2 and "exactly one of" in res.stderr
    res = run_cli("capture", "--wav", src, "--channels", "0", "-o", tmp_path / "a.mcap")
    assert res.exit_code == 2 and "L,R" in res.stderr
