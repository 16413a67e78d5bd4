"""A log cut anywhere (a crash) is read up to its last whole record, never with an exception."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.errors import LogError
from soundservo.log.reader import LogReader
from soundservo.log.records import Audio, CmdVel, Message
from soundservo.log.writer import LogWriter


def _log(streaming: bool) -> tuple[bytes, int]:
    buf = io.BytesIO()
    target = buf if streaming else None
    if streaming:
        w = LogWriter(target)  # type: ignore[arg-type]
    else:
        import tempfile

        path = tempfile.mktemp(suffix=".mcap")
        w = LogWriter(path, chunk_size=4096)  # small chunks: many whole records to recover
    n = 120
    with w:
        for i in range(n):
            w.write(Message("/audio", i * 5_333_333, Audio(i * 5_333_333, 48000, np.full((256, 2), i, np.int16))))
            w.write(Message("/cmd_vel", i * 5_333_333, CmdVel(i / 10, 0.0)))
    data = buf.getvalue() if streaming else open(path, "rb").read()
    return data, 2 * n


STREAM, N = _log(True)
FILE, _ = _log(False)


@pytest.mark.parametrize("data", [STREAM, FILE], ids=["stream", "file"])
@given(frac=st.floats(0.0, 1.0))
@settings(max_examples=60, deadline=None)
def test_cut_anywhere(data, frac):
    cut = int(frac * len(data))
    reader = LogReader(io.BytesIO(data[:cut]))
    try:
        got = list(reader)
    except LogError as err:  # only a cut inside the magic or header record may refuse the file
        assert cut < 64, f"cut at {cut} refused: {err}"
        return
    # messages come back in order and whole: message i of /audio holds the value i
    audio = [m.record for m in got if m.topic == "/audio"]
    assert all(np.all(a.samples == k) for k, a in enumerate(audio))
    assert len(got) <= N
    if cut < len(data):
        assert reader.truncated


def test_stream_cut_loses_at_most_the_last_message():
    cut = len(STREAM) - 200  # inside the summary or the last records
    got = list(LogReader(io.BytesIO(STREAM[:cut])))
    assert len(got) >= N - 2


def test_garbage_after_magic_is_a_truncated_log_not_a_crash():
    data = STREAM[:8] + bytes(range(256)) * 4
    with pytest.raises(LogError):
        list(LogReader(io.BytesIO(data)))
