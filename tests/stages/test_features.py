"""TdoaFeature and the TDOA Jacobian, checked against finite differences of the exact geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.stages.features import FeatureError, TdoaFeature, interaction_matrix, nu_of, tdoa_jacobian

D, C, D_X = 0.31, 343.0, 0.1
A = D / C


def exact_tau(pose: np.ndarray, source: np.ndarray, d_x: float = D_X) -> float:
    """Near-field TDOA (s): exact path difference to microphones at (d_x, +-D/2), left = +y."""
    x, y, th = pose
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    left = np.array([x, y]) + rot @ np.array([d_x, D / 2])
    right = np.array([x, y]) + rot @ np.array([d_x, -D / 2])
    return float((np.linalg.norm(source - right) - np.linalg.norm(source - left)) / C)


def fd_jacobian(pose: np.ndarray, source: np.ndarray, d_x: float = D_X, eps: float = 1e-6) -> np.ndarray:
    """(dtau/du, dtau/domega) by central differences of the unicycle's pose velocity."""
    th = pose[2]
    directions = (np.array([math.cos(th), math.sin(th), 0.0]), np.array([0.0, 0.0, 1.0]))

    def slope(v: np.ndarray) -> float:
        return (exact_tau(pose + eps * v, source, d_x) - exact_tau(pose - eps * v, source, d_x)) / (2 * eps)

    return np.array([slope(v) for v in directions])


def source_at(beta: float, ell: float, d_x: float = D_X) -> np.ndarray:
    """A source at bearing beta (rad, CCW from forward) and range ell (m) from M, robot at the origin."""
    return np.array([d_x + ell * math.cos(beta), ell * math.sin(beta)])


ORIGIN = np.zeros(3)
BEARINGS = np.radians([-85, -60, -30, -5, 0, 10, 45, 70, 88])


@pytest.mark.parametrize("ell", [1.0, 2.0, 4.0])
@pytest.mark.parametrize("beta", BEARINGS)
def test_jacobian_matches_exact_geometry_in_front(beta: float, ell: float) -> None:
    source = source_at(beta, ell)
    tau = exact_tau(ORIGIN, source)
    model = tdoa_jacobian(tau, A, ell, D_X)[0]
    truth = fd_jacobian(ORIGIN, source)
    # Far-field error is second order in d / l: measured below 0.013 A at 1 m (bound 0.024 A).
    scale = (D / ell) ** 2 / 4 * np.array([A / ell, A])
    assert np.all(np.abs(model - truth) <= scale), (model, truth)


def test_far_field_error_vanishes_quadratically_with_range() -> None:
    def worst(ell: float) -> float:
        errs = []
        for beta in BEARINGS:
            source = source_at(beta, ell)
            model = tdoa_jacobian(exact_tau(ORIGIN, source), A, ell, D_X)[0]
            errs.append(np.max(np.abs(model - fd_jacobian(ORIGIN, source)) / np.array([A / ell, A])))
        return max(errs)

    near, far = worst(1.0), worst(8.0)
    assert far < near / 30  # 64 for an exact square law


def test_omega_column_needs_no_range_when_pair_on_the_axle() -> None:
    """With D_x = 0 the turn column is -nu whatever l_hat: l_hat only enters through u and D_x."""
    source = source_at(0.6, 3.0, d_x=0.0)
    tau = exact_tau(ORIGIN, source, d_x=0.0)
    truth = fd_jacobian(ORIGIN, source, d_x=0.0)
    for l_hat in (0.2, 1.0, 50.0):
        assert tdoa_jacobian(tau, A, l_hat, 0.0)[0, 1] == pytest.approx(truth[1], rel=5e-3)


@pytest.mark.parametrize("beta", np.radians([100, 135, 170, -120, -175]))
def test_behind_the_pair_the_jacobian_has_the_opposite_nu(beta: float) -> None:
    """Front/back ambiguity (SPEC 1): same tau, true Jacobian is the front model with nu -> -nu."""
    ell = 3.0
    source = source_at(beta, ell)
    tau = exact_tau(ORIGIN, source)
    nu = -nu_of(tau, A)[()]
    rear_model = np.array([tau * nu / (A * ell), -nu * (1 + D_X * nu / (A * ell))])
    truth = fd_jacobian(ORIGIN, source)
    assert np.allclose(rear_model, truth, atol=(D / ell) ** 2 / 4 * A)
    assert np.sign(truth[1]) == -np.sign(tdoa_jacobian(tau, A, ell, D_X)[0, 1])


def test_feature_interaction_is_the_interaction_matrix() -> None:
    f = TdoaFeature(0.4 * A, A, 1.5)
    assert np.array_equal(f.interaction(), interaction_matrix(0.4 * A, A, 1.5))
    assert f.values().tolist() == [0.4 * A]
    assert f.nu == pytest.approx(A * math.sqrt(1 - 0.16))


def test_error_is_value_minus_goal() -> None:
    cur, goal = TdoaFeature(0.3 * A, A), TdoaFeature(-0.2 * A, A)
    assert cur.error(goal).tolist() == pytest.approx([0.5 * A])
    assert goal.error(cur).tolist() == pytest.approx([-0.5 * A])


@pytest.mark.parametrize(
    ("tau", "a", "l_hat"),
    [
        (1.01 * A, A, 1.0),
        (-1.01 * A, A, 1.0),
        (0.0, A, 0.0),
        (0.0, A, -1.0),
        (math.nan, A, 1.0),
        (0.0, 0.0, 1.0),
        (0.0, A, math.inf),
        (True, A, 1.0),
    ],
)
def test_bad_features_are_refused(tau: float, a: float, l_hat: float) -> None:
    with pytest.raises(FeatureError) as info:
        TdoaFeature(tau, a, l_hat)
    assert isinstance(info.value, BadInput) and isinstance(info.value, ValueError)


def test_tiny_overshoot_of_a_is_accepted_and_clipped_builder_clips() -> None:
    assert TdoaFeature(A * (1 + 1e-9), A).nu == 0.0
    assert TdoaFeature.clipped(1.2 * A, A).tau == A
    assert TdoaFeature.clipped(-1.2 * A, A).tau == -A


def test_axis_floor_keeps_the_side_and_only_acts_near_the_axis() -> None:
    nu_min = 0.05 * A
    on_axis = TdoaFeature(A, A).interaction(nu_min=nu_min)
    tau_min = A * math.sqrt(1 - 0.05**2)
    assert np.allclose(on_axis, interaction_matrix(tau_min, A, 1.0))
    assert np.allclose(TdoaFeature(-A, A).interaction(nu_min=nu_min), interaction_matrix(-tau_min, A, 1.0))
    inside = TdoaFeature(0.5 * A, A)
    assert np.array_equal(inside.interaction(nu_min=nu_min), inside.interaction())


@given(
    tau=st.floats(-1.0, 1.0).map(lambda r: r * A),
    l_hat=st.floats(1e-6, 5.0),
    nu_min=st.floats(0.0, 1.0).map(lambda r: r * A),
)
def test_interaction_is_always_finite(tau: float, l_hat: float, nu_min: float) -> None:
    L = TdoaFeature(tau, A, l_hat).interaction(nu_min=nu_min)
    assert L.shape == (1, 3) and np.all(np.isfinite(L))
    assert abs(L[0, 2]) <= A  # |dtau/domega| of the pair alone never exceeds A
