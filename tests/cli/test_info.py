"""`soundservo info` on good, truncated and bad logs: exact exit codes and one clear line."""

from __future__ import annotations

import json

import pytest
from mcap.writer import Writer

from soundservo.log.writer import LogWriter


@pytest.fixture
def log_path(tmp_path, messages):
    path = tmp_path / "run.mcap"
    with LogWriter(path) as w:
        w.write_metadata({"stage": "tdoa", "version": "0", "parameters": {"pooling": "max"}})
        for m in messages:
            w.write(m)
    return path


def test_info_summarises(run_cli, log_path):
    res = run_cli("info", "--json", log_path)
    assert res.exit_code == 0
    summary = json.loads(res.stdout)
    counts = {t["topic"]: t["count"] for t in summary["topics"]}
    assert counts["/tdoa/peaks"] == 2 and counts["/track"] == 2 and len(counts) == 10
    peaks = next(t for t in summary["topics"] if t["topic"] == "/tdoa/peaks")
    assert peaks["rate_hz"] == pytest.approx(1 / 0.053333333, rel=1e-6)
    assert summary["stages"][0]["parameters"] == {"pooling": "max"}
    assert not summary["truncated"]


def test_info_on_truncated_log_warns_and_reports(run_cli, log_path, tmp_path):
    data = log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 40])
    res = run_cli("info", cut)
    assert res.exit_code == 0
    assert "Warning" in res.stderr and "cut off" in res.stderr


def _foreign_profile(path):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1")
        w.finish()


def _foreign_schema(path):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("Foo", "jsonschema", b"{}")
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()


def _changed_schema(path):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("geometry_msgs/msg/Twist", "ros2msg", b"float64 speed\n")
        cid = w.register_channel("/cmd_vel", "cdr", sid)
        w.add_message(cid, log_time=0, data=b"\0\1\0\0" + bytes(8), publish_time=0)
        w.finish()


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (None, "no such file"),
        (lambda p: p.write_bytes(b""), "empty"),
        (lambda p: p.write_text("topic,count\n/audio,3\n"), "not an MCAP file"),
        (lambda p: p.write_bytes(b"\x89MCAP0\r\n\x01\x10\x00"), "truncated in its header"),
        (_foreign_profile, "profile 'ros1'"),
        (_foreign_schema, "not 'ros2msg'"),
        (_changed_schema, "differs from soundservo's definition"),
    ],
    ids=["missing", "empty", "text", "header", "profile", "schema", "changed-schema"],
)
def test_info_bad_input(run_cli, tmp_path, make, expected):
    path = tmp_path / "bad.mcap"
    if make is not None:
        make(path)
    res = run_cli("info", path)
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and str(path) in lines[0]
    assert expected in lines[0]
    assert "Traceback" not in res.output


def test_directory_is_refused(run_cli, tmp_path):
    res = run_cli("info", tmp_path)
    assert res.exit_code == 2 and "is a directory" in res.stderr
