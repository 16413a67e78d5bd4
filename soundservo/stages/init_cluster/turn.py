"""The first step's turn in place: TDOAs heard at one heading, taken to another.

A still robot cannot tell a source's direct path from an image that scores as well; when it turns in
place each image's TDOA moves by its own amount and an image's vertical family (floor and ceiling
reflections piled in one peak) splits, while the direct path stays one source. So after its still
windows the first step turns (+turn, -turn and back) and takes every window to the heading it started
at (the reference). Far field (range and height unknown): tau = A sin(beta), and a turn by delta (rad,
CCW) makes the bearing beta - delta, so a TDOA heard turned was, at the reference,

    tau_ref = A sin(asin(tau / A) + delta)   (the source in front of the pair) or
              A sin(asin(tau / A) - delta)   (behind it);

two microphones cannot say which, so every peak is kept under both hypotheses (`TurnedPeaks`). The
true one stays put over the turn; the mirror one moves by 2 A cos(beta) delta and does not cluster. A
source above the microphones shrinks |tau| by cos(elevation), which the model does not know
(tests/stages/test_turn.py bounds the error against the exact geometry; docs/benchmarks.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soundservo.log.records import TdoaPeaks

__all__ = ["TurnedPeaks", "from_reference", "heading_change", "to_reference", "turn_profile", "turned"]


def _angle(tau: np.ndarray, a: float) -> np.ndarray:
    return np.arcsin(np.clip(np.asarray(tau, dtype=np.float64) / a, -1.0, 1.0))


def to_reference(tau: np.ndarray, delta: float, a: float) -> np.ndarray:
    """TDOAs (s) heard with the robot turned by `delta` (rad, CCW, from the reference heading), at the
    reference heading: shape (2, n), the source in front of the pair, then behind it. `a` = d / c (s)."""
    u = _angle(tau, a)
    return a * np.sin(np.stack([u + delta, u - delta]))


def from_reference(tau: np.ndarray, delta: float, a: float) -> np.ndarray:
    """The inverse of `to_reference`: TDOAs (s) at the reference heading, heard with the robot turned by
    `delta` (rad): shape (2, n), in front, then behind (the same hypothesis order)."""
    u = _angle(tau, a)
    return a * np.sin(np.stack([u - delta, u + delta]))


@dataclass(frozen=True)
class TurnedPeaks:
    """One window's peaks taken to the reference heading under both hypotheses (module docstring).

    Attributes as `TdoaPeaks` (stamp ns, tdoa s, score, a s, energy), `tdoa` and `score` interleaved
    (peak 0 in front, peak 0 behind, peak 1 in front, ...); `hypotheses` = 2 copies of each peak, which
    keep the peak's rank (init_cluster ranks a window's peaks by position // hypotheses). `delta`: the
    window's turn from the reference (rad).
    """

    stamp: int
    tdoa: np.ndarray
    score: np.ndarray
    a: float
    energy: float
    delta: float
    hypotheses: int = 2


def turned(peaks: TdoaPeaks, delta: float) -> TdoaPeaks | TurnedPeaks:
    """`peaks` at the reference heading, heard with the robot turned by `delta` (rad); unchanged when
    delta is 0 (both hypotheses agree: the still first step is the same with or without a turn)."""
    if delta == 0.0:
        return peaks
    tau = to_reference(peaks.tdoa, delta, peaks.a).T.ravel()  # (front, behind) of peak 0, then peak 1...
    tau[np.repeat(~np.isfinite(peaks.tdoa), 2)] = np.nan  # a missing peak stays missing
    return TurnedPeaks(peaks.stamp, tau, np.repeat(peaks.score, 2), peaks.a, peaks.energy, float(delta))


def turn_profile(s: float, amplitude: float, duration: float) -> tuple[float, float]:
    """The turn in place at `s` (0..1) of it: (heading from the reference, rad; its rate, rad/s), for a
    turn of `amplitude` (rad) lasting `duration` (s): 0 -> +amplitude -> -amplitude -> 0 at a constant
    rate 4 amplitude / duration; (0, 0) outside [0, 1)."""
    if not 0.0 <= s < 1.0 or duration <= 0:
        return 0.0, 0.0
    rate = 4.0 * amplitude / duration
    if s < 0.25:
        return 4.0 * s * amplitude, rate
    if s < 0.75:
        return (2.0 - 4.0 * s) * amplitude, -rate
    return (4.0 * s - 4.0) * amplitude, rate


def heading_change(theta: float, reference: float) -> float:
    """theta - reference (rad), wrapped to (-pi, pi]."""
    d = math.remainder(theta - reference, 2 * math.pi)
    return math.pi if d == -math.pi else d
