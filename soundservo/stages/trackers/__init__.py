"""The trackers: one class per filter behind the `Tracker` protocol, chosen by name from `TRACKERS`.

    tracker = make_tracker(init, config, desired=[0.0])   # TRACKERS[config.filter]
    track = tracker.step(peaks, cmd, dt)

A new filter is a class that satisfies `Tracker` (`TrackerBase` gives the shared state) and one line in
`TRACKERS`; its own settings, if any, a group in `soundservo.stages.track.TrackerConfig`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from soundservo.stages.trackers.alpha_beta import AlphaBetaConfig, AlphaBetaTracker
from soundservo.stages.trackers.base import Init, Tracker, TrackerBase, TrackerFactory
from soundservo.stages.trackers.grid import GridConfig, GridTracker
from soundservo.stages.trackers.kalman import KalmanConfig, KalmanTracker
from soundservo.stages.trackers.nearest import NearestConfig, NearestPeakTracker

if TYPE_CHECKING:
    from soundservo.stages.track import TrackerConfig

__all__ = [
    "TRACKERS",
    "AlphaBetaConfig",
    "AlphaBetaTracker",
    "GridConfig",
    "GridTracker",
    "KalmanConfig",
    "KalmanTracker",
    "NearestConfig",
    "NearestPeakTracker",
    "Tracker",
    "TrackerBase",
    "TrackerFactory",
    "make_tracker",
]

# [track] filter -> the tracker class
TRACKERS: dict[str, TrackerFactory] = {
    "paper": NearestPeakTracker,
    "alpha-beta": AlphaBetaTracker,
    "kalman": KalmanTracker,
    "grid": GridTracker,
}


def make_tracker(init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None) -> Tracker:
    """The tracker `config.filter` names, started at the init's TDOAs (s, ascending).

    Args:
        init: the initial TDOAs (a `TdoaInit` or values, s).
        config: the [track] settings.
        desired: tau* per source (s, ascending; NaN = none), None = none.
        a: A (s), when known before the first window: the desired values are checked against it now.
    """
    return TRACKERS[config.filter](init, config, desired=desired, a=a)
