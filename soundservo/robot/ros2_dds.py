"""DDS as ROS 2 uses it, over Cyclone DDS: names, QoS, the domain, and one participant's endpoints.

A ROS 2 node is a DDS participant; its topic `/ns/name` is the DDS topic `rt/ns/name`, its types are
`pkg::msg::dds_::Type_` (`soundservo.robot.ros2_types`), its default QoS is reliable, volatile, keep
last 10, and its samples are plain CDR (XCDR1). A participant that follows these conventions talks to
ROS 2 nodes directly, with no ROS 2 install. The domain is `ROS_DOMAIN_ID` (0 when unset) and Cyclone
reads its configuration (interfaces, peers) from `CYCLONEDDS_URI`, as ROS 2 users set them.

`cyclonedds` is an optional dependency (the `ros2` extra): `load()` imports it and turns its absence
into a BadInput that names the pip command.
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Any

from soundservo.errors import BadInput

if TYPE_CHECKING:
    from collections.abc import Mapping

__all__ = ["PIP_HINT", "TWIST_KINDS", "Endpoints", "domain_id", "load", "qualified_topic"]

PIP_HINT = "pip install 'soundservo[ros2]'"
TWIST_KINDS = ("plain", "stamped")  # commands as geometry_msgs/msg/Twist, or TwistStamped (frame base_link)
_MAX_DOMAIN = 232  # the largest domain id ROS 2 accepts (its UDP port mapping runs out above it)
_HISTORY = 10  # ROS 2's default QoS depth (rmw_qos_profile_default)
_BLOCKING_MS = 100  # a reliable write waits at most this long for room in a full history
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def load() -> Any:
    """Import Cyclone DDS's Python binding; BadInput with the pip command when it is not installed."""
    try:
        import cyclonedds.core
        import cyclonedds.domain
        import cyclonedds.pub
        import cyclonedds.sub
        import cyclonedds.topic
        import cyclonedds.util
    except ImportError as err:
        raise BadInput(f"ROS 2 over DDS needs Cyclone DDS (the 'ros2' extra): {PIP_HINT} ({err})") from err
    return cyclonedds


def domain_id(env: Mapping[str, str] = os.environ) -> int:
    """The DDS domain: `ROS_DOMAIN_ID` (0 when unset or empty); BadInput when it is not 0..232."""
    raw = env.get("ROS_DOMAIN_ID", "").strip()
    if not raw:
        return 0
    if not raw.isdigit() or int(raw) > _MAX_DOMAIN:
        raise BadInput(f"ROS_DOMAIN_ID={raw!r}: expected an integer from 0 to {_MAX_DOMAIN}")
    return int(raw)


def qualified_topic(name: str, namespace: str = "") -> str:
    """The DDS topic of the ROS 2 topic `name` in `namespace`: "rt/<ns>/<name>".

    `namespace` is a ROS name ("robot1", "/robot1", "/lab/robot1"); BadInput when it is not one.
    """
    tokens = [t for t in namespace.strip("/").split("/")] if namespace.strip("/") else []
    if any(not _TOKEN.fullmatch(t) for t in tokens) or "//" in namespace:
        raise BadInput(
            f"ROS namespace {namespace!r}: expected names of letters, digits and _ separated by / "
            "(not starting with a digit)"
        )
    return "rt/" + "/".join([*tokens, name])


class Endpoints:
    """One DDS participant in the ROS 2 domain, with writers and readers on ROS 2 topics.

    Readers are polled with `wait(reader, timeout)`, which returns the samples that arrived (at most
    the history depth). `close()` drops the participant and everything in it; a writer's last samples
    should be acknowledged first (`flush`).
    """

    def __init__(self, domain: int) -> None:
        dds = load()
        self._dds = dds
        core = dds.core
        common = (
            core.Policy.Durability.Volatile,
            core.Policy.History.KeepLast(_HISTORY),
            core.Policy.DataRepresentation(use_cdrv0_representation=True),
        )
        self.qos = core.Qos(core.Policy.Reliability.Reliable(dds.util.duration(milliseconds=_BLOCKING_MS)), *common)
        # A best-effort reader matches reliable and best-effort writers alike (some robot drivers publish
        # odometry with ROS 2's sensor-data QoS); for a latest-wins stream a lost sample costs nothing.
        self.best_effort = core.Qos(core.Policy.Reliability.BestEffort, *common)
        self.domain = domain
        try:
            self._participant: Any = dds.domain.DomainParticipant(domain)
        except dds.core.DDSException as err:  # Cyclone has said why on standard error
            uri = os.environ.get("CYCLONEDDS_URI")
            raise BadInput(f"cannot join DDS domain {domain}: check CYCLONEDDS_URI ({uri or 'unset'}): {err}") from err
        self._topics: dict[str, Any] = {}
        self._waits: dict[int, tuple[Any, Any]] = {}

    def _topic(self, name: str, kind: type) -> Any:
        if name not in self._topics:
            self._topics[name] = self._dds.topic.Topic(self._participant, name, kind, qos=self.qos)
        return self._topics[name]

    def writer(self, name: str, kind: type) -> Any:
        """A DataWriter of `kind` samples on the DDS topic `name` (see `qualified_topic`)."""
        return self._dds.pub.DataWriter(self._participant, self._topic(name, kind), qos=self.qos)

    def reader(self, name: str, kind: type, *, reliable: bool = True) -> Any:
        """A DataReader of `kind` samples on the DDS topic `name`; best effort when not `reliable`."""
        core = self._dds.core
        qos = self.qos if reliable else self.best_effort
        reader = self._dds.sub.DataReader(self._participant, self._topic(name, kind), qos=qos)
        waitset = core.WaitSet(self._participant)
        condition = core.ReadCondition(reader, core.SampleState.Any | core.ViewState.Any | core.InstanceState.Any)
        waitset.attach(condition)
        self._waits[id(reader)] = (waitset, condition)
        return reader

    def wait(self, reader: Any, timeout: float) -> list[Any]:
        """Samples that arrived on `reader`, waiting up to `timeout` s for the first; [] on timeout."""
        waitset, _ = self._waits[id(reader)]
        waitset.wait(self._dds.util.duration(seconds=timeout))
        kind = reader.topic.data_type
        return [s for s in reader.take(_HISTORY) if isinstance(s, kind)]  # not the invalid (dispose) samples

    @staticmethod
    def matched(entity: Any) -> int:
        """How many readers (of a writer) or writers (of a reader) are matched now."""
        status = (
            entity.get_publication_matched_status()
            if hasattr(entity, "get_publication_matched_status")
            else entity.get_subscription_matched_status()
        )
        return int(status.current_count)

    def flush(self, writer: Any, timeout: float) -> bool:
        """Wait up to `timeout` s until every matched reader has acknowledged `writer`'s samples."""
        return bool(writer.wait_for_acks(self._dds.util.duration(seconds=timeout)))

    def close(self) -> None:
        """Delete the participant and its readers, writers and topics; idempotent."""
        self._waits.clear()
        self._topics.clear()
        self._participant = None
