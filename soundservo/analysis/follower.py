"""The ideal follower of a bearing: what the best robot within given turn limits could do (rad, s).

The lag metrics that excuse a target the robot cannot follow (analysis.metrics, `*_followable_*`)
compare the run with this follower, a heading h turning at rate w with |w| <= max_omega and
|dw/dt| <= accel, that knows the source's bearing and bearing rate at each instant (the samples
read as linear between them) but not their future: it assumes the source keeps its present rate
and closes the gap time-optimally, on the braking curve of the relative motion,
w = rate + sign(e) sqrt(2 accel |e|) (e = bearing - h), clipped to the rate limit and reached at
most at `accel`. With a latency L it acts at each instant on what it knew L earlier, extrapolated
with that rate (the best a robot whose commands take effect L later can do). docs/benchmarks.md,
"A fast target beside a talker", says how the metric uses it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["follower_gap"]

SUBSTEP = 0.002  # s: the follower's integration step; its chatter at the gap's zero is accel SUBSTEP^2


def follower_gap(t: np.ndarray, angle: np.ndarray, max_omega: float, accel: float, latency: float = 0.0) -> np.ndarray:
    """|bearing - h| (rad) at each sample of one source's unwrapped bearing `angle` (rad) at times `t` (s).

    Between samples the bearing is read as linear (the present rate is its segment's slope, the
    truth being sampled per window); the follower starts on the source at t[0], at its rate.
    max_omega (rad/s) > 0, accel (rad/s^2) > 0, latency (s) >= 0.
    """
    t, angle = np.asarray(t, dtype=np.float64), np.asarray(angle, dtype=np.float64)
    out = np.zeros(t.size)
    if t.size < 2:
        return out
    slope = np.diff(angle) / np.maximum(np.diff(t), 1e-12)  # slope[j]: the rate on (t[j], t[j + 1]]
    h, w, j = float(angle[0]), float(slope[0]), 0
    for i in range(1, t.size):
        steps = max(1, math.ceil((t[i] - t[i - 1]) / SUBSTEP))
        dt = (t[i] - t[i - 1]) / steps
        for n in range(steps):
            now = t[i - 1] + n * dt  # the step's start: the gap it sees now, closed over the step
            known = max(now - latency, t[0])  # what it knows: the source at that time, and its rate
            while j + 1 < slope.size and t[j + 1] < known:
                j += 1
            seen = angle[j] + slope[j] * (now - t[j])  # extrapolated from `known` to now at that rate
            w = _next_rate(seen - h, float(slope[j]), w, max_omega, accel, dt)
            h += w * dt
        out[i] = abs(angle[i] - h)
    return out


def _next_rate(gap: float, rate: float, w: float, max_omega: float, accel: float, dt: float) -> float:
    """The rate after one step dt: toward the braking curve's rate for `gap`, within both limits.

    |gap| / dt caps the curve near the zero (a gap closed in one step), where sqrt has no slope bound."""
    close = math.copysign(min(math.sqrt(2.0 * accel * abs(gap)), abs(gap) / dt), gap)
    want = min(max(rate + close, -max_omega), max_omega)
    return min(max(want, w - accel * dt), w + accel * dt)
