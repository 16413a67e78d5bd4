"""Tools that are not soundservo read every message soundservo writes (rosbags and mcap-ros2)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from soundservo.log.writer import LogWriter


def _write(path, messages):
    with LogWriter(path) as w:
        for m in messages:
            w.write(m)


def test_rosbags_anyreader_decodes_everything(tmp_path, messages):
    path = tmp_path / "x.mcap"
    _write(path, messages)
    with AnyReader([Path(path)]) as reader:
        got = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert sorted((t, ts) for t, ts, _ in got) == sorted((m.topic, m.log_time) for m in messages)
    by_topic = {}
    for topic, _, msg in got:
        by_topic.setdefault(topic, []).append(msg)
    audio = by_topic["/audio"][0]
    assert audio.format == "pcm-s16" and audio.sample_rate == 48000 and audio.number_of_channels == 2
    assert np.array_equal(np.frombuffer(audio.data.tobytes(), "<i2").reshape(-1, 2), messages[0].record.samples)
    peaks = by_topic["/tdoa/peaks"][0]
    assert list(peaks.tdoa) == [3.1e-4, -1e-4] and peaks.a == 0.31 / 343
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


def test_mcap_ros2_decoder_decodes_everything(tmp_path, messages):
    path = tmp_path / "x.mcap"
    _write(path, messages)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages())
    assert len(decoded) == len(messages)
    init = next(m for _, c, _, m in decoded if c.topic == "/tdoa/init")
    assert list(init.tdoa) == [-4e-4, 2e-4] and init.windows == 40 and init.desired is True
