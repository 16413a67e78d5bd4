"""The alpha-beta tracker: the paper's nearest-peak association; fixed gains correct (TDOA, own rate)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from soundservo.stages.trackers.base import Init
from soundservo.stages.trackers.nearest import OwnRateConfig, OwnRateTracker

if TYPE_CHECKING:
    from soundservo.stages.track import TrackerConfig

__all__ = ["AlphaBetaConfig", "AlphaBetaTracker"]

# Share of a taken peak's innovation (peak - prediction) that corrects the TDOA: 0.3 smooths the peaks'
# jitter over about three windows.
ALPHA = 0.3
# Share of the innovation, per window period T_e, that corrects the own rate: small, so that a rate is
# believed only after many peaks agree on it.
BETA = 0.01


@dataclass(frozen=True)
class AlphaBetaConfig(OwnRateConfig):
    """The alpha-beta filter (`filter = "alpha-beta"`).

    It assumes that the source's own TDOA rate is nearly constant over a few seconds: the fixed gains
    average the jitter of the taken peaks and bridge the windows without one, at the price of following
    a wrong peak as readily as the right one.
    """


class AlphaBetaTracker(OwnRateTracker):
    """Nearest peak, then tau = pred + ALPHA (z - pred), r = r + BETA (z - pred) / T_e."""

    def __init__(
        self, init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None
    ) -> None:
        super().__init__(init, config, desired=desired, a=a)
        self.own = config.alpha_beta

    def rate_sigma(self) -> np.ndarray:
        """The rate's spread is not known: NaN."""
        return np.full(self.k, np.nan)

    def _correct(self, pred: np.ndarray, z: np.ndarray, measured: np.ndarray, dt: float) -> None:
        resid = np.where(measured, z - pred, 0.0)
        self.tau = pred + ALPHA * resid
        if dt > 0:
            self.rate = self.rate + BETA * resid / dt
