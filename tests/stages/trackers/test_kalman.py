"""The Kalman tracker (kalman.py): its own rate, its bounds (its [track.kalman] table), jitter smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from tests.stages.trackers.streams import (
    DT,
    SAMPLE,
    Tracker,
    TrackerConfig,
    constant_rate,
    kicked,
    run,
    scored,
    turning_rms,
)


def test_kalman_smooths_the_jitter_of_the_nearest_peak() -> None:
    """A still source, the robot turning, jittery peaks (0.5 sample): the filter, driven by eq. 21, is
    closer to the truth than the paper's raw nearest peak."""
    assert turning_rms(TrackerConfig(filter="kalman")) < 0.8 * turning_rms(TrackerConfig())


def test_kalman_estimates_the_sources_own_rate() -> None:
    """A source at a constant 3 samples/s (robot still): source_rate() within 1 sample/s of it, with a
    known spread narrower than the prior's (one second of source acceleration); the paper's tracker 0."""
    truth, peaks = constant_rate(3.0)
    tracker = Tracker([truth[0, 0]], TrackerConfig(filter="kalman"))
    run(tracker, peaks)
    assert abs(tracker.source_rate()[0] / SAMPLE - 3.0) < 1.0, tracker.source_rate() / SAMPLE
    assert not tracker.predicted()[0]
    rate, sigma, predicted = tracker.source_motion()  # what the moving-target term reads
    assert rate[0] == tracker.rate[0] and predicted[0] == 0
    assert 0 < sigma[0] < tracker.config.kalman.source_accel * SAMPLE, sigma / SAMPLE
    paper = Tracker([truth[0, 0]])
    run(paper, peaks)
    assert paper.source_rate()[0] == 0.0 and np.isinf(paper.source_motion()[1]).all()


def test_max_rate_bounds_the_rate_and_rate_decay_is_exponential() -> None:
    """Wrong takes in a row drive the Kalman rate up (one peak at the gate's edge moves it by about
    1.4-2.2 samples/s, measured); max_rate bounds it; with rate_decay T a predicted source's rate
    then decays as exp(-t / T) (closed form), its variance with it."""
    free = kicked(TrackerConfig(filter="kalman", gate=2.5))
    assert free.rate[0] / SAMPLE > 5.0
    bounded = kicked(TrackerConfig(filter="kalman", gate=2.5, kalman={"max_rate": 3.0}))
    assert bounded.rate[0] / SAMPLE == pytest.approx(3.0)
    decaying = kicked(TrackerConfig(filter="kalman", gate=2.5, kalman={"rate_decay": 0.5}))
    r0 = decaying.rate[0]
    run(decaying, [scored(20 + i, [], []) for i in range(10)])
    assert decaying.rate[0] == pytest.approx(r0 * np.exp(-10 * DT / 0.5), rel=1e-9)
    assert decaying.predicted()[0] and not decaying.lost[0]
    assert decaying.source_rate()[0] == decaying.rate[0]
    # the other filters' tables are not the Kalman filter's
    assert kicked(TrackerConfig(filter="kalman", gate=2.5, alpha_beta={"max_rate": 3.0})).rate[0] == free.rate[0]
