"""The ideal follower of analysis.follower against closed forms and an independent bang-bang simulation."""

from __future__ import annotations

import bisect
import math

import numpy as np
import pytest

from soundservo.analysis.follower import follower_gap

W, ACCEL = math.radians(45), math.radians(100)  # the Pioneer's limits
PERIOD = 0.053  # s, one window of the simulator's truth


def _ramp(t: np.ndarray, start: float, rate: float, stop: float = math.inf) -> np.ndarray:
    """Still until `start`, then `rate` (rad/s) until `stop`, then still again."""
    return rate * (np.clip(t, start, stop) - start)


@pytest.mark.parametrize("latency", [0.0, 0.05])
def test_a_start_costs_the_acceleration_gap_and_is_then_followed(latency):
    v = math.radians(20)  # v (1 + 1/sqrt 2) = 34 deg/s < 45: the rate limit never binds
    t = np.arange(0.0, 4.0, 0.001)
    gap = follower_gap(t, _ramp(t, 1.0, v), W, ACCEL, latency)
    # it waits `latency`, then accelerates at ACCEL until it turns at v: the gap then peaks
    assert gap.max() == pytest.approx(v * latency + v**2 / (2 * ACCEL), rel=0.01)
    if latency == 0.0:  # time-optimal: accelerate, then brake onto the source at (1 + sqrt 2) v / ACCEL
        catch_up = 1.0 + (1.0 + math.sqrt(2.0)) * v / ACCEL
        assert gap[t > catch_up + 0.01].max() < math.radians(0.01)
        assert gap[(t > catch_up - 0.05) & (t < catch_up - 0.03)].min() > math.radians(0.01)
    assert gap[t > 3.0].max() < math.radians(0.01)  # on it from then on


@pytest.mark.parametrize("latency", [0.0, 0.05])
def test_a_stop_is_overshot_by_the_braking_distance(latency):
    v = math.radians(40)
    t = np.arange(0.0, 5.0, PERIOD)
    stop = float(t[40])  # the source stops on a sample: the linear reading between samples is exact
    gap = follower_gap(t, _ramp(t, -1.0, v, stop), W, ACCEL, latency)
    assert gap[t < stop].max() < 1e-9  # on it while it moves (it starts on it, at its rate)
    # on at v for `latency` more, then braking at ACCEL: v L + v^2 / (2 ACCEL) = 2 + 8 deg
    assert math.degrees(gap.max()) == pytest.approx(math.degrees(v * latency + v**2 / (2 * ACCEL)), abs=0.05)
    assert gap[-1] < math.radians(0.01)  # back on the still source


def test_a_source_faster_than_the_limit_runs_away_at_the_difference():
    v = math.radians(60)
    t = np.arange(0.0, 3.0, PERIOD)
    gap = follower_gap(t, v * t, W, ACCEL)
    # starting at v, it brakes to W in (v - W) / ACCEL, then turns at W: (v - W) t - (v - W)^2 / (2 ACCEL)
    late = t > (v - W) / ACCEL
    expected = (v - W) * t[late] - (v - W) ** 2 / (2 * ACCEL)
    assert gap[late] == pytest.approx(expected, abs=math.radians(0.05))


def _bang_bang(t: np.ndarray, angle, rate, latency: float, step: float = 2e-4) -> np.ndarray:
    """Written differently: exact source functions, a fine grid, and pure bang-bang on the switching
    function s = e + r |r| / (2 ACCEL) (e the gap, r its rate assuming the source keeps its rate):
    full acceleration toward the side s says, the rate clipped to +-W; it chatters on the curve."""
    out, h, w, now = [], float(angle(t[0])), float(rate(t[0])), float(t[0])
    for ti in t:
        while now < ti - 1e-9:
            known = max(now - latency, t[0])
            r_src = rate(known)
            e = angle(known) + r_src * (now - known) - h
            r = r_src - w
            w = min(max(w + math.copysign(ACCEL * step, e + r * abs(r) / (2 * ACCEL)), -W), W)
            h, now = h + w * step, now + step
        out.append(abs(angle(ti) - h))
    return np.array(out)


@pytest.mark.parametrize("latency", [0.0, 0.05])
def test_agrees_with_an_independent_bang_bang_follower(latency):
    # still, 35 deg/s, a stop, a reversal at 55 deg/s (past the limit), a stop; the knees on samples
    t = np.arange(0.0, 80 * PERIOD, PERIOD)
    knots_t = t[[0, 10, 35, 45, 60, 79]]
    a1 = math.radians(35) * (knots_t[2] - knots_t[1])
    a2 = a1 - math.radians(55) * (knots_t[4] - knots_t[3])
    knots_a = np.array([0.0, 0.0, a1, a1, a2, a2])

    kt, ka = knots_t.tolist(), knots_a.tolist()
    slopes = [(ka[j + 1] - ka[j]) / (kt[j + 1] - kt[j]) for j in range(len(kt) - 1)]

    def segment(x: float) -> int:  # the segment (knot j, knot j + 1] that holds x
        return min(max(bisect.bisect_left(kt, x) - 1, 0), len(slopes) - 1)

    def angle(x: float) -> float:
        j = segment(x)
        return ka[j] + slopes[j] * (x - kt[j])

    def rate(x: float) -> float:
        return slopes[segment(x)]

    gap = follower_gap(t, np.array([angle(x) for x in t]), W, ACCEL, latency)
    reference = _bang_bang(t, angle, rate, latency)
    assert np.degrees(np.abs(gap - reference)).max() < 0.1
    assert math.degrees(reference.max()) > 10.0  # not a trivial case: the reversal costs degrees
