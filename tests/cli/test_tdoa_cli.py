"""`soundservo tdoa` and `init-cluster` from the command line: the pipe chain, options, bad inputs."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from soundservo.log.reader import LogReader
from soundservo.log.records import Audio, Message
from soundservo.log.writer import LogWriter

SS = [sys.executable, "-m", "soundservo"]


@pytest.fixture
def stereo_wav(tmp_path):
    """3 s of noise at 48 kHz, the right channel 10 samples late (a source on the left)."""
    rng = np.random.default_rng(2)
    s = 0.1 * rng.standard_normal(48000 * 3 + 10)
    path = tmp_path / "in.wav"
    sf.write(path, np.stack([s[10:], s[:-10]], axis=1), 48000, subtype="PCM_16")
    return path


def _peaks(path):
    return [m.record for m in LogReader(path) if m.topic == "/tdoa/peaks"]


def test_pipe_chain_gives_exactly_the_file_peaks(stereo_wav, tmp_path):
    audio, peaks = tmp_path / "a.mcap", tmp_path / "p.mcap"
    subprocess.run([*SS, "capture", "--wav", stereo_wav, "-o", audio], check=True)
    subprocess.run([*SS, "tdoa", audio, "-o", peaks], check=True)
    cap = subprocess.Popen([*SS, "capture", "--wav", stereo_wav, "-o", "-"], stdout=subprocess.PIPE)
    chain = subprocess.run([*SS, "tdoa", "-", "-o", "-"], stdin=cap.stdout, capture_output=True, timeout=120)
    cap.stdout.close()
    assert cap.wait() == 0 and chain.returncode == 0, chain.stderr
    piped = tmp_path / "piped.mcap"
    piped.write_bytes(chain.stdout)
    a, b = _peaks(peaks), _peaks(piped)
    assert len(a) == 56 and len(a) == len(b)  # 3 s / 53.3 ms
    assert all(x == y for x, y in zip(a, b, strict=True))
    assert np.median([p.tdoa[0] for p in a]) * 48000 == pytest.approx(10, abs=0.2)  # left: tau > 0
    # the last log of a chain holds every stage: the audio went through, with both stages' parameters
    reader = LogReader(piped)
    topics = {m.topic for m in reader}
    assert topics == {"/audio", "/tdoa/peaks"}
    assert [v["stage"] for n, v in reader.metadata] == ["tdoa", "capture"]


def test_peaks_do_not_depend_on_the_audio_message_size(stereo_wav, tmp_path, run_cli):
    """1 s messages (the file default), the sound card's 256 and an odd size give the same peaks, bit for bit."""
    peaks = []
    for frames in ("48000", "256", "1001"):
        audio, out = tmp_path / f"a{frames}.mcap", tmp_path / f"p{frames}.mcap"
        assert run_cli("capture", "--wav", stereo_wav, "--file-frame", frames, "-o", audio).exit_code == 0
        assert {len(m.record.samples) for m in LogReader(audio)} >= {int(frames)}
        assert run_cli("tdoa", audio, "-o", out).exit_code == 0
        peaks.append(_peaks(out))
    assert len(peaks[0]) == 56
    for other in peaks[1:]:
        assert len(other) == len(peaks[0]) and all(x == y for x, y in zip(peaks[0], other, strict=True))


