"""Tools that are not soundservo read every kind of log soundservo writes: a file (zstd chunks), one
without /audio, one that carries /audio (chunks stored as they are, as capture writes it), a stream,
and a pass-through that copied its input's chunk whole. Each is read by mcap's own readers (seeking
and streaming, every CRC checked), decoded by mcap-ros2-support and by rosbags, and gives back every
message's bytes and values."""

from __future__ import annotations

import io
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from soundservo.cli.runner import open_output, run_stage_on_logs
from soundservo.log.codec import encode
from soundservo.log.records import Message
from soundservo.log.writer import LogWriter

KINDS = ("file", "file without /audio", "file with /audio", "stream", "pass-through")


class _Answer:
    """A stage that answers each /audio message with a given /tdoa/peaks message."""

    name = "answer"
    topics = frozenset({"/audio"})
    writes = frozenset({"/tdoa/peaks"})

    def __init__(self, answer: Message) -> None:
        self.answer = answer

    def process(self, msg: Message) -> list[Message]:
        return [self.answer]

    def finish(self) -> list[Message]:
        return []

    def parameters(self) -> dict[str, object]:
        return {}


def _write(writer: LogWriter, messages: list[Message]) -> None:
    with writer:
        for m in messages:
            writer.write(m)


def _written(kind: str, folder: Path, messages: list[Message]) -> tuple[Path, list[Message], str | None]:
    """A log of `kind`; the messages it holds, and its chunks' compression (None: no chunks)."""
    path = folder / "x.mcap"
    if kind == "file":
        _write(LogWriter(path), messages)
        return path, messages, "zstd"
    if kind == "file without /audio":
        held = [m for m in messages if m.topic != "/audio"]
        _write(open_output(str(path), overwrite=False), held)
        return path, held, "zstd"
    if kind == "file with /audio":
        _write(open_output(str(path), overwrite=False, audio=True), messages)
        return path, messages, ""
    if kind == "stream":
        # in log-time order, as a stage's stream is: rosbags reads an unindexed MCAP only in that order
        held = sorted(messages, key=lambda m: m.log_time)
        buf = io.BytesIO()
        _write(LogWriter(buf), held)
        path.write_bytes(buf.getvalue())
        return path, held, None
    src = folder / "input.mcap"  # a capture's log (one chunk), passed through by a stage of its own topic
    answer = next(m for m in messages if m.topic == "/tdoa/peaks")
    held = [m for m in messages if m.topic != "/tdoa/peaks"]
    _write(open_output(str(src), overwrite=False, audio=True), held)
    writer = open_output(str(path), overwrite=False, audio=True)
    with writer:
        run_stage_on_logs(_Answer(answer), str(src), writer, metadata={"stage": "answer"})
    assert writer.chunks_copied == 1
    return path, [*held, answer], ""


@pytest.fixture(params=KINDS)
def log(request, tmp_path, messages) -> tuple[Path, list[Message], str | None]:
    return _written(request.param, tmp_path, messages)


def _stored(messages: list[Message]) -> Counter:
    return Counter((m.topic, m.log_time, encode(m.record)) for m in messages)


def _check_values(by_topic: dict[str, list]) -> None:
    """The values of the sample messages (tests/conftest.py), as a foreign decoder gives them."""
    if "/audio" in by_topic:
        audio = by_topic["/audio"][0]
        assert audio.format == "pcm-s16" and audio.sample_rate == 48000 and audio.number_of_channels == 2
        rng = np.random.default_rng(1)
        want = rng.integers(-32768, 32767, size=(256, 2), dtype=np.int16)
        assert np.array_equal(np.frombuffer(bytes(audio.data), "<i2").reshape(-1, 2), want)
    peaks = by_topic["/tdoa/peaks"][0]
    assert list(peaks.tdoa) == [3.1e-4, -1e-4] and peaks.a == 0.31 / 343
    init = by_topic["/tdoa/init"][0]
    assert list(init.tdoa) == [-4e-4, 2e-4] and init.windows == 40 and init.desired is True
    assert by_topic["/cmd_vel"][0].linear.x == 0.25 and by_topic["/cmd_vel"][0].angular.z == -0.5
    odom = by_topic["/odom"][0]
    assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
    q = odom.pose.pose.orientation
    assert math.isclose(2 * math.atan2(q.z, q.w), 2.5, abs_tol=1e-12)
    track = by_topic["/track"][0]
    assert list(track.measured) == [True, False]
    assert np.allclose(track.error, np.array([-4e-4, 2e-4]) - np.array([-3e-4, 3e-4]))
    assert by_topic["/tf"][0].transforms[0].child_frame_id == "base_link"
    assert len(by_topic["/sim/truth/sources"][0].poses) == 2


def test_mcaps_readers_read_every_message(log):
    path, held, compression = log
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        seeking = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert summary is not None and summary.statistics.message_count == len(held)
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {c.compression for c in summary.chunk_indexes} == (set() if compression is None else {compression})
    streaming = NonSeekingReader(io.BytesIO(path.read_bytes()), validate_crcs=True)
    in_order = [(c.topic, m.log_time, m.data) for _, c, m in streaming.iter_messages(log_time_order=False)]
    assert Counter(seeking) == Counter(in_order) == _stored(held)


def test_mcap_ros2_decodes_every_message(log):
    path, held, _ = log
    with open(path, "rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert Counter((c.topic, m.log_time) for _, c, m, _ in decoded) == Counter((m.topic, m.log_time) for m in held)
    by_topic: dict[str, list] = {}
    for _, channel, _, value in decoded:
        by_topic.setdefault(channel.topic, []).append(value)
    _check_values(by_topic)


def test_rosbags_decodes_every_message(log):
    path, held, _ = log
    with AnyReader([path]) as reader:
        got = [(c.topic, t, bytes(raw), reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert Counter((topic, t, raw) for topic, t, raw, _ in got) == _stored(held)
    by_topic: dict[str, list] = {}
    for topic, _, _, value in got:
        by_topic.setdefault(topic, []).append(value)
    _check_values(by_topic)
