"""LogWriter.write_all (a stage's outputs for one input message at once): the same file, byte for byte,
as writing them one by one, whatever the batches, topics (channels registered mid-batch), times (going
back too) and chunk sizes (chunks closed mid-batch); a view still gets every message."""

from __future__ import annotations

import io

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soundservo.log import writer as writer_module
from soundservo.log.reader import LogReader
from soundservo.log.records import CmdVel, Message, TdoaPeaks, TdoaTrack
from soundservo.log.writer import LogWriter
from soundservo.view.tee import ViewTee

A = 0.31 / 343

_ONE = st.tuples(
    st.sampled_from(["/tdoa/peaks", "/track", "/cmd_vel"]),
    st.integers(0, 10**12),  # log time (ns): any order
    st.lists(st.floats(-A, A), max_size=5),
)


def _message(topic: str, t: int, taus: list[float]) -> Message:
    if topic == "/tdoa/peaks":
        return Message(topic, t, TdoaPeaks(t, taus, [0.5] * len(taus), A, 1e-3))
    if topic == "/track":
        return Message(topic, t, TdoaTrack(t, taus, [True] * len(taus), [0.0] * len(taus)))
    return Message(topic, t, CmdVel(len(taus) * 0.1, -0.2))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    batches=st.lists(st.lists(_ONE, max_size=25), min_size=1, max_size=8),
    chunk_size=st.sampled_from([1, 300, 4096, 1 << 20]),
    compress=st.booleans(),
)
def test_same_bytes_as_one_by_one(tmp_path, monkeypatch, batches, chunk_size, compress):
    monkeypatch.setattr(writer_module, "_FLUSH_PERIOD_S", 1e9)  # no chunk closed by the clock
    messages = [[_message(*m) for m in batch] for batch in batches]
    one, many = tmp_path / "one.mcap", tmp_path / "many.mcap"
    with LogWriter(one, overwrite=True, chunk_size=chunk_size, compress=compress) as w:
        for batch in messages:
            for m in batch:
                w.write(m)
    with LogWriter(many, overwrite=True, chunk_size=chunk_size, compress=compress) as w:
        for batch in messages:
            w.write_all(batch)
        assert w.count == w.produced == sum(len(b) for b in messages)
    assert many.read_bytes() == one.read_bytes()
    with LogReader(many) as r:
        assert [(m.topic, m.log_time) for m in r] == [(m.topic, m.log_time) for b in messages for m in b]


def test_a_stream_and_a_view_get_each_message(tmp_path):
    batch = [_message("/tdoa/peaks", k, [1e-4]) for k in range(5)]
    out = io.BytesIO()
    with LogWriter(out) as w:
        w.write_all(batch)
    assert [m.log_time for m in LogReader(io.BytesIO(out.getvalue()))] == list(range(5))
    seen: list[int] = []

    class _View:
        def offer(self, topic, schema, schema_data, log_time, data):
            seen.append(log_time)

        def close(self):
            pass

    with ViewTee(LogWriter(tmp_path / "v.mcap"), _View()) as tee:  # type: ignore[arg-type]
        tee.write_all(batch)
    assert seen == list(range(5))


@pytest.mark.parametrize("n", [0, 1])
def test_short_batches(tmp_path, n):
    with LogWriter(tmp_path / "x.mcap") as w:
        w.write_all([_message("/cmd_vel", 1, [])] * n)
    assert len(list(LogReader(tmp_path / "x.mcap"))) == n
