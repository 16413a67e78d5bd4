"""The first step's turn in place: TDOAs heard at one heading, taken to another (issue 11).

Beyond the paper. With two still sources, a still robot cannot tell a source's direct path from one of
its images that scores as well (paper-b's bursts at 3 m: their image in the wall behind the robot sits
near tau = 0, where its floor and ceiling reflections share its TDOA and add up in one peak). When the
robot turns in place, each image's TDOA moves by its own amount and its vertical family splits; the
direct path stays one source. So after its still windows the first step turns the robot slowly in place
(+turn, -turn and back, `InitClusterConfig.turn`) and pools the evidence of every window at the heading
the first step started at (the reference), the heading of each window taken from /odom.

Far-field model (the source's range and height unknown): a source at bearing beta is heard at
tau = A sin(beta) (up to the sign convention), and turning the robot by delta (rad, CCW) makes its
bearing beta - delta. A TDOA tau heard with the robot turned by delta from the reference was, at the
reference,

    tau_ref = A sin(asin(tau / A) + delta)   (the source in front of the pair) or
              A sin(asin(tau / A) - delta)   (behind it),

and two microphones cannot say which: every window's peaks are taken to the reference under both
hypotheses (`TurnedPeaks`, twice as many peaks, both copies with the peak's rank and score), and
evidence curves of a delay (the onset correlation) are read at `from_reference` under both, the better
kept. The true hypothesis stays put over the turn, the mirror one moves by 2 A cos(beta) delta and does
not cluster. Against the simulator's exact near-field TDOA (microphones 0.1 m ahead of the axle, turns
up to 30 deg, 400,000 random sources): the worst error is 0.36 samples at 16 kHz for sources 2-4 m
away at the microphones' height, 0.64 for sources 3-4 m away and up to 0.3 m above them, 0.94 at 2-4 m
(99 % of them within 0.3 samples), 1.9 at 1.5-4 m and up to 0.5 m above; the height shrinks |tau| (by
cos(elevation)) and the model does not know it, which matters most near the microphone axis. The tests
check the first three bounds.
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
