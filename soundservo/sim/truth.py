"""Ground truth of a simulated run (`/sim/truth/*`), from the scenario's exact 3D geometry."""

from __future__ import annotations

import numpy as np

from soundservo.log import topics
from soundservo.log.records import Message, Pose2D, PoseArray2D, TdoaTrack
from soundservo.sim.scenario import Scenario

__all__ = ["truth_messages"]

_NS = 1_000_000_000


def truth_messages(
    scenario: Scenario, t: int, pose: tuple[float, float, float], labels: np.ndarray, desired: tuple[float, ...]
) -> list[Message]:
    """`/sim/truth/*` at time t (ns): robot pose, source positions, true TDOAs in label order."""
    sources = scenario.source_positions(t / _NS)
    tau = scenario.true_tdoa(pose, t / _NS)[labels]
    goal = np.array(desired) if len(desired) == tau.size else np.full(tau.size, np.nan)
    return [
        Message(topics.TRUTH_ROBOT, t, Pose2D(t, *pose, frame_id="odom")),
        Message(topics.TRUTH_SOURCES, t, PoseArray2D(t, tuple((float(x), float(y), 0.0) for x, y in sources), "odom")),
        Message(topics.TRUTH_TDOA, t, TdoaTrack(t, tau, np.ones(tau.size, bool), goal)),
    ]
