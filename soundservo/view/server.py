"""A Foxglove WebSocket server fed off the control path: a bounded queue and one publishing thread.

The command's thread only appends (topic, schema, log time, CDR bytes) to a bounded queue (a deque
append: no lock, no wake-up) and never waits: when the queue is full the message is dropped for the
view (the log still has it) and counted. The publishing thread wakes on its own every 20 ms, not on
each message, so that it is not woken in the middle of the control step that wrote the message, and
hands the batch to foxglove-sdk, whose server sends it to every subscribed client from its own (Rust)
threads; a slow or stalled client loses its oldest messages there or is disconnected, it never holds
up the publisher. Channels carry the log's encoding (`cdr`) and schema (`ros2msg`, from the shipped
`.msg` files), and each message its log time.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from soundservo.errors import BadInput
from soundservo.log import topics as t
from soundservo.log.codec import ROS_TYPE
from soundservo.log.records import (
    Audio,
    CmdVel,
    Odometry,
    Pose2D,
    PoseArray2D,
    TdoaInit,
    TdoaPeaks,
    TdoaTrack,
    Transform2D,
)
from soundservo.log.schemas import schema_text

__all__ = ["EXTRA_HINT", "STOP_TOPIC", "TOPIC_TYPES", "LiveView", "ViewAddress", "import_foxglove", "parse_address"]

log = logging.getLogger("soundservo")

DEFAULT_HOST = "127.0.0.1"
STOP_TOPIC = "/soundservo/stop"
EXTRA_HINT = "pip install 'soundservo[view]'"
# the ROS 2 type of each topic of the topic table (soundservo.log.topics), from the record it carries and the
# codec's record -> type map, so that a channel can be advertised before its first message
TOPIC_TYPES: dict[str, str] = {
    topic: ROS_TYPE[record]
    for topic, record in {
        t.AUDIO: Audio,
        t.PEAKS: TdoaPeaks,
        t.INIT: TdoaInit,
        t.TRACK: TdoaTrack,
        t.CMD_VEL: CmdVel,
        t.ODOM: Odometry,
        t.TF: Transform2D,
        t.TRUTH_ROBOT: Pose2D,
        t.TRUTH_SOURCES: PoseArray2D,
        t.TRUTH_TDOA: TdoaTrack,
    }.items()
}
LINGER_S = 1.0  # s the server stays up after the last message when a viewer is subscribed
PUBLISH_PERIOD_S = 0.02  # the publishing thread's wake-up period: what the view lags behind the log at most


@dataclass(frozen=True)
class ViewAddress:
    """Where the view listens: a host name or address, and a TCP port (0: any free port)."""

    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


def parse_address(text: str) -> ViewAddress:
    """'8765' -> 127.0.0.1:8765; 'HOST:PORT'; '[::1]:8765' for an IPv6 address.

    Raises:
        ValueError: not [HOST:]PORT with a port in 0..65535.
    """
    host, sep, port = text.strip().rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535 or (sep and not host):
        raise ValueError(f"expected [HOST:]PORT such as 8765 or 0.0.0.0:8765, got {text!r}")
    return ViewAddress(host, int(port))


def import_foxglove() -> Any:
    """The foxglove-sdk module, or BadInput naming the optional extra that brings it."""
    try:
        import foxglove
        import foxglove.websocket
    except ImportError as err:
        raise BadInput(f"--view needs the optional extra soundservo[view] (foxglove-sdk): {EXTRA_HINT}") from err
    return foxglove


class LiveView:
    """A Foxglove WebSocket server serving soundservo messages, fed by `offer` without blocking.

    Args:
        address: where to listen.
        name: the server name a client shows.
        topics: topics of the topic table to advertise now, before their first message (so a viewer
            can subscribe at once and `wait_for_viewer` has something to wait on); any other topic is
            advertised with its first message.
        queue_size: messages held for the publishing thread; more are dropped (counted in `dropped`).
        allow_stop: accept a client-published message on STOP_TOPIC as a stop request (off by default).
        on_stop: what a stop request does; default: SIGINT to this process, i.e. exactly Ctrl-C.

    Raises:
        BadInput: foxglove-sdk is missing, or the address cannot be served.
    """

    def __init__(
        self,
        address: ViewAddress,
        *,
        name: str = "soundservo",
        topics: Iterable[str] = (),
        queue_size: int = 4096,
        allow_stop: bool = False,
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        fg = import_foxglove()
        _REFUSED.said = False  # one warning per view
        self._fg = fg
        self._context = fg.Context()
        self._channels: dict[tuple[str, str], Any] = {}
        self._pending: deque[tuple[str, str, bytes | None, int, bytes]] = deque()
        self._capacity = queue_size
        self._closing = threading.Event()
        self.dropped = 0
        self.published = 0
        self.subscribed = threading.Event()
        self._on_stop = on_stop or _interrupt_self
        capabilities = [fg.websocket.Capability.ClientPublish] if allow_stop else []
        try:
            self._server = fg.start_server(
                name=name,
                host=address.host,
                port=address.port,
                context=self._context,
                server_listener=_Listener(self, allow_stop),
                capabilities=capabilities,
                supported_encodings=["json", "cdr"] if allow_stop else None,
            )
        except RuntimeError as err:
            raise BadInput(f"--view {address}: cannot serve there ({err})") from err
        self.address = ViewAddress(address.host, int(self._server.port))
        for topic in topics:
            self.advertise(topic, TOPIC_TYPES[topic])
        self._thread = threading.Thread(target=self._publish_loop, name="view-publish", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The WebSocket URL to open in Foxglove (Open connection -> Foxglove WebSocket)."""
        return f"ws://{self.address}"

    def offer(
        self,
        topic: str,
        schema_name: str,
        schema_data: bytes | None,
        log_time: int,
        payload: bytes,
        *,
        block: bool = False,
    ) -> bool:
        """Queue one message (CDR bytes, log time in ns) for the view; False if it was dropped (queue full).

        Never waits unless `block` (a replay, which has no control loop to protect).
        """
        while len(self._pending) >= self._capacity:
            if not block or self._closing.is_set():
                self.dropped += 1
                return False
            time.sleep(PUBLISH_PERIOD_S)
        self._pending.append((topic, schema_name, schema_data, log_time, payload))
        return True

    def wait_for_viewer(self, poll_s: float = 0.25) -> None:
        """Block until a client subscribes to a channel (Ctrl-C still interrupts)."""
        while not self.subscribed.wait(poll_s):
            pass

    def close(self, drain_s: float = 2.0) -> None:
        """Publish what is queued, let the server send it (LINGER_S, if a viewer subscribed), then stop the
        server; the drain and the stop each wait at most about `drain_s` s."""
        self._closing.set()
        self._thread.join(drain_s)
        if self.subscribed.is_set():  # stop() drops what the server has not sent yet: give it time to send
            time.sleep(LINGER_S)
        # foxglove-sdk's stop() waits for each client's close handshake, which a viewer that stopped
        # reading never completes: stop from a helper thread and wait for it a bounded time only
        stopper = threading.Thread(target=self._server.stop, name="view-stop", daemon=True)
        stopper.start()
        stopper.join(drain_s)
        if stopper.is_alive():
            log.warning("view: a viewer stopped reading; not waiting for it to disconnect")
        if self.dropped:
            log.warning("view: %d messages not served (the view fell behind; the log has them all)", self.dropped)

    def advertise(self, topic: str, schema_name: str, schema_data: bytes | None = None) -> None:
        """Advertise a channel now, before its first message (call before the first `offer`)."""
        self._channel(topic, schema_name, schema_data)

    def _channel(self, topic: str, schema_name: str, schema_data: bytes | None) -> Any:
        key = (topic, schema_name)
        channel = self._channels.get(key)
        if channel is None:
            fg = self._fg
            data = schema_data if schema_data is not None else schema_text(schema_name)
            schema = fg.Schema(name=schema_name, encoding="ros2msg", data=data)
            channel = fg.Channel(topic, schema=schema, message_encoding="cdr", context=self._context)
            self._channels[key] = channel
        return channel

    def _publish_loop(self) -> None:
        while True:
            closing = self._closing.wait(PUBLISH_PERIOD_S)
            while self._pending:
                topic, schema_name, schema_data, log_time, payload = self._pending.popleft()
                try:
                    self._channel(topic, schema_name, schema_data).log(payload, log_time=log_time)
                    self.published += 1
                except Exception as err:  # the view must never take the command down
                    log.warning("view: cannot serve %s (%s)", topic, err)
            if closing:
                return


