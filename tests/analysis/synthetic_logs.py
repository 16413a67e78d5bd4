"""A plausible closed-loop run, computed without the simulator: for figures, executors and the bench.

One source 1.5 m away, static for a third of the run and then walking sideways; the robot turns
towards it with a proportional law on the bearing (far-field, exact near-field TDOA as the truth);
GCC-PHAT peaks are the truth plus noise, a reflection and a fixed noise source at +A (the paper's
"aligned dots at 90 deg"), 19 windows per second.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from soundservo.log.records import CmdVel, Message, Odometry, Pose2D, PoseArray2D, TdoaPeaks, TdoaTrack
from soundservo.log.writer import LogWriter

D, C, D_X = 0.31, 343.0, 0.1
A = D / C
RATE_HZ = 19.0


def _exact_tdoa(pose: np.ndarray, src: np.ndarray) -> float:
    x, y, th = pose
    mx, my = x + D_X * math.cos(th), y + D_X * math.sin(th)
    left = (mx - D / 2 * math.sin(th), my + D / 2 * math.cos(th))
    right = (mx + D / 2 * math.sin(th), my - D / 2 * math.cos(th))
    return (math.dist(src, right) - math.dist(src, left)) / C


def closed_loop_run(seed: int, *, seconds: float = 30.0, truth: bool = True) -> list[Message]:
    """Messages of one run in log-time order; without truth, the /sim/truth/* topics are left out."""
    rng = np.random.default_rng(seed)
    pose = np.array([0.0, 0.0, rng.uniform(-1.2, 1.2)])
    odom = np.zeros(3)  # odometry starts at its own origin; its position drifts with its heading
    start_src = np.array([1.5, 0.0])
    out: list[Message] = []
    dt = 1 / RATE_HZ
    omega = 0.0
    for n in range(1, int(seconds * RATE_HZ) + 1):
        t = round(n * dt * 1e9)
        walk = max(0.0, n * dt - seconds / 3)
        src = start_src + np.array([0.0, 0.05 * walk])
        tau = _exact_tdoa(pose, src)
        peaks = [tau + rng.normal(0, 2e-5), 0.97 * A, rng.uniform(-A, A), -0.6 * tau]
        if rng.random() < 0.15:  # a reverberant window: the reflection wins
            peaks[0], peaks[2] = peaks[2], peaks[0]
        scores = sorted(rng.uniform(0.1, 0.9, len(peaks)), reverse=True)
        out.append(Message("/tdoa/peaks", t, TdoaPeaks(t, peaks, scores, A, 1e-3)))
        measured = abs(peaks[0] - tau) < 1e-4
        tracked = tau + rng.normal(0, 1e-5) if measured else tau + 4e-5
        out.append(Message("/track", t, TdoaTrack(t, [tracked], [measured], [0.0])))
        if truth:
            out.append(Message("/sim/truth/tdoa", t, TdoaTrack(t, [tau], [True], [0.0])))
            out.append(Message("/sim/truth/robot", t, Pose2D(t, *pose)))
            out.append(Message("/sim/truth/sources", t, PoseArray2D(t, ((src[0], src[1], 0.0),))))
        limit = math.radians(45)
        omega = float(np.clip(2.0 * math.asin(np.clip(tracked / A, -1, 1)), -limit, limit))
        u = 0.05
        out.append(Message("/cmd_vel", t + 1, CmdVel(u, omega)))
        out.append(Message("/odom", t + 2, Odometry(t + 2, *odom, u, omega)))
        # the unicycle moves for one window; odometry overestimates turns by 2 %
        pose = pose + dt * np.array([u * math.cos(pose[2]), u * math.sin(pose[2]), omega])
        odom = odom + dt * np.array([u * math.cos(odom[2]), u * math.sin(odom[2]), 1.02 * omega])
    return out


def write_run(path: Path, seed: int, *, seconds: float = 30.0, truth: bool = True, chunk_size: int = 1 << 20) -> Path:
    """Write `closed_loop_run` to `path` with a `sim` metadata record carrying the seed."""
    with LogWriter(path, chunk_size=chunk_size) as w:
        w.write_metadata({"stage": "sim", "version": "test",
                          "parameters": {"seed": seed, "d_x": D_X, "truth": truth}})  # fmt: skip
        for m in closed_loop_run(seed, seconds=seconds, truth=truth):
            w.write(m)
    return path
