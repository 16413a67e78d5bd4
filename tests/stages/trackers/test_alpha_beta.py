"""The alpha-beta tracker (alpha_beta.py): its update law, its bounds ([track.alpha_beta]), jitter smoothing."""

from __future__ import annotations

import pytest

from soundservo.stages.trackers.alpha_beta import ALPHA, BETA
from tests.stages.trackers.streams import DT, SAMPLE, Tracker, TrackerConfig, kicked, scored, turning_rms


def test_a_taken_peak_corrects_tdoa_and_rate_by_the_fixed_gains() -> None:
    """Still robot, no own rate yet: the prediction is the init; a peak 1 sample off moves the TDOA by
    ALPHA of it and the rate by BETA of it per window period."""
    tracker = Tracker([2 * SAMPLE], TrackerConfig(filter="alpha-beta"))
    track = tracker.step(scored(0, [3 * SAMPLE], [0.9]), None, DT)
    assert track.measured[0] and track.tdoa[0] == pytest.approx(2 * SAMPLE + ALPHA * SAMPLE, rel=1e-12)
    assert tracker.rate[0] == pytest.approx(BETA * SAMPLE / DT, rel=1e-12)
    assert (ALPHA, BETA) == (0.3, 0.01)  # the gains every measured variant used
    # the next window predicts with that rate: tau + rate * T_e, and an empty window keeps it
    again = tracker.step(scored(1, [], []), None, DT)
    assert again.tdoa[0] == pytest.approx(track.tdoa[0] + BETA * SAMPLE, rel=1e-12) and not again.measured[0]


def test_alpha_beta_smooths_the_jitter_of_the_nearest_peak() -> None:
    assert turning_rms(TrackerConfig(filter="alpha-beta")) < turning_rms(TrackerConfig())


def test_max_rate_of_its_own_table_bounds_the_rate() -> None:
    """Wrong takes in a row (each 2.3 samples ahead) build up a rate of BETA * 2.3 / T_e samples/s each;
    [track.alpha_beta] max_rate bounds it, [track.kalman] max_rate does not."""
    free = kicked(TrackerConfig(filter="alpha-beta", gate=2.5))
    assert free.rate[0] / SAMPLE > 1.0
    bounded = kicked(TrackerConfig(filter="alpha-beta", gate=2.5, alpha_beta={"max_rate": 1.0}))
    assert bounded.rate[0] / SAMPLE == pytest.approx(1.0)
    assert kicked(TrackerConfig(filter="alpha-beta", gate=2.5, kalman={"max_rate": 1.0})).rate[0] == free.rate[0]
