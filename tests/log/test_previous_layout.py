"""Logs written before /tdoa/peaks carried `confidence` and `presence` are still read: their schema is
the type's earlier definition (schemas.PREVIOUS), their messages the earlier layout, and the fields
added since come back as NaN ("not computed"); any other schema of the type is still refused."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import Writer

from soundservo.log.codec import decode, decode_previous, encode
from soundservo.log.errors import LogError
from soundservo.log.reader import LogReader
from soundservo.log.records import TdoaPeaks
from soundservo.log.schemas import PREVIOUS, previous_version, schema_text

TYPE = "soundservo_msgs/msg/TdoaPeaks"
SEPARATOR = b"=" * 80


def _old_schema() -> bytes:
    """The schema a log written before the fields holds: the earlier main definition, our dependencies."""
    deps = schema_text(TYPE).partition(SEPARATOR)[2]
    return PREVIOUS[TYPE][0].encode() + SEPARATOR + deps


def _old_bytes(record: TdoaPeaks) -> bytes:
    """The earlier layout: the same CDR without the two trailing float64 (confidence, presence)."""
    return encode(record)[:-16]


RECORDS = [
    TdoaPeaks(1_000, [2e-4, -1e-4], [0.8, 0.3], 0.0009, 1e-3),
    TdoaPeaks(2_000, [], [], 0.0009, 1e-7),  # a gated window: empty sequences, no alignment padding
    TdoaPeaks(3_000, [1e-4], [0.5], 0.0009, 0.02),
]


def _write_old_log(path: Path, schema: bytes) -> None:
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile=Profile.ROS2, library="soundservo before confidence")
        sid = w.register_schema(TYPE, SchemaEncoding.ROS2, schema)
        cid = w.register_channel("/tdoa/peaks", MessageEncoding.CDR, sid)
        for r in RECORDS:
            w.add_message(cid, log_time=r.stamp, data=_old_bytes(r), publish_time=r.stamp)
        w.finish()


def test_an_old_log_is_read_with_nan_for_the_new_fields(tmp_path: Path) -> None:
    path = tmp_path / "old.mcap"
    _write_old_log(path, _old_schema())
    with LogReader(path) as reader:
        got = [e.message.record for e in reader.entries()]
    assert got == RECORDS  # stamp, peaks, scores, A and energy as written
    assert all(math.isnan(r.confidence) and math.isnan(r.presence) for r in got)


def test_the_old_schema_is_recognised_and_no_other() -> None:
    assert previous_version(TYPE, _old_schema()) == 0
    assert previous_version(TYPE, schema_text(TYPE)) is None  # the current one is not "previous"
    other = _old_schema().replace(b"float64 energy", b"float32 energy")
    assert previous_version(TYPE, other) is None


def test_a_schema_of_neither_definition_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "odd.mcap"
    _write_old_log(path, _old_schema().replace(b"float64 energy", b"float64 power"))
    with LogReader(path) as reader, pytest.raises(LogError, match="differs from soundservo's definition"):
        list(reader.entries())


def test_old_bytes_decode_only_in_the_old_layout() -> None:
    r = RECORDS[0]
    assert decode_previous(TYPE, 0, _old_bytes(r)) == r
    with pytest.raises(ValueError, match="layout without confidence"):
        decode_previous(TYPE, 0, encode(r))  # the current layout is not the old one
    with pytest.raises(ValueError):
        decode(TYPE, _old_bytes(r))  # nor the old one the current


def test_the_new_fields_round_trip_and_nan_equals_nan() -> None:
    r = TdoaPeaks(5, [1e-4], [0.7], 0.0009, 1e-3, 0.25, 0.875)
    back = decode(TYPE, encode(r))
    assert back == r and (back.confidence, back.presence) == (0.25, 0.875)
    assert TdoaPeaks(5, [], [], 0.0009) == TdoaPeaks(5, [], [], 0.0009)  # NaN fields compare equal
    assert TdoaPeaks(5, [], [], 0.0009, 0.0, 0.5) != TdoaPeaks(5, [], [], 0.0009, 0.0, np.nan)
