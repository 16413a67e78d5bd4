"""Simulated recordings for the distance feature: a still robot, a fixed microphone gain.

The renderer scales its output so that the target sources' power at the first block's geometry is
-30 dBFS (`acoustics.Renderer._start`). A fresh renderer at every pose would then hide the level cue
(every recording would come out at the same level). A real capture has a fixed gain: here the first
block (one sample) is rendered at a calibration pose, the run's start pose, and the recording follows
at the pose asked for, so levels compare across poses as they do along a run.
"""

from __future__ import annotations

import math

import numpy as np

from soundservo.errors import BadInput
from soundservo.sim.scenario import Scenario
from soundservo.stages.distance import DistanceConfig, distance_of_signal

__all__ = ["desired_distance", "goal_distance_feature", "still_recording"]

_BLOCK = 2560  # samples rendered per call (one default TDOA window at 48 kHz)
# s of the goal recording: the feature depends on what the voice says (its spectrum), and the run
# hears any part of the looped signal, so s* averages over a whole loop of the shipped speech (13.9 s)
# after the settle; a 4 s recording (2.5 s averaged) put s* 0.1-0.3 dB below the loop's mean.
GOAL_SECONDS = 16.0
GOAL_SETTLE = 1.5  # s dropped at the start, when the recursive averages still remember silence


def still_recording(
    scenario: Scenario,
    pose: tuple[float, float, float],
    seconds: float,
    *,
    rate: int = 48000,
    calibrate_at: tuple[float, float, float] | None = None,
) -> np.ndarray:
    """`seconds` of audio (n, 2) float, full scale 1, for the robot still at `pose` (m, m, rad).

    Args:
        calibrate_at: the pose whose geometry sets the output gain and the sensor noise (the
            scenario's start pose when None), as a fixed-gain capture along a run would have.
    """
    renderer = scenario.renderer(rate=rate)
    sources = scenario.source_positions(0.0)
    renderer.render(0, 1, calibrate_at or scenario.start_pose(), sources)
    n = round(seconds * rate)
    blocks = [renderer.render(1 + k, min(_BLOCK, n - k), pose, sources) for k in range(0, n, _BLOCK)]
    return np.concatenate(blocks)


def goal_distance_feature(
    scenario: Scenario, pose: tuple[float, float, float], config: DistanceConfig, *, rate: int = 48000,
    seconds: float = GOAL_SECONDS, settle: float = GOAL_SETTLE,
) -> float:  # fmt: skip
    """s*: the distance feature (dB) measured on a recording at the goal `pose`, as tau* in paper-b.

    The mean of the windows after `settle` (s), when the recursive averages have forgotten the start.
    """
    x = still_recording(scenario, pose, seconds, rate=rate)
    values = [r.value for r in distance_of_signal(x, rate, config) if r.stamp * 1e-9 >= settle]
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values))


def desired_distance(scenario: Scenario, config: DistanceConfig, rate: int = 48000) -> float:
    """s* (dB) for a scenario's run: the feature on a recording at its `[task] goal_pose`."""
    if scenario.task.goal_pose is None:
        raise BadInput(f"{scenario.path}: [distance] servo = true needs [task] goal_pose (where s* is measured)")
    return goal_distance_feature(scenario, scenario.task.goal_pose, config, rate=rate)
