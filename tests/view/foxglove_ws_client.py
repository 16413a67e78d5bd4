"""A Foxglove WebSocket protocol client that is not soundservo's code: the `websockets` package speaking
the protocol (JSON text frames serverInfo/advertise/subscribe, binary message-data frames), and
mcap-ros2-support decoding each message with the schema text the server advertised.

Message data frame (server -> client): opcode 0x01, uint32 LE subscription id, uint64 LE log time ns,
then the message bytes (here CDR).
"""

from __future__ import annotations

import json
import struct
import subprocess
import time
from dataclasses import dataclass, field
from typing import Any

from mcap_ros2._dynamic import generate_dynamic
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's current name, and the original one
MESSAGE_DATA = 0x01


@dataclass
class Received:
    topic: str
    log_time: int
    data: bytes


@dataclass
class Session:
    """What a client saw: the server info, the advertised channels by topic, the messages in order."""

    subprotocol: str | None = None
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)
    messages: list[Received] = field(default_factory=list)

    def on(self, topic: str) -> list[Received]:
        return [m for m in self.messages if m.topic == topic]

    def decode(self, m: Received) -> Any:
        """Decode with the schema the server advertised for the topic (nothing of soundservo's)."""
        ch = self.channels[m.topic]
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg", ch
        return generate_dynamic(ch["schemaName"], ch["schema"])[ch["schemaName"]](m.data)


def connect_retrying(url: str, attempts: int = 100) -> Any:
    """Connect (the server may be starting); returns the open websockets connection (close() it)."""
    for _ in range(attempts):
        try:
            return connect(
                url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=10, ping_interval=None
            ).__enter__()
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"no server at {url}")


# a server that goes silent fails the test (TimeoutError) instead of hanging it; generous for a loaded CI
RECV_TIMEOUT = 120.0


class Viewer:
    """One client connection: subscribe to topics once advertised, then collect messages."""

    def __init__(self, url: str) -> None:
        self.ws = connect_retrying(url)
        self.session = Session(subprotocol=self.ws.subprotocol)
        self._subscriptions: dict[int, str] = {}

    def subscribe(self, topics: set[str]) -> None:
        """Read until every topic of `topics` is advertised, subscribing to each as it comes."""
        while True:
            done = set(self._subscriptions.values())
            new = [ch for t, ch in self.session.channels.items() if t in topics and t not in done]
            requests = []
            for ch in new:
                sub_id = len(self._subscriptions) + 1
                self._subscriptions[sub_id] = ch["topic"]
                requests.append({"id": sub_id, "channelId": ch["id"]})
            if requests:
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": requests}))
            if topics <= set(self._subscriptions.values()):
                return
            self._handle(self.ws.recv(timeout=RECV_TIMEOUT))

    def collect(self, max_messages: int | None = None) -> Session:
        """Read messages until the server closes the connection (or `max_messages` arrived)."""
        while max_messages is None or len(self.session.messages) < max_messages:
            try:
                self._handle(self.ws.recv(timeout=RECV_TIMEOUT))
            except ConnectionClosed:
                break
        return self.session

    def send_json(self, op: dict[str, Any]) -> None:
        self.ws.send(json.dumps(op))

    def close(self) -> None:
        self.ws.close()

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, bytes):
            assert frame[0] == MESSAGE_DATA, frame[:1]
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            self.session.messages.append(Received(self._subscriptions[sub], log_time, frame[13:]))
            return
        op = json.loads(frame)
        if op["op"] == "serverInfo":
            self.session.server_info = op
        elif op["op"] == "advertise":
            for ch in op["channels"]:
                self.session.channels[ch["topic"]] = ch


def view_url(proc: subprocess.Popen) -> str:
    """Read the command's standard error up to its 'Info: view: serving on ws://...' line."""
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith("Info: view: serving"):
            return next(word for word in line.split() if word.startswith("ws://"))
    raise AssertionError(f"no view URL; stderr: {''.join(lines)}")
