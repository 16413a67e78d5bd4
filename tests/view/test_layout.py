"""data/foxglove-layout.json: what soundservo.view.layout builds, and every message path in it names a
topic soundservo writes and a field its schema (the shipped .msg files) has."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from soundservo.log.schemas import typestore
from soundservo.view.server import STOP_TOPIC
from soundservo.view.server import TOPIC_TYPES as TOPICS

LAYOUT = Path(__file__).resolve().parents[2] / "data" / "foxglove-layout.json"


def _walk(node, out):
    """Every message path (plot values, x values) and 3D/publish topic in the layout."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("value", "xValuePath") and isinstance(value, str) and value.startswith("/"):
                out.append(value)
            elif key == "topics" and isinstance(value, dict):
                out.extend(value)
            elif key == "topicName":
                out.append(value)
            else:
                _walk(value, out)
    elif isinstance(node, list):
        for v in node:
            _walk(v, out)
    return out


def _resolve(typename: str, fields: list[str]) -> str:
    """Follow `fields` through the message definitions; returns the final field's type name."""
    store = typestore()
    current = typename
    for name in fields:
        msgdef = store.get_msgdef(current)
        by_name = {f[0]: f[1] for f in msgdef.fields}
        assert name in by_name, f"{current} has no field {name!r}"
        kind, spec = by_name[name]
        current = _element_type(kind, spec)
    return current


def _element_type(kind, spec) -> str:
    # rosbags field descriptors: (BASE, (type, ...)), (NAME, name), (ARRAY|SEQUENCE, (element, ...))
    name = getattr(kind, "name", str(kind))
    if name in ("ARRAY", "SEQUENCE"):
        return _element_type(*spec[0])
    if name == "BASE":
        return spec[0]
    return spec


def test_layout_is_what_the_builder_makes():
    pytest.importorskip("foxglove.layouts")
    from soundservo.view.layout import build_layout

    assert json.loads(LAYOUT.read_text()) == json.loads(build_layout())


def test_every_path_is_a_logged_field():
    layout = json.loads(LAYOUT.read_text())
    paths = _walk(layout, [])
    assert len(paths) > 20
    topics_seen = set()
    for path in paths:
        if path == STOP_TOPIC:
            continue
        topic = next((t for t in sorted(TOPICS, key=len, reverse=True) if path == t or path.startswith(t + ".")), None)
        assert topic is not None, path
        topics_seen.add(topic)
        rest = path[len(topic) + 1 :].split(".@", 1)[0]  # the field path, before any FoxQL function
        fields = [re.sub(r"\[\d+\]$", "", f) for f in rest.split(".")] if rest else []
        leaf = _resolve(TOPICS[topic], fields)
        if fields:
            assert leaf in ("float64", "float32"), (path, leaf)  # a plotted number
    # the panels: peaks, tracked/desired/true TDOAs, bearing, /cmd_vel, /tf in 3D, the path
    assert {"/tdoa/peaks", "/track", "/sim/truth/tdoa", "/cmd_vel", "/tf", "/odom"} <= topics_seen
    assert any(".@asin.@degrees" in p for p in paths)
