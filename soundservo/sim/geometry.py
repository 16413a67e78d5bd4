"""Exact planar geometry of the robot, its microphone pair and the sources (docs/design.md, "Conventions").

A robot pose is (x, y, theta): the drive-axle position in the room (m) and the heading (rad, CCW from
the room's x axis). The microphone midpoint M is at (D_x, 0) in the robot frame, the left microphone at
(D_x, +d/2), the right one at (D_x, -d/2) (robot y = left). The TDOA is tau = t_right - t_left (s), so a
source on the left gives tau > 0. These are the simulator's ground truth; the control law only ever sees
the far-field model tau = A sin(beta), A = d / c, which `far_field_tdoa` gives for comparison.

Every function broadcasts: a pose may be (3,) or (..., 3), a source (2,) or (..., 2).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from soundservo.model import DEFAULT_MODEL

__all__ = [
    "SPEED_OF_SOUND",
    "bearing",
    "exact_tdoa",
    "far_field_tdoa",
    "mic_midpoint",
    "mic_positions",
    "robot_to_room",
]

SPEED_OF_SOUND = DEFAULT_MODEL.c
"""c (m/s), the paper's."""


def _pose(pose: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(pose, dtype=np.float64)
    return p[..., 0], p[..., 1], p[..., 2]


def robot_to_room(pose: ArrayLike, point_robot: ArrayLike) -> np.ndarray:
    """Room coordinates (m, shape (..., 2)) of a point given in the robot frame (m, x forward, y left)."""
    x, y, th = _pose(pose)
    q = np.asarray(point_robot, dtype=np.float64)
    c, s = np.cos(th), np.sin(th)
    return np.stack([x + c * q[..., 0] - s * q[..., 1], y + s * q[..., 0] + c * q[..., 1]], axis=-1)


def mic_midpoint(pose: ArrayLike, d_x: float) -> np.ndarray:
    """Room position (m, shape (..., 2)) of M, the midpoint of the pair, D_x ahead of the axle."""
    return robot_to_room(pose, np.array([d_x, 0.0]))


def mic_positions(pose: ArrayLike, d_x: float, d: float) -> np.ndarray:
    """Room positions (m) of the two microphones, shape (..., 2, 2): [left, right] x [x, y].

    Row 0 is the left microphone (audio channel 0), row 1 the right one (channel 1).
    """
    left = robot_to_room(pose, np.array([d_x, d / 2]))
    right = robot_to_room(pose, np.array([d_x, -d / 2]))
    return np.stack([left, right], axis=-2)


def exact_tdoa(
    pose: ArrayLike,
    source_xy: ArrayLike,
    d_x: float,
    d: float,
    c: float = SPEED_OF_SOUND,
    *,
    dz: ArrayLike = 0.0,
) -> np.ndarray:
    """Near-field TDOA tau = (|S - M_right| - |S - M_left|) / c (s) of sources at `source_xy` (m).

    `dz` is the height of the source above the microphone plane (m); the pair is horizontal, so a height
    difference shrinks |tau| a little (the simulator renders in 3D and logs this value as the truth).
    """
    mics = mic_positions(pose, d_x, d)
    s = np.asarray(source_xy, dtype=np.float64)
    dz2 = np.asarray(dz, dtype=np.float64) ** 2
    r_left = np.sqrt(np.sum((s - mics[..., 0, :]) ** 2, axis=-1) + dz2)
    r_right = np.sqrt(np.sum((s - mics[..., 1, :]) ** 2, axis=-1) + dz2)
    return (r_right - r_left) / c


def bearing(pose: ArrayLike, source_xy: ArrayLike, d_x: float) -> np.ndarray:
    """Bearing beta (rad, in (-pi, pi]) of the source seen from M, relative to the heading, CCW positive.

    beta = 0 straight ahead, +pi/2 on the left, +-pi behind.
    """
    _, _, th = _pose(pose)
    v = np.asarray(source_xy, dtype=np.float64) - mic_midpoint(pose, d_x)
    b = np.arctan2(v[..., 1], v[..., 0]) - th
    # wrap into (-pi, pi]: arctan2 of the rotated angle does it without a branch
    return np.arctan2(np.sin(b), np.cos(b))


def far_field_tdoa(beta: ArrayLike, d: float, c: float = SPEED_OF_SOUND) -> np.ndarray:
    """Far-field model tau = A sin(beta) (s), A = d / c, for bearings beta (rad)."""
    return (d / c) * np.sin(np.asarray(beta, dtype=np.float64))