class _RefusedViewers(logging.Filter):
    """foxglove-sdk logs an error per refused WebSocket handshake (each retry of a viewer adds one):
    the first becomes one warning that says the likely cause, the others are dropped."""

    said = False

    def filter(self, record: logging.LogRecord) -> bool:
        if "handshake failed" not in record.getMessage():
            return True
        if not self.said:
            self.said = True
            log.warning(
                "view: a viewer's WebSocket handshake was refused (further refusals not shown): this server "
                "speaks foxglove.sdk.v1 only, so a viewer offering only the older foxglove.websocket.v1 "
                "subprotocol cannot connect; use a recent Foxglove app"
            )
        return False


_REFUSED = _RefusedViewers()
logging.getLogger("foxglove.websocket.server").addFilter(_REFUSED)


def _interrupt_self() -> None:
    """Deliver SIGINT to this process: the main thread raises KeyboardInterrupt, as after Ctrl-C."""
    os.kill(os.getpid(), signal.SIGINT)


class _Listener:
    """foxglove-sdk server callbacks (called from its threads): subscriptions and the stop topic."""

    def __init__(self, view: LiveView, allow_stop: bool) -> None:
        self._view = view
        self._allow_stop = allow_stop
        self._client_topics: dict[tuple[int, int], str] = {}

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._view.subscribed.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        self._client_topics[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        self._client_topics.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        if self._allow_stop and self._client_topics.get((client.id, client_channel_id)) == STOP_TOPIC:
            log.warning("view: stop requested by viewer client %d", client.id)
            self._view._on_stop()
