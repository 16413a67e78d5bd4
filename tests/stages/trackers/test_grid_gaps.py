"""The grid tracker through gaps and echoes: windows where no one is heard (the presence gate), a source
that turns up elsewhere (relocation), and a lost source confirmed before it counts as found."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soundservo.log.records import TdoaPeaks
from soundservo.stages.confidence import PRESENCE_THRESHOLD
from soundservo.stages.trackers.grid import GridConfig, _Grid
from tests.stages.trackers.streams import DT, HOP_NS, SAMPLE, A, Tracker, config


def _window(i: int, taus: list[float], scores: list[float], presence: float = math.nan) -> TdoaPeaks:
    return TdoaPeaks(
        stamp=(i + 1) * HOP_NS, tdoa=np.asarray(taus) * SAMPLE, score=scores, a=A, energy=1e-3, presence=presence
    )


def _grid_config(**grid: object):
    return config("default", grid={"gate_confidence": None, **grid})


@pytest.mark.parametrize("presence", [0.2, 0.68])
def test_presence_gate_predicts_over_the_windows_where_no_one_is_heard(presence: float) -> None:
    """A fan's peak 5 samples off in windows whose presence is below the gate: the track is exactly the
    prediction over empty windows (not measured); at or above the gate, and in a record without the
    field (NaN), the same peaks pull the track."""
    gated, plain = Tracker([0.0], _grid_config()), Tracker([0.0], _grid_config(gate_presence=None))
    empty = Tracker([0.0], _grid_config())
    assert gated.config.grid.gate_presence == PRESENCE_THRESHOLD  # the default: the TDOA stage's own threshold
    for i in range(10):
        g = gated.step(_window(i, [5.0], [0.9], presence), None, DT)
        e = empty.step(_window(i, [], []), None, DT)
        p = plain.step(_window(i, [5.0], [0.9], presence), None, DT)
        assert g.tdoa[0] == e.tdoa[0] and not g.measured[0]
    assert p.tdoa[0] > 3 * SAMPLE  # the gate is what held it
    heard = [gated.step(_window(10 + i, [5.0], [0.9], q), None, DT) for i, q in enumerate((0.69, math.nan) * 5)]
    assert heard[-1].tdoa[0] > 3 * SAMPLE and heard[-1].measured[0]


def test_relocation_moves_that_share_of_each_rate_row_evenly_over_the_tdoa_cells() -> None:
    """With no random walks and the robot still, one prediction keeps 1 - (1 - exp(-lambda dt)) of the mass
    where it was and spreads the rest evenly over the TDOA cells of its own rate row (the rate is kept)."""
    lam = 0.5
    g = _Grid(0.0, A, GridConfig(relocate=lam, diffusion=0.0, rate_diffusion=0.0), 1.0 / SAMPLE)
    g.p = np.zeros_like(g.p)
    row, col = g.v.size // 2, g.t.size // 2 + 8  # own rate 0: the mass stays in its cell but for the move
    g.p[row, col] = 1.0
    g.predict(np.zeros(g.t.size), DT)
    moved = 1.0 - np.exp(-lam * DT)
    expected = np.zeros_like(g.p)
    expected[row] = moved / g.t.size
    expected[row, col] += 1.0 - moved
    np.testing.assert_allclose(g.p, expected, rtol=1e-12, atol=1e-15)


def test_relocation_leaves_an_echo_for_the_source_that_is_heard_more_often() -> None:
    """The track starts on an echo at -6 samples that is heard in one window of three; the source, at +6,
    in two of three. With relocation the track moves to the source within 1 s; without it the posterior
    has no mass there and it stays on the echo. A lone window at +6 does not move it."""
    rng = np.random.default_rng(3)
    windows = []
    for i in range(40):
        taus, scores = [], []
        if i % 3 != 2:
            taus.append(6.0 + rng.normal(0, 0.2)), scores.append(0.6)
        if i % 3 == 2:
            taus.append(-6.0 + rng.normal(0, 0.2)), scores.append(0.6)
        windows.append(_window(i, taus, scores))
    ends = {}
    for lam in (0.0, 1.0):
        tracker = Tracker([-6.0 * SAMPLE], _grid_config(relocate=lam))
        tracks = [tracker.step(w, None, DT) for w in windows]
        ends[lam] = np.array([t.tdoa[0] for t in tracks]) / SAMPLE
    assert np.all(ends[0.0] < -4.0), ends[0.0]
    assert np.all(np.abs(ends[1.0][19:] - 6.0) < 1.0), ends[1.0]
    lone = Tracker([-6.0 * SAMPLE], _grid_config(relocate=1.0))
    for i in range(10):
        lone.step(_window(i, [-6.0], [0.6]), None, DT)
    track = lone.step(_window(10, [6.0], [0.9]), None, DT)
    assert abs(track.tdoa[0] / SAMPLE + 6.0) < 1.0


@pytest.mark.parametrize("confirm", [0, 3])
def test_a_lost_source_counts_as_found_after_confirm_measured_windows(confirm: int) -> None:
    """Lost after MAX_LOST empty windows; then heard again: with `confirm` it stays lost (the law holds)
    until measured in that many windows, an empty window in between not counting; with 0 at once."""
    tracker = Tracker([2.0 * SAMPLE], _grid_config(confirm=confirm))
    for i in range(12):
        tracker.step(_window(i, [], []), None, DT)
    assert tracker.lost[0]
    lost = []
    for i, taus in enumerate(([2.0], [], [2.0], [2.0], [2.0])):
        track = tracker.step(_window(12 + i, taus, [0.9] * len(taus)), None, DT)
        lost.append(bool(tracker.lost[0]))
        assert track.measured[0] == bool(taus)
    expected = [False] * 5 if confirm == 0 else [True, True, True, False, False]
    assert lost == expected
