"""The tracker's confidence gate keeps the TDOA stage's noise floor, GATE_FLOOR_WINDOW seconds, at any
window period (not a count of windows that is 3 s only at the default period): the tracker gated at T
on the ungated stream takes the windows the stage's own gate at T keeps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from soundservo.log.records import TdoaPeaks
from soundservo.stages.tdoa import GATE_FLOOR_WINDOW, TdoaConfig, tdoa_of_signal
from soundservo.stages.track import window_dt
from soundservo.stages.trackers import base
from tests.stages.trackers.streams import Tracker, config

RATE = 16000


def test_the_floor_is_the_stage_s_at_the_default_period() -> None:
    plan = TdoaConfig().plan()
    assert base.noise_floor_windows(plan.hop / plan.rate) == round(GATE_FLOOR_WINDOW * plan.rate / plan.hop) == 56


@pytest.mark.parametrize("period", [0.02, 0.025, 0.1, 0.053125])
def test_the_floor_counts_the_stage_s_windows_at_any_period(period: float) -> None:
    cfg = dataclasses.replace(TdoaConfig(), hop=period)
    plan = cfg.plan()
    stamps = [p.stamp for p in tdoa_of_signal(np.zeros((RATE, 2)), RATE, cfg)]  # the stamps the stage writes
    measured = (stamps[1] - stamps[0]) * 1e-9
    assert base.noise_floor_windows(measured) == round(GATE_FLOOR_WINDOW * plan.rate / plan.hop)


def _spurts(seed: int) -> np.ndarray:
    """A quiet second; noise 20 dB louder; a clean spurt of 1.6 s; a spurt of two equal sources (ambiguous
    windows): the quiet start stays in a floor of more than 3 s, a floor of less is up at the noise."""
    from tests.stages.test_tdoa import tdoa_delayed_pair  # a test module: imported where it is used

    rng = np.random.default_rng(seed)
    x = 0.1 * rng.standard_normal((120 * 850, 2))
    x[:RATE] *= 0.1
    x[20 * 850 : 50 * 850] += tdoa_delayed_pair(30 * 850, RATE, TAU, 15, seed=20)
    x[70 * 850 : 100 * 850] += tdoa_delayed_pair(30 * 850, RATE, TAU, -5, seed=70)
    x[70 * 850 : 100 * 850] += tdoa_delayed_pair(30 * 850, RATE, -5 / RATE, -5, seed=71)
    return x


TAU = 3 / RATE


def _track(peaks: list[TdoaPeaks], gate: float | None) -> tuple[np.ndarray, np.ndarray]:
    """TDOA (s) and measured flag per window: the default tracker (grid), one source."""
    tracker, previous, out = Tracker([TAU], config("default", grid={"gate_confidence": gate})), None, []
    for p in peaks:
        t = tracker.step(p, None, window_dt(previous, p.stamp))
        out.append((t.tdoa[0], t.measured[0]))
        previous = p.stamp
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


@pytest.mark.parametrize("period", [0.025, 0.1])
def test_the_tracker_s_gate_keeps_the_stage_s_windows_at_another_period(period: float) -> None:
    threshold = 0.5
    cfg = dataclasses.replace(TdoaConfig(), hop=period)
    x = _spurts(11)
    ungated = tdoa_of_signal(x, RATE, cfg)
    gated = tdoa_of_signal(x, RATE, dataclasses.replace(cfg, gate_confidence=threshold))
    dropped = sum(u.tdoa.size > 0 and g.tdoa.size == 0 for u, g in zip(ungated, gated, strict=True))
    assert 5 < dropped < len(ungated) - 10  # the stage's gate acted, and kept windows
    for a, b in zip(_track(ungated, threshold), _track(gated, None), strict=True):
        np.testing.assert_array_equal(a, b)
