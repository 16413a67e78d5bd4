"""The simulated world for an external controller: the room's sound, live, for a robot behind ARCOS.

`serve_world` plays the part of the sound card and of the robot at once. The robot is an ARCOS
emulator on 127.0.0.1:PORT (the vendor simulator's protocol), which any `soundservo servo --robot
socket://127.0.0.1:PORT` drives through the real driver; every 53 ms the room's audio is rendered
for the emulated robot's current pose and written as `/audio`, paced like a sound card, with the
ground truth. So the whole live path except the sound card is exercised:

    soundservo sim paper-a.toml --serve-robot 8101 -o - | soundservo tdoa - -o - |
        soundservo servo - --robot socket://127.0.0.1:8101 -o run.mcap
"""

from __future__ import annotations

import math
import time

import numpy as np

from soundservo.log.writer import LogWriter, stage_metadata
from soundservo.robot.emulator import ArcosEmulator
from soundservo.sim.scenario import Scenario
from soundservo.sim.truth import truth_messages
from soundservo.stages.capture import CaptureConfig, CaptureStage

__all__ = ["serve_world"]

_NS = 1_000_000_000


def serve_world(
    scenario: Scenario,
    writer: LogWriter,
    *,
    port: int,
    duration: float,
    rate: int = 48000,
    block: int = 2560,
    on_ready: object = None,
) -> int:
    """Serve the robot on `port` and stream the room's audio for `duration` s; returns the blocks written.

    The emulator's frame is the room's: it starts at the scenario's start pose.
    """
    desired = tuple(scenario.task.desired_tdoa or ())
    labels = np.argsort(scenario.true_tdoa(scenario.start_pose(), 0.0), kind="stable")
    writer.write_metadata(
        stage_metadata(
            "sim", {"scenario": str(scenario.path), "seed": scenario.seed, "serve_robot": port, "rate": rate}
        )
    )
    with ArcosEmulator(port=port, pose=scenario.start_pose()) as emu:
        if callable(on_ready):
            on_ready(emu)
        renderer = scenario.renderer(rate=rate)
        capture = CaptureStage(rate, 2, CaptureConfig())
        t0 = time.monotonic()
        steps = math.ceil(duration * rate / block)
        for k in range(steps):
            t_mid = ((2 * k + 1) * block * _NS) // (2 * rate)
            pose = emu.pose
            for msg in truth_messages(scenario, t_mid, pose, labels, desired):
                writer.write(msg)
            y = renderer.render(k * block, block, pose, scenario.source_positions(t_mid / _NS))
            # a sound card delivers a block once its last sample has been captured
            time.sleep(max(0.0, t0 + (k + 1) * block / rate - time.monotonic()))
            for msg in capture.push(y):
                writer.write(msg)
    return steps
