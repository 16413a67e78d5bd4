"""Exact geometry: conventions, far-field limit, and the Jacobian against finite differences."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.sim.geometry import (
    bearing,
    exact_tdoa,
    far_field_tdoa,
    mic_midpoint,
    mic_positions,
    robot_to_room,
)
from soundservo.stages.features import tdoa_jacobian

D, D_X, C = 0.31, 0.1, 343.0
A = D / C

poses = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi, exclude_max=True))
angles = st.floats(-math.pi, math.pi)


def _source_at(pose: tuple[float, float, float], beta: float, dist: float) -> np.ndarray:
    """A source at bearing beta (rad) and distance dist (m) from M."""
    m = mic_midpoint(pose, D_X)
    return m + dist * np.array([math.cos(pose[2] + beta), math.sin(pose[2] + beta)])


def test_mic_layout_follows_the_conventions() -> None:
    # heading +y: the robot's left is -x
    mics = mic_positions((1.0, 2.0, math.pi / 2), D_X, D)
    np.testing.assert_allclose(mics[0], [1.0 - D / 2, 2.0 + D_X], atol=1e-12)  # left = channel 0
    np.testing.assert_allclose(mics[1], [1.0 + D / 2, 2.0 + D_X], atol=1e-12)
    np.testing.assert_allclose(mic_midpoint((1.0, 2.0, math.pi / 2), D_X), [1.0, 2.0 + D_X], atol=1e-12)


@given(poses, st.floats(0.05, math.pi - 0.05), st.floats(0.3, 10.0))
def test_a_source_on_the_left_gives_a_positive_tdoa(pose, beta, dist) -> None:
    assert exact_tdoa(pose, _source_at(pose, beta, dist), D_X, D) > 0
    assert exact_tdoa(pose, _source_at(pose, -beta, dist), D_X, D) < 0


@given(poses, angles, st.floats(0.2, 50.0))
def test_bearing_recovers_the_placed_angle_and_tdoa_is_bounded_by_a(pose, beta, dist) -> None:
    s = _source_at(pose, beta, dist)
    b = bearing(pose, s, D_X)
    assert math.isclose(math.cos(b), math.cos(beta), abs_tol=1e-9)
    assert math.isclose(math.sin(b), math.sin(beta), abs_tol=1e-9)
    assert abs(exact_tdoa(pose, s, D_X, D)) <= A * (1 + 1e-12)  # triangle inequality


@given(poses, angles, st.floats(0.2, 20.0))
def test_front_and_back_mirror_images_have_the_same_tdoa(pose, beta, dist) -> None:
    front = exact_tdoa(pose, _source_at(pose, beta, dist), D_X, D)
    back = exact_tdoa(pose, _source_at(pose, math.pi - beta, dist), D_X, D)
    assert math.isclose(front, back, rel_tol=1e-9, abs_tol=1e-15)


@given(poses, angles, st.floats(2 * D, 100.0))
def test_far_field_error_is_second_order_in_d_over_l(pose, beta, dist) -> None:
    # tau = 2h sin(beta) (1 - (h/l)^2 cos^2(beta)/2 + ...), h = d/2: the error is below A (h/l)^2
    exact = exact_tdoa(pose, _source_at(pose, beta, dist), D_X, D)
    assert abs(exact - far_field_tdoa(beta, D)) <= A * (D / 2 / dist) ** 2


def test_far_field_approaches_exact_monotonically() -> None:
    pose, beta = (0.0, 0.0, 0.3), 0.7
    dists = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
    errors = [abs(exact_tdoa(pose, _source_at(pose, beta, r), D_X, D) - far_field_tdoa(beta, D)) for r in dists]
    assert all(b < a / 3.5 for a, b in itertools.pairwise(errors))  # about /4 per doubling


def test_height_difference_shrinks_the_tdoa() -> None:
    pose, s = (0.0, 0.0, 0.0), _source_at((0.0, 0.0, 0.0), 0.8, 1.5)
    flat, high = exact_tdoa(pose, s, D_X, D), exact_tdoa(pose, s, D_X, D, dz=0.5)
    assert 0 < high < flat
    np.testing.assert_allclose(high, flat * 1.5 / math.hypot(1.5, 0.5), rtol=5e-3)


def test_vectorised_over_sources_and_poses() -> None:
    srcs = np.array([[1.0, 1.0], [2.0, -1.0], [-1.0, 0.5]])
    many = exact_tdoa((0.0, 0.0, 0.2), srcs, D_X, D)
    one = [exact_tdoa((0.0, 0.0, 0.2), s, D_X, D) for s in srcs]
    np.testing.assert_allclose(many, one)
    poses_ = np.array([[0.0, 0.0, 0.2], [1.0, 0.0, -1.0]])
    np.testing.assert_allclose(robot_to_room(poses_, [1.0, 0.0])[1], [1 + math.cos(-1.0), math.sin(-1.0)])


def _unicycle(pose: np.ndarray, u: float, omega: float, dt: float) -> np.ndarray:
    return pose + dt * np.array([u * math.cos(pose[2]), u * math.sin(pose[2]), omega])


@pytest.mark.parametrize("beta", [-1.2, -0.4, 0.0, 0.5, 1.3])
@pytest.mark.parametrize("dist", [1.5, 30.0])
def test_tdoa_jacobian_matches_finite_differences_of_the_exact_geometry(beta, dist) -> None:
    """J_tau (features.tdoa_jacobian, far field with l = the true range) against central differences
    of the exact near-field TDOA under unicycle motion; they agree up to the near-field terms."""
    pose = np.array([0.3, -0.2, 0.4])
    s = _source_at(tuple(pose), beta, dist)
    tau = float(exact_tdoa(pose, s, D_X, D))
    h = 1e-6
    fd = []
    for u, omega in ((1.0, 0.0), (0.0, 1.0)):
        ahead, behind = _unicycle(pose, u, omega, h), _unicycle(pose, u, omega, -h)
        fd.append((exact_tdoa(ahead, s, D_X, D) - exact_tdoa(behind, s, D_X, D)) / (2 * h))
    model = tdoa_jacobian(tau, A, dist, D_X)[0]
    tol = A * (3 * (D / dist) ** 2 + 1e-6)
    np.testing.assert_allclose(model, fd, atol=tol)
