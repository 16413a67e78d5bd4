"""The Kalman tracker: the paper's nearest-peak association, and a 2-state (TDOA, own rate) Kalman filter."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from soundservo.settings import setting
from soundservo.stages.trackers.base import Init
from soundservo.stages.trackers.nearest import OwnRateConfig, OwnRateTracker

if TYPE_CHECKING:
    from soundservo.stages.track import TrackerConfig

__all__ = ["KalmanConfig", "KalmanTracker"]

# Random walk (samples / s^0.5) of the TDOA that equation 21 does not explain: the error of l_hat, the
# approximated range, while the robot moves.
MODEL_SIGMA = 0.5


@dataclass(frozen=True)
class KalmanConfig(OwnRateConfig):
    """The Kalman filter (`filter = "kalman"`), driven by equation 21 as a known input.

    It assumes a constant-velocity source (white acceleration) and Gaussian peak jitter: the gains then
    weigh each taken peak by how far the prediction has drifted since the last one. Its weakness is the
    association, not the dynamics: it follows whatever peak its gate holds.
    """

    meas_sigma: float = setting(
        1.0, paper=1.0, unit="samples", gt=0, help="Standard deviation of a measured TDOA (samples)."
    )
    source_accel: float = setting(
        2.0, paper=2.0, unit="samples/s^1.5", ge=0, help="Spread of the source's TDOA acceleration (samples/s^1.5)."
    )


class KalmanTracker(OwnRateTracker):
    """Nearest peak, then the Kalman update of (TDOA, own rate) per source; the covariance (K, 2, 2) starts
    at the gate for the TDOA and one second of source acceleration for the rate."""

    def __init__(
        self, init: Init, config: TrackerConfig, *, desired: Init | None = None, a: float | None = None
    ) -> None:
        super().__init__(init, config, desired=desired, a=a)
        self.own = self.kalman = config.kalman
        self._cov = np.tile(self._initial_cov(), (self.k, 1, 1))

    def _initial_cov(self) -> np.ndarray:
        c = self.config
        return np.diag([(c.gate / c.rate) ** 2, (self.kalman.source_accel / c.rate) ** 2])

    def rate_sigma(self) -> np.ndarray:
        return np.sqrt(self._cov[:, 1, 1])

    def _correct(self, pred: np.ndarray, z: np.ndarray, measured: np.ndarray, dt: float) -> None:
        rate_hz, k = self.config.rate, self.kalman
        f = np.array([[1.0, dt], [0.0, 1.0]])
        qa = (k.source_accel / rate_hz) ** 2
        q = qa * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        q[0, 0] += (MODEL_SIGMA / rate_hz) ** 2 * dt
        r = (k.meas_sigma / rate_hz) ** 2
        cov = f @ self._cov @ f.T + q  # (k, 2, 2)
        tau, rate = pred.copy(), self.rate.copy()
        for i in np.flatnonzero(measured):
            gain = cov[i, :, 0] / (cov[i, 0, 0] + r)
            resid = z[i] - pred[i]
            tau[i] += gain[0] * resid
            rate[i] += gain[1] * resid
            cov[i] = cov[i] - np.outer(gain, cov[i, 0, :])
        self.tau, self.rate, self._cov = tau, rate, cov

    def _reorder(self, order: np.ndarray) -> None:
        super()._reorder(order)
        self._cov = self._cov[order]

    def _decay_rate_spread(self, phi: np.ndarray) -> None:
        self._cov[:, 1, :] *= phi[:, None]
        self._cov[:, :, 1] *= phi[:, None]

    def _restart(self, i: int) -> None:
        super()._restart(i)
        self._cov[i] = self._initial_cov()