def _chunk_compressions(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {c.compression for c in summary.chunk_indexes}


def test_logs_of_audio_have_uncompressed_chunks_others_zstd(stereo_wav, tmp_path, run_cli):
    """capture, and tdoa passing the audio through: chunks stored as they are (zstd saves 8-14 % of
    int16 audio for its CPU on both sides); tdoa without the audio: zstd. mcap's own reader reads all."""
    from mcap.reader import make_reader

    audio, through, alone = tmp_path / "a.mcap", tmp_path / "p.mcap", tmp_path / "q.mcap"
    assert run_cli("capture", "--wav", stereo_wav, "-o", audio).exit_code == 0
    assert run_cli("tdoa", audio, "-o", through).exit_code == 0
    assert run_cli("tdoa", audio, "--no-passthrough", "-o", alone).exit_code == 0
    assert _chunk_compressions(audio) == {""} and _chunk_compressions(through) == {""}
    assert _chunk_compressions(alone) == {"zstd"}
    for path, count in ((audio, 3), (through, 3 + 56), (alone, 56)):
        with open(path, "rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages()) == count
    assert _peaks(through) == _peaks(alone)


def test_options_and_config_reach_the_log(stereo_wav, tmp_path, run_cli):
    audio = tmp_path / "a.mcap"
    assert run_cli("capture", "--wav", stereo_wav, "-o", audio).exit_code == 0
    cfg = tmp_path / "c.toml"
    cfg.write_text("[tdoa]\npooling = 'sum'\npeaks = 4\ngate_dbfs = 'off'\n")
    out = tmp_path / "p.mcap"
    res = run_cli("tdoa", audio, "--config", cfg, "-o", out)
    assert res.exit_code == 0, res.output
    assert all(len(p.tdoa) <= 4 for p in _peaks(out))
    reader = LogReader(out)
    list(reader)
    params = __import__("json").loads(dict(reader.metadata[0][1])["parameters"])
    tdoa = params["tdoa"]
    assert params["preset"] == "default"
    assert (tdoa["pooling"], tdoa["peaks"], tdoa["gate_dbfs"]) == ("sum", 4, None)  # "off" turns the gate off
    bad = tmp_path / "bad.toml"
    bad.write_text("[tdoa]\npoolng = 'sum'\n")
    res = run_cli("tdoa", audio, "--config", bad, "-o", tmp_path / "q.mcap")
    assert res.exit_code == 2 and "bad.toml: [tdoa]: unknown setting 'poolng'" in res.stderr


def _audio_log(path, samples, rate):
    with LogWriter(path) as w:
        for i in range(0, len(samples), 256):
            t = i * 1_000_000_000 // rate
            w.write(Message("/audio", t, Audio(t, rate, samples[i : i + 256])))
    return path


@pytest.mark.parametrize(
    ("channels", "rate", "expected"),
    [(1, 48000, "expected 2"), (3, 48000, "expected 2"), (2, 6000, "below")],
    ids=["mono", "three-channels", "low-rate"],
)
def test_tdoa_bad_audio(run_cli, tmp_path, channels, rate, expected):
    samples = np.zeros((4096, channels), np.int16)
    log = _audio_log(tmp_path / "a.mcap", samples, rate)
    res = run_cli("tdoa", log, "-o", tmp_path / "p.mcap")
    assert res.exit_code == 2 and str(log) in res.stderr and expected in res.stderr


def test_silence_gives_empty_peak_lists(run_cli, tmp_path):
    log = _audio_log(tmp_path / "a.mcap", np.zeros((48000, 2), np.int16), 48000)
    res = run_cli("tdoa", log, "-o", tmp_path / "p.mcap")
    assert res.exit_code == 0
    peaks = _peaks(tmp_path / "p.mcap")
    assert len(peaks) == 18 and all(p.tdoa.size == 0 for p in peaks)


def test_init_cluster_bad_k(run_cli, stereo_wav, tmp_path):
    audio, peaks = tmp_path / "a.mcap", tmp_path / "p.mcap"
    assert run_cli("capture", "--wav", stereo_wav, "-o", audio).exit_code == 0
    assert run_cli("tdoa", audio, "-o", peaks).exit_code == 0
    res = run_cli("init-cluster", peaks, "--sources", "0", "-o", tmp_path / "i0.mcap")
    assert res.exit_code == 2 and "sources" in res.stderr
    res = run_cli("init-cluster", peaks, "--sources", "6", "-o", tmp_path / "i6.mcap")
    assert res.exit_code == 2 and "more than the 5 peaks" in res.stderr


def test_closed_downstream_pipe(stereo_wav):
    cap = subprocess.Popen([*SS, "capture", "--wav", stereo_wav, "-o", "-"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=False)  # fmt: skip
    cap.stdout.read(100)
    cap.stdout.close()  # the next stage died
    err = cap.stderr.read().decode()
    assert cap.wait(timeout=60) == 1
    assert "output pipe was closed" in err and "Traceback" not in err and "Exception ignored" not in err


def test_front_end_options_reach_the_stage_and_the_log(stereo_wav, tmp_path, run_cli):
    """The front end's settings: the paper's form from a --config file equals the paper's config, and
    the defaults (coherence-weighted context) are what the log says they are."""
    import dataclasses

    from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

    audio = tmp_path / "a.mcap"
    assert run_cli("capture", "--wav", stereo_wav, "-o", audio).exit_code == 0
    toml = tmp_path / "paper-form.toml"
    toml.write_text(
        f"[tdoa]\ntaper = 'rect'\npooling = 'max'\nanalysis_frame = {256 / 48000!r}\nframe_overlap = 0\n"
        "context = 1\nweighting = 'phat'\ngate_score = 0.2\n"
    )
    out = tmp_path / "p.mcap"
    res = run_cli("tdoa", audio, "--config", toml, "-o", out)
    assert res.exit_code == 0, res.output
    samples = np.concatenate([m.record.samples for m in LogReader(audio) if m.topic == "/audio"]) / 32768.0
    cfg = TdoaConfig(
        taper="rect", pooling="max", analysis_frame=256 / 48000, frame_overlap=0.0, context=1, weighting="phat",
        gate_score=0.2,
    )  # fmt: skip
    assert _peaks(out) == tdoa_of_signal(samples, 48000, cfg)
    default = tmp_path / "d.mcap"
    assert run_cli("tdoa", audio, "-o", default).exit_code == 0
    reader = LogReader(default)
    list(reader)
    params = __import__("json").loads(dict(reader.metadata[0][1])["parameters"])["tdoa"]
    assert (params["weighting"], params["context"], params["frame_overlap"]) == ("msc", 3, 0.5)
    paper = tmp_path / "paper.mcap"
    assert run_cli("tdoa", audio, "--preset", "paper", "-o", paper).exit_code == 0
    paper_cfg = dataclasses.replace(cfg, gate_score=None, onset_frames=0, context_decay=1.0)
    assert _peaks(paper) == tdoa_of_signal(samples, 48000, paper_cfg)
    assert _peaks(default) == tdoa_of_signal(samples, 48000, TdoaConfig())
