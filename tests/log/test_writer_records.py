"""The writer's own Message and MessageIndex records (log/writer.py): mcap's bytes exactly."""

from __future__ import annotations

import io

import mcap.records
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from soundservo.log import writer as ours

MESSAGES = st.lists(
    st.tuples(
        st.integers(0, 2),  # which channel
        st.integers(0, 2**32 - 1),  # sequence
        st.integers(0, 2**64 - 1),  # log time
        st.integers(0, 2**64 - 1),  # publish time
        st.binary(max_size=300),
    ),
    max_size=40,
)


def _mcap_bytes(messages: list, chunk_size: int, chunked: bool) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=CompressionType.NONE, use_chunking=chunked)
    w.start(profile="ros2", library="test")
    schema = w.register_schema("s", "ros2msg", b"")
    channels = [w.register_channel(f"/t{i}", "cdr", schema) for i in range(3)]
    for c, seq, log_time, publish, data in messages:
        w.add_message(channels[c], log_time=log_time, data=data, publish_time=publish, sequence=seq)
    w.finish()
    return buf.getvalue()


def _with_mcaps_own(fn, *args):
    patched = mcap.records.Message.write, mcap.records.MessageIndex.write
    mcap.records.Message.write, mcap.records.MessageIndex.write = ours._MCAP_MESSAGE_WRITE, ours._MCAP_INDEX_WRITE
    try:
        return fn(*args)
    finally:
        mcap.records.Message.write, mcap.records.MessageIndex.write = patched


def test_the_fast_records_are_in_place() -> None:
    assert mcap.records.Message.write is ours._write_message
    assert mcap.records.MessageIndex.write is ours._write_message_index


@settings(max_examples=60, deadline=None)
@given(messages=MESSAGES, chunk_size=st.sampled_from([1, 200, 1 << 20]), chunked=st.booleans())
def test_same_bytes_as_mcaps_own_records(messages, chunk_size, chunked) -> None:
    fast = _mcap_bytes(messages, chunk_size, chunked)
    assert fast == _with_mcaps_own(_mcap_bytes, messages, chunk_size, chunked)
    got = [
        (m.sequence, m.log_time, m.publish_time, m.data) for _, _, m in make_reader(io.BytesIO(fast)).iter_messages()
    ]
    assert sorted(got) == sorted((s, t, p, d) for _, s, t, p, d in messages)
