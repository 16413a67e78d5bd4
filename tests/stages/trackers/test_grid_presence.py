"""The grid tracker's presence gate: windows where no one is heard (a talker's pauses, between words) are
predicted over, whatever their peaks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soundservo.log.records import TdoaPeaks
from soundservo.stages.confidence import PRESENCE_THRESHOLD
from tests.stages.trackers.streams import DT, HOP_NS, SAMPLE, A, Tracker, config


def _window(i: int, taus: list[float], scores: list[float], presence: float = math.nan) -> TdoaPeaks:
    return TdoaPeaks(
        stamp=(i + 1) * HOP_NS, tdoa=np.asarray(taus) * SAMPLE, score=scores, a=A, energy=1e-3, presence=presence
    )


def _grid_config(**grid: object):
    return config("default", grid={"gate_confidence": None, **grid})


@pytest.mark.parametrize("presence", [0.2, PRESENCE_THRESHOLD - 0.01])
def test_presence_gate_predicts_over_the_windows_where_no_one_is_heard(presence: float) -> None:
    """A fan's peak 5 samples off in windows whose presence is below the gate: the track is exactly the
    prediction over empty windows (not measured); at or above the gate, and in a record without the
    field (NaN), the same peaks pull the track."""
    on = _grid_config(gate_presence=PRESENCE_THRESHOLD)  # the TDOA stage's own threshold
    gated, plain, empty = Tracker([0.0], on), Tracker([0.0], _grid_config()), Tracker([0.0], on)
    assert plain.config.grid.gate_presence is None  # off by default
    for i in range(10):
        g = gated.step(_window(i, [5.0], [0.9], presence), None, DT)
        e = empty.step(_window(i, [], []), None, DT)
        p = plain.step(_window(i, [5.0], [0.9], presence), None, DT)
        assert g.tdoa[0] == e.tdoa[0] and not g.measured[0]
    assert p.tdoa[0] > 3 * SAMPLE  # the gate is what held it
    levels = (PRESENCE_THRESHOLD, math.nan) * 5
    heard = [gated.step(_window(10 + i, [5.0], [0.9], q), None, DT) for i, q in enumerate(levels)]
    assert heard[-1].tdoa[0] > 3 * SAMPLE and heard[-2].measured[0] and heard[-1].measured[0]
