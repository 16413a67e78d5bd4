"""The init-cluster stage: `/tdoa/peaks` (with `/audio` and `/odom` when it listens or turns) in, one
`/tdoa/init` out."""

from __future__ import annotations

from typing import Any

from soundservo.config import config_dict
from soundservo.log.records import Audio, Message, Odometry, TdoaInit, TdoaPeaks
from soundservo.log.topics import AUDIO, INIT, ODOM, PEAKS
from soundservo.stages.init_cluster.choice import choose
from soundservo.stages.init_cluster.clusters import Cluster
from soundservo.stages.init_cluster.config import InitClusterConfig
from soundservo.stages.init_cluster.gather import Evidence
from soundservo.stages.init_cluster.listen import FirstStep

__all__ = ["InitClusterStage"]


class InitClusterStage:
    """Stage: consume `/tdoa/peaks` (and `/audio` for a voiced anchor and the onset cue, `/odom` for
    the turn of a turning first step), emit one `/tdoa/init` after its windows (or at the end of
    input). Offline, a log without /odom is taken as heard with the robot still."""

    name = "init_cluster"
    writes = frozenset({INIT})

    def __init__(self, config: InitClusterConfig) -> None:
        self.config = config
        self.topics = frozenset({PEAKS, AUDIO}) if config.listens else frozenset({PEAKS})
        if config.turning:
            self.topics = self.topics | {ODOM}
        self.first = FirstStep(config)
        self.heading, self.listener = self.first.heading, self.first.listener  # for the command's report
        self._last_time = 0
        self.result: TdoaInit | None = None
        self.evidence: Evidence | None = None  # what was chosen from, for the command's table

    @property
    def clusters(self) -> list[Cluster]:
        """The clusters the first step chose from (best-scored first); [] before it ends."""
        return [] if self.evidence is None else self.evidence.clusters

    def process(self, msg: Message) -> list[Message]:
        if self.result is not None:
            return []
        if isinstance(msg.record, Odometry):
            self.first.odometry(msg.record)
        elif isinstance(msg.record, Audio):
            self.first.audio(msg.record)
        elif isinstance(msg.record, TdoaPeaks):
            self._last_time = msg.log_time
            return self._emit() if self.first.window(msg.record) else []
        return []

    def finish(self) -> list[Message]:
        return self._emit() if self.result is None else []

    def _emit(self) -> list[Message]:
        # the evidence is kept for the table the command prints, also when the choice refuses
        self.evidence = self.first.gather()
        self.topics = frozenset({PEAKS})  # done listening: the rest of a long log's /audio is not decoded
        self.result = choose(self.evidence, self.config)
        return [Message(INIT, self._last_time, self.result)]

    def parameters(self) -> dict[str, Any]:
        return config_dict(self.config)
