"""The TDOA as a sensor feature: its value and its interaction matrix (paper equations 3-4).

Conventions (docs/design.md, "Conventions"): tau = t_right - t_left = A sin(beta), beta the bearing from straight
ahead (CCW positive), A = d / c, nu = sqrt(A^2 - tau^2). In front of the pair, with the source at
distance l from M, the TDOA moves with the twist (v_x, v_y, omega_z) of the microphone frame as

    dtau/dt = L_tau @ (v_x, v_y, omega_z),   L_tau = [tau nu / (A l),  -nu^2 / (A l),  -nu].

This is the paper's (4) with its axes and sign of omega changed to REP-103.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from soundservo.errors import BadInput
from soundservo.model import DEFAULT_MODEL, interaction_matrix, nu_of, tdoa_jacobian

__all__ = [
    "FeatureError",
    "TdoaFeature",
    "check_tdoa_range",
    "interaction_matrix",
    "nu_of",
    "tdoa_jacobian",
]


# Relative tolerance on |tau| <= A: round-off from A = d / c computed in another unit or order.
_TAU_REL_TOL = 1e-6


def _is_finite_number(value: object) -> bool:
    real = isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool)
    return real and bool(np.isfinite(value))


class FeatureError(BadInput, ValueError):
    """A feature built from values that have no geometric meaning (|tau| > A, l_hat <= 0, ...)."""


@dataclass(frozen=True, slots=True)
class TdoaFeature:
    """One TDOA as a servo feature: its value, what its interaction matrix needs, and its error.

    Attributes:
        tau: the TDOA tau = t_right - t_left (s), in [-A, A] (checked, with a 1e-6 relative slack).
        a: A = d / c (s), the largest physical |tau|.
        l_hat: the assumed range from the pair's midpoint M to the source (m), > 0 (paper eq. 9).

    A goal (tau*) is a second TdoaFeature; `error(goal)` is tau - tau* (paper eq. 1): a TDOA is not
    an angle, so there is no wrapping. The interaction matrix is the front-of-the-pair model
    (`interaction_matrix`); behind the pair the true one has the opposite sign of nu (the rear equilibrium is unstable).
    """

    tau: float
    a: float
    l_hat: float = DEFAULT_MODEL.l_hat

    def __post_init__(self) -> None:
        for name in ("tau", "a", "l_hat"):
            value = getattr(self, name)
            if not _is_finite_number(value):
                raise FeatureError(f"TdoaFeature.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.a <= 0.0:
            raise FeatureError(f"TdoaFeature: A must be > 0 s, got {self.a!r}")
        if self.l_hat <= 0.0:
            raise FeatureError(f"TdoaFeature: l_hat must be > 0 m, got {self.l_hat!r}")
        if abs(self.tau) > self.a * (1.0 + _TAU_REL_TOL):
            raise FeatureError(f"TdoaFeature: |tau| = {abs(self.tau):.9g} s exceeds A = {self.a:.9g} s")

    @classmethod
    def clipped(cls, tau: float, a: float, l_hat: float = DEFAULT_MODEL.l_hat) -> TdoaFeature:
        """Build from a measured tau (s) that may overshoot A slightly (peak interpolation): clip it."""
        return cls(float(np.clip(tau, -a, a)), a, l_hat)

    @property
    def nu(self) -> float:
        """nu = sqrt(A^2 - tau^2) (s); 0 when the source is on the microphone axis."""
        return float(nu_of(self.tau, self.a)[()])

    def values(self) -> np.ndarray:
        """The feature vector s = (tau,) (s)."""
        return np.array([self.tau])

    def error(self, goal: TdoaFeature) -> np.ndarray:
        """e = tau - tau* (s), shape (1,) (paper eq. 1)."""
        if not isinstance(goal, TdoaFeature):
            raise TypeError(f"goal must be a TdoaFeature, got {type(goal).__name__}")
        return self.values() - goal.values()

    def interaction(self, *, nu_min: float = 0.0, l_min: float = 0.0) -> np.ndarray:
        """Interaction matrix L_tau (1 x 3) of paper eq. 9 in REP-103 axes (see the module doc).

        Args:
            nu_min: floor on nu (s) for control: on the microphone axis (nu = 0) L is 0 and a
                pseudo-inverse would not move the robot; evaluating L at nu = nu_min instead (the same
                side, |tau| reduced) keeps the law turning toward the source. 0 gives the exact model.
            l_min: floor on l_hat (m), for the singular case l_hat <= D_x nu / A (see control.Task).
        """
        tau, nu = self.tau, min(nu_min, self.a)
        if self.nu < nu:  # move tau inward to where nu = nu_min, keeping its side
            tau = float(np.copysign(np.sqrt(self.a * self.a - nu * nu), self.tau))
        return interaction_matrix(tau, self.a, max(self.l_hat, l_min))


def check_tdoa_range(values: np.ndarray | Sequence[float], a: float, what: str = "desired TDOA") -> None:
    """Refuse TDOAs (s) that are not finite or lie outside [-A, A], the physical range of a TDOA.

    Raises:
        BadInput: naming the values in us and the range.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    bad = ~np.isfinite(v) | (np.abs(v) > a * (1 + 1e-9))
    if np.any(bad):
        us = ", ".join(f"{x * 1e6:+.1f}" for x in v[bad])
        raise BadInput(f"{what} {us} us outside [-A, A] = [-{a * 1e6:.1f}, +{a * 1e6:.1f}] us")
