"""Control laws: gains, pseudo-inverse, saturation, the task, and closed loops on the exact geometry.

The closed loops integrate a unicycle (exact arcs) and measure the TDOAs from the exact near-field
path differences to microphones at (D_x, +-d/2); the law only sees those measurements.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.records import TdoaTrack
from soundservo.model import RobotModel
from soundservo.stages.control import (
    AdaptiveGain,
    Inputs,
    Limits,
    PaperGain,
    Task,
    WhichL,
    control_law,
    integrate_error,
    pairs_from_track,
    pseudo_inverse,
    saturate,
    target_motion,
)
from soundservo.stages.features import FeatureError, TdoaFeature, nu_of

D, C, D_X = 0.31, 343.0, 0.1
A = D / C
J_R = RobotModel(d_x=D_X)  # the robot carrying the pair: its J_r and D_x
LIMITS = Limits()


# --- exact geometry --------------------------------------------------------------------------------


def exact_tau(pose: np.ndarray, source: np.ndarray, d_x: float = D_X) -> float:
    """Near-field TDOA (s) = (|S - M_right| - |S - M_left|) / c, microphones at (d_x, +-d/2)."""
    x, y, th = pose
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    left = np.array([x, y]) + rot @ np.array([d_x, D / 2])
    right = np.array([x, y]) + rot @ np.array([d_x, -D / 2])
    return float((np.linalg.norm(source - right) - np.linalg.norm(source - left)) / C)


def fd_jacobian(pose: np.ndarray, source: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(dtau/du, dtau/domega) of the exact geometry by central differences."""
    th = pose[2]

    def slope(v: np.ndarray) -> float:
        return (exact_tau(pose + eps * v, source) - exact_tau(pose - eps * v, source)) / (2 * eps)

    return np.array([slope(np.array([math.cos(th), math.sin(th), 0.0])), slope(np.array([0.0, 0.0, 1.0]))])


def bearing(pose: np.ndarray, source: np.ndarray) -> float:
    """Bearing of the source from M (rad, CCW from the robot's forward axis, in (-pi, pi])."""
    x, y, th = pose
    mx, my = x + D_X * math.cos(th), y + D_X * math.sin(th)
    ang = math.atan2(source[1] - my, source[0] - mx) - th
    return math.atan2(math.sin(ang), math.cos(ang))


def unicycle(pose: np.ndarray, u: float, omega: float, dt: float) -> np.ndarray:
    """Exact integration of the unicycle over dt (s) at constant (u, omega)."""
    x, y, th = pose
    if abs(omega) < 1e-12:
        return np.array([x + u * dt * math.cos(th), y + u * dt * math.sin(th), th])
    th1 = th + omega * dt
    r = u / omega
    return np.array([x + r * (math.sin(th1) - math.sin(th)), y - r * (math.cos(th1) - math.cos(th)), th1])


def features(pose: np.ndarray, sources: list[np.ndarray], goals: list[float], l_hat: float = 1.0):
    taus = [exact_tau(pose, s) for s in sources]
    return tuple((TdoaFeature.clipped(t, A, l_hat), TdoaFeature(g, A, l_hat)) for t, g in zip(taus, goals, strict=True))


def simulate(pose, sources, goals, *, seconds, dt=0.02, motion=None, feedforward=False, l_hat=1.0, **task_options):
    """Closed loop; `motion(t)` optionally moves the sources. Returns final pose, error history.
    feedforward: feed the sources' own TDOA rate forward, here exact (finite differences of the
    geometry with the robot held still), standing for a perfect tracker."""
    pose = np.asarray(pose, dtype=float)
    integral, errors = None, []
    for n in range(round(seconds / dt)):
        if motion is not None:
            sources = motion(n * dt)
        task = Task(features(pose, sources, goals, l_hat), **task_options)
        ff = None
        if feedforward and motion is not None:
            ahead = motion(n * dt + 1e-4)
            ff = [(exact_tau(pose, s1) - exact_tau(pose, s0)) / 1e-4 for s0, s1 in zip(sources, ahead, strict=True)]
        step = task.step(J_R, integral=integral, feedforward=ff)
        integral = task.integrate(integral, step, dt)
        errors.append(step.error)
        pose = unicycle(pose, *step.command, dt)
    return pose, np.array(errors)


# --- gains -----------------------------------------------------------------------------------------


def test_adaptive_gain_values_and_slope_at_zero() -> None:
    g = AdaptiveGain(at_zero=4.0, at_infinity=0.5, slope_at_zero=30.0)
    assert g(0.0) == pytest.approx(4.0)
    assert g(1e3) == pytest.approx(0.5)
    h = 1e-7
    assert (g(h) - g(0.0)) / h == pytest.approx(-30.0, rel=1e-4)  # ViSP: slope_at_zero = -dlambda/dx


def test_constant_gain_is_constant() -> None:
    g = AdaptiveGain.constant(0.7)
    assert [g(x) for x in (0.0, 1e-4, 1.0, 1e9)] == [0.7] * 4


@given(st.floats(0.0, 0.01))
def test_paper_gain_is_five_exp_minus_4000x_and_an_adaptive_gain(x: float) -> None:
    assert PaperGain()(x) == pytest.approx(5.0 * math.exp(-4000.0 * x), rel=1e-12)
    assert PaperGain().as_adaptive()(x) == pytest.approx(PaperGain()(x), rel=1e-9, abs=1e-300)


def test_paper_gain_parameters_and_slope() -> None:
    g = PaperGain(scale=2.0, rate=100.0)
    assert g(0.0) == 2.0 and g(0.01) == pytest.approx(2.0 / math.e)
    assert (PaperGain()(1e-9) - PaperGain()(0.0)) / 1e-9 == pytest.approx(-20000.0, rel=1e-4)


@pytest.mark.parametrize(
    "make",
    [
        lambda: AdaptiveGain(0.0, 0.0),
        lambda: AdaptiveGain(1.0, -1.0, 1.0),
        lambda: AdaptiveGain(1.0, 2.0, 3.0),
        lambda: AdaptiveGain(1.0, 1.0, 2.0),
        lambda: PaperGain(scale=0.0),
        lambda: PaperGain(rate=math.nan),
    ],
)
def test_bad_gains_are_refused(make) -> None:
    with pytest.raises(ValueError):
        make()


def test_gain_refuses_negative_or_nan_norm() -> None:
    for x in (-1.0, math.nan):
        with pytest.raises(ValueError):
            PaperGain()(x)


# --- pseudo-inverse --------------------------------------------------------------------------------


@settings(max_examples=200)
@given(
    k=st.integers(1, 4),
    m=st.integers(1, 2),
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([1.0, 1e-3, 1e-5]),
)
def test_pseudo_inverse_matches_numpy(k: int, m: int, seed: int, scale: float) -> None:
    J = np.random.default_rng(seed).normal(size=(k, m)) * scale
    J_pinv, rank = pseudo_inverse(J)
    assert rank == np.linalg.matrix_rank(J)
    assert np.allclose(J_pinv, np.linalg.pinv(J), rtol=1e-8, atol=1e-10 / scale)


def test_one_source_pseudo_inverse_is_j_transpose_over_jjt() -> None:
    """SPEC 5: J^+ = J^T (J J^T)^-1 of the 1 x 2 row of eq. 12 (not the printed eqs. 13-14)."""
    tau, l_hat = 0.3 * A, 1.0
    nu = nu_of(tau, A)[()]
    row = np.array([tau * nu / (A * l_hat), -nu * (1 + D_X * nu / (A * l_hat))])
    expected = row / (row @ row)
    J_pinv, rank = pseudo_inverse(row[None, :])
    assert rank == 1
    assert np.allclose(J_pinv[:, 0], expected, rtol=1e-12)
    assert np.allclose(J_pinv, np.linalg.pinv(row[None, :]), rtol=1e-10)


def test_pseudo_inverse_of_singular_matrices_is_bounded() -> None:
    zero, rank = pseudo_inverse(np.zeros((1, 2)))
    assert rank == 0 and np.array_equal(zero, np.zeros((2, 1)))
    twins = np.array([[1e-4, -9e-4], [1e-4, -9e-4]])  # the same source twice: rank 1
    J_pinv, rank = pseudo_inverse(twins)
    assert rank == 1 and np.allclose(J_pinv, np.linalg.pinv(twins), rtol=1e-9)


# --- saturation ------------------------------------------------------------------------------------

speeds = st.floats(-1e6, 1e6, allow_subnormal=False)


@given(u=speeds, omega=speeds, max_u=st.floats(0.01, 2.0), max_omega=st.floats(0.01, 5.0))
def test_saturation_keeps_direction_and_bounds(u: float, omega: float, max_u: float, max_omega: float) -> None:
    limits = Limits(max_u, max_omega)
    (su, somega), saturated = saturate((u, omega), limits)
    assert abs(su) <= max_u and abs(somega) <= max_omega
    assert math.copysign(1, su) == math.copysign(1, u) or su == 0.0
    assert math.copysign(1, somega) == math.copysign(1, omega) or somega == 0.0
    # Same direction: the 2D cross product vanishes (relative to the sizes involved).
    assert abs(su * omega - somega * u) <= 1e-9 * (abs(u) + abs(omega)) * (max_u + max_omega)
    if abs(u) <= max_u and abs(omega) <= max_omega:
        assert (su, somega) == (u, omega) and not saturated
    else:
        assert saturated and (math.isclose(abs(su), max_u) or math.isclose(abs(somega), max_omega))


def test_saturation_refuses_non_finite() -> None:
    with pytest.raises(ValueError):
        saturate((math.nan, 0.0), LIMITS)


# --- the law ---------------------------------------------------------------------------------------


def one(tau: float, goal: float = 0.0, l_hat: float = 1.0) -> tuple[tuple[TdoaFeature, TdoaFeature], ...]:
    return ((TdoaFeature(tau, A, l_hat), TdoaFeature(goal, A, l_hat)),)


@pytest.mark.parametrize("tau", [-0.9 * A, -0.3 * A, 0.1 * A, 0.6 * A])
@pytest.mark.parametrize("goal", [-0.5 * A, 0.0, 0.4 * A])
def test_omega_only_law_is_paper_eq_11(tau: float, goal: float) -> None:
    l_hat = 1.3
    step = Task(one(tau, goal, l_hat), limits=None).step(J_R)
    nu = nu_of(tau, A)[()]
    lam = PaperGain()(abs(tau - goal))
    # Eq. 11 in our signs: omega = lambda e / (nu (1 + D_x nu / (A l_hat))).
    expected = lam * (tau - goal) / (nu * (1 + D_X * nu / (A * l_hat)))
    assert step.inputs is Inputs.OMEGA and step.command[0] == 0.0
    assert step.command[1] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("inputs", list(Inputs))
def test_source_on_the_left_turns_left(inputs: Inputs) -> None:
    for tau in (0.05 * A, 0.5 * A, 0.99 * A, A):
        step = Task(one(tau), inputs=inputs).step(J_R)
        assert step.command[1] > 0.0
        mirrored = Task(one(-tau), inputs=inputs).step(J_R)
        assert mirrored.command[1] == pytest.approx(-step.command[1])


def test_on_the_axis_the_robot_turns_toward_the_source_at_the_bounded_rate() -> None:
    """nu = 0: L = 0, J^+ would be 0; the task turns at max_omega toward the side of the source."""
    for tau, sign in ((A, 1.0), (-A, -1.0)):
        step = Task(one(tau)).step(J_R)
        assert step.singular and step.saturated
        assert step.command == (0.0, sign * LIMITS.max_omega)
    raw = control_law(np.zeros((1, 3)), [A], J_R.jacobian, PaperGain())  # the bare law: bounded, no motion
    assert raw.rank == 0 and raw.command == (0.0, 0.0)


def stacked(k: int) -> tuple[tuple[TdoaFeature, TdoaFeature], ...]:
    taus = [0.55 * A, -0.2 * A, 0.1 * A][:k]
    goals = [0.64 * A, -0.64 * A, 0.0][:k]
    ranges = [1.0, 2.0, 1.5][:k]
    return tuple((TdoaFeature(t, A, r), TdoaFeature(g, A, r)) for t, g, r in zip(taus, goals, ranges, strict=True))


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("use_l", list(WhichL))
@pytest.mark.parametrize("inputs", list(Inputs))
def test_task_step_equals_control_law_on_stacked_inputs(k: int, use_l: WhichL, inputs: Inputs) -> None:
    pairs = stacked(k)
    task = Task(pairs, gain=AdaptiveGain(3.0, 0.3, 5000.0), use_l=use_l, inputs=inputs)
    cur = np.vstack([c.interaction() for c, _ in pairs])
    goal = np.vstack([g.interaction() for _, g in pairs])
    L = {WhichL.CURRENT: cur, WhichL.GOAL: goal, WhichL.MEAN: (cur + goal) / 2}[use_l]
    e = np.array([c.tau - g.tau for c, g in pairs])
    got = task.step(J_R)
    want = control_law(L, e, J_R.jacobian, task.gain, inputs=inputs, limits=LIMITS)
    assert np.allclose(got.L, L, rtol=1e-14) and np.array_equal(got.error, want.error)
    assert got.command == pytest.approx(want.command, rel=1e-12)
    # ... and control_law is -lambda pinv(J) e, computed here with numpy alone.
    J = (L @ J_R.jacobian)[:, inputs.columns]
    qdot = -task.gain(np.max(np.abs(e))) * np.linalg.pinv(J) @ e
    raw = (0.0, qdot[0]) if inputs is Inputs.OMEGA else tuple(qdot)
    assert got.raw_command == pytest.approx(raw, rel=1e-9)


def test_task_error_is_the_features_errors_stacked() -> None:
    pairs = stacked(3)
    task = Task(pairs)
    assert np.array_equal(task.error(), np.concatenate([c.error(g) for c, g in pairs]))
    assert np.array_equal(task.step(J_R).error, task.error())


def test_default_l_is_the_current_one_and_inputs_follow_the_paper() -> None:
    assert Task(one(0.3 * A)).use_l is WhichL.CURRENT
    assert Task(one(0.3 * A)).mode is Inputs.OMEGA
    assert Task(stacked(2)).mode is Inputs.U_OMEGA


@pytest.mark.parametrize(
    ("k", "inputs"), [(1, Inputs.OMEGA), (1, Inputs.U_OMEGA), (2, Inputs.U_OMEGA), (3, Inputs.U_OMEGA)]
)
def test_jacobian_of_each_mode_matches_the_exact_geometry(k: int, inputs: Inputs) -> None:
    """The law's J (k x 1 or k x 2) against finite differences, l_hat = the true ranges."""
    pose = np.array([0.2, -0.1, 0.3])
    sources = [np.array([2.5, 1.8]), np.array([3.0, -0.9]), np.array([1.9, 0.4])][:k]
    mid = (pose[0] + D_X * math.cos(pose[2]), pose[1] + D_X * math.sin(pose[2]))
    ranges = [math.dist(s, mid) for s in sources]
    pairs = tuple(
        (TdoaFeature(exact_tau(pose, s), A, r), TdoaFeature(0.0, A, r)) for s, r in zip(sources, ranges, strict=True)
    )
    step = Task(pairs, inputs=inputs).step(J_R)
    truth = np.vstack([fd_jacobian(pose, s) for s in sources])[:, inputs.columns]
    tolerance = (D / min(ranges)) ** 2 / 4 * np.array([A / min(ranges), A])[inputs.columns]
    assert step.J.shape == truth.shape
    assert np.all(np.abs(step.J - truth) <= tolerance)


def test_three_sources_command_decreases_the_error_norm() -> None:
    """k >= 3 is least squares: J J^+ is a projector, so d||e||^2/dt = -2 lambda e^T J J^+ e <= 0."""
    pose = np.array([0.0, 0.0, 0.2])
    sources = [np.array([2.0, 1.5]), np.array([2.5, -1.0]), np.array([-0.5, 2.0])]
    goals = [0.5 * A, -0.5 * A, 0.8 * A]
    ranges = [math.dist(s, (D_X * math.cos(0.2), D_X * math.sin(0.2))) for s in sources]
    pairs = tuple(
        (TdoaFeature(exact_tau(pose, s), A, r), TdoaFeature(g, A, r))
        for s, g, r in zip(sources, goals, ranges, strict=True)
    )
    step = Task(pairs, limits=None).step(J_R)
    assert step.rank == 2
    e_dot = np.vstack([fd_jacobian(pose, s) for s in sources]) @ np.array(step.command)
    assert step.error @ e_dot < 0.0


# --- singular and extreme inputs -------------------------------------------------------------------


@settings(max_examples=300)
@given(
    tau=st.floats(-1.0, 1.0),
    goal=st.floats(-1.0, 1.0),
    l_hat=st.floats(1e-9, 5.0, exclude_min=True),
    d_x=st.floats(-0.5, 0.5),
    inputs=st.sampled_from(list(Inputs)),
    use_l=st.sampled_from(list(WhichL)),
    limited=st.booleans(),
)
def test_singular_inputs_never_give_nan_or_inf(tau, goal, l_hat, d_x, inputs, use_l, limited) -> None:
    task = Task(one(tau * A, goal * A, l_hat), inputs=inputs, use_l=use_l, limits=LIMITS if limited else None)
    step = task.step(RobotModel(d_x=d_x))
    assert all(math.isfinite(c) for c in step.command + step.raw_command)
    assert np.all(np.isfinite(step.J)) and math.isfinite(step.lam)
    if limited:
        assert abs(step.command[0]) <= LIMITS.max_u and abs(step.command[1]) <= LIMITS.max_omega
    if abs(step.error[0]) > 1e-9 * A and inputs is Inputs.OMEGA:  # never stuck; toward the source's side
        assert step.command[1] != 0.0
        assert math.copysign(1, step.command[1]) == math.copysign(1, step.error[0])


def test_small_l_hat_with_pair_behind_the_axle_is_guarded() -> None:
    """D_x < 0: 1 + D_x nu / (A l_hat) vanishes at l_hat = -D_x nu / A (paper: l_hat <= D_x nu / A)."""
    J_back = RobotModel(d_x=-0.2)
    tau = 0.1 * A
    l_singular = 0.2 * nu_of(tau, A)[()] / A
    step = Task(one(tau, 0.0, l_singular), limits=None).step(J_back)
    assert step.singular and math.isfinite(step.command[1]) and step.command[1] > 0.0
    assert Task(one(tau, 0.0, 1.0)).step(J_back).singular is False


@given(st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=4))
def test_stacked_singular_inputs_stay_finite(taus: list[float]) -> None:
    pairs = tuple((TdoaFeature(t * A, A), TdoaFeature(0.0, A)) for t in taus)
    step = Task(pairs).step(J_R)
    assert all(math.isfinite(c) for c in step.command)


# --- closed loops on the exact geometry ------------------------------------------------------------


def test_one_source_omega_only_converges() -> None:
    source = np.array([D_X + 1.5 * math.cos(1.1), 1.5 * math.sin(1.1)])  # 63 deg left, 1.5 m (experiment a)
    pose, errors = simulate([0.0, 0.0, 0.0], [source], [0.0], seconds=8.0)
    assert abs(errors[-1, 0]) < 1e-3 * A
    assert abs(bearing(pose, source)) < math.radians(0.1)
    assert np.allclose(pose[:2], 0.0)  # omega only: the axle never moves


def test_one_source_u_omega_converges() -> None:
    source = np.array([1.0, -1.2])
    _, errors = simulate([0.0, 0.0, 0.4], [source], [0.3 * A], seconds=10.0, inputs=Inputs.U_OMEGA)
    assert abs(errors[-1, 0]) < 1e-3 * A
    assert abs(errors[0, 0]) > 0.5 * A


def test_two_sources_reach_the_circle_of_experiment_b() -> None:
    """tau1* = -tau2* with alpha1 = 50 deg (beta1 = 40 deg) from about 3 m, l_hat = 1 m (paper)."""
    s1, s2 = np.array([0.0, 0.5]), np.array([0.0, -0.5])
    goal = A * math.cos(math.radians(50.0))
    pose, errors = simulate([-3.0, 0.4, 0.1], [s1, s2], [goal, -goal], seconds=20.0)
    assert np.max(np.abs(errors[0])) > 0.4 * A
    assert np.max(np.abs(errors[-1])) < 2e-3 * A
    # The goal is in TDOA; at the final range (about 0.75 m) the near field moves the true bearings
    # of that TDOA by about 1 deg from the far-field 40 deg (d^2 / l^2 effect).
    assert math.degrees(bearing(pose, s1)) == pytest.approx(40.0, abs=1.5)
    assert math.degrees(bearing(pose, s2)) == pytest.approx(-40.0, abs=1.5)


@pytest.mark.parametrize("beta0", [170.0, 179.0, -150.0])
def test_source_behind_the_robot_ends_in_front(beta0: float) -> None:
    """Front/back ambiguity: the rear equilibrium of tau* = 0 is unstable; the robot turns to face it."""
    b = math.radians(beta0)
    source = np.array([D_X + 1.5 * math.cos(b), 1.5 * math.sin(b)])
    pose, errors = simulate([0.0, 0.0, 0.0], [source], [0.0], seconds=15.0)
    assert abs(bearing(pose, source)) < math.radians(0.5)  # facing it, not backing onto it
    assert abs(errors[-1, 0]) < 1e-3 * A


def test_integral_term_cuts_the_lag_behind_a_moving_source() -> None:
    """A source circling at 0.2 rad/s: P lags by lambda-limited error; PI removes the ramp lag."""

    def circling(t: float) -> list[np.ndarray]:
        ang = 0.3 + 0.2 * t
        return [np.array([1.5 * math.cos(ang), 1.5 * math.sin(ang)])]

    start = circling(0.0)
    _, p_only = simulate([0.0, 0.0, 0.0], start, [0.0], seconds=20.0, motion=circling)
    _, with_i = simulate([0.0, 0.0, 0.0], start, [0.0], seconds=20.0, motion=circling, integral_gain=4.0)
    lag_p, lag_pi = np.max(np.abs(p_only[-100:])), np.max(np.abs(with_i[-100:]))
    assert lag_p > 0.02 * A
    assert lag_pi < lag_p / 10


def _circling_at(rate: float, stop: float = math.inf):
    def motion(t: float) -> list[np.ndarray]:
        ang = 0.3 + rate * min(t, stop)
        return [np.array([D_X + 1.5 * math.cos(ang), 1.5 * math.sin(ang)])]

    return motion


def test_the_moving_target_term_cancels_the_lag_of_the_regulator() -> None:
    """A source circling at 0.35 rad/s (20 deg/s): the regulator lags > 5 deg, with -J^+ de/dt it is gone."""
    motion = _circling_at(0.35)
    start = motion(0.0)
    pose_p, _ = simulate([0.0, 0.0, 0.0], start, [0.0], seconds=15.0, motion=motion)
    pose_f, _ = simulate([0.0, 0.0, 0.0], start, [0.0], seconds=15.0, motion=motion, feedforward=True)
    end = motion(15.0)[0]  # where the source is when the robot reaches its final pose
    assert math.degrees(bearing(pose_p, end)) > 5.0
    assert abs(math.degrees(bearing(pose_f, end))) < 0.2


@pytest.mark.parametrize("l_hat", [0.5, 4.5])  # 1/3 and 3 times the true 1.5 m
def test_the_moving_target_term_with_a_wrong_l_hat_still_converges(l_hat: float) -> None:
    motion = _circling_at(0.3, stop=8.0)
    pose, errors = simulate([0.0, 0.0, 0.0], motion(0.0), [0.0], seconds=14.0, motion=motion, feedforward=True,
                            l_hat=l_hat)  # fmt: skip
    assert abs(errors[-1, 0]) < 1e-3 * A
    assert abs(bearing(pose, motion(14.0)[0])) < math.radians(0.1)


def test_control_law_feedforward_is_minus_pinv_of_the_rate() -> None:
    """qdot = -J^+ (lambda e + de/dt_hat), computed here with numpy alone; zero feedforward = off."""
    pairs = stacked(2)
    task = Task(pairs, limits=None)
    ff = np.array([1e-4, -2e-4])
    got = task.step(J_R, feedforward=ff)
    J = (got.L @ J_R.jacobian)[:, Inputs.U_OMEGA.columns]
    want = -np.linalg.pinv(J) @ (got.lam * got.error + ff)
    assert got.raw_command == pytest.approx(tuple(want), rel=1e-9)
    assert got.feedforward.tolist() == ff.tolist()
    assert task.step(J_R, feedforward=[0.0, 0.0]).command == task.step(J_R).command


@given(
    rate=st.floats(-1e-3, 1e-3),
    sigma=st.one_of(st.floats(0.0, 1e-3), st.just(math.nan), st.just(math.inf)),
    predicted=st.floats(0.0, 2.0),
    error=st.floats(-A, A),
)
def test_target_motion_is_bounded_and_faded(rate: float, sigma: float, predicted: float, error: float) -> None:
    kw = {"limit": 4e-4, "sigma_ref": 1.5e-4, "hold": 0.5}
    ff = target_motion([rate], [sigma], [predicted], **kw, error=[error], ahead=3e-5)[0]
    assert abs(ff) <= 4e-4 and abs(ff) <= abs(rate) and ff * rate >= 0.0  # bounded, never reversed
    if predicted >= 0.5 or sigma >= 3e-4 or (error * rate < 0 and abs(error) >= 3e-5):
        assert ff == 0.0  # long predicted, too uncertain, or ahead of the source: nothing
    if predicted == 0.0 and (math.isnan(sigma) or sigma <= 1.5e-4) and error * rate >= 0:
        assert ff == pytest.approx(float(np.clip(rate, -4e-4, 4e-4)))  # measured and certain: all of it
    assert target_motion([rate], [sigma], [predicted], **kw)[0] == pytest.approx(  # fades are independent
        target_motion([rate], [sigma], [predicted], **kw, error=[0.0], ahead=3e-5)[0]
    )


def test_target_motion_shrinks_a_rate_within_its_noise() -> None:
    kw = {"limit": 1.0, "sigma_ref": 1.0, "hold": 0.5, "shrink": True}
    rates, sigma = np.array([0.0, 1e-5, 1e-4, 3e-4, -3e-4]), np.full(5, 1e-4)
    got = target_motion(rates, sigma, np.zeros(5), **kw)
    assert got.tolist() == pytest.approx((rates**3 / (rates**2 + sigma**2)).tolist(), rel=1e-12)
    assert got[1] == pytest.approx(1e-5 / 101) and got[2] == pytest.approx(5e-5) and got[4] == -got[3]
    assert target_motion([2e-4], [math.nan], [0.0], **kw).tolist() == [2e-4]  # sigma unknown: kept


@given(
    rate=st.floats(-1e-3, 1e-3),
    sigma=st.floats(1e-6, 3e-4),
    gain=st.floats(0.0, 1.0),
    z=st.floats(0.1, 3.0),
)
def test_target_motion_gain_and_dead_zone(rate: float, sigma: float, gain: float, z: float) -> None:
    kw = {"limit": 1.0, "sigma_ref": 1.0, "hold": 0.5}  # no other fade acts
    got = target_motion([rate], [sigma], [0.0], **kw, gain=gain, significance=z)[0]
    # independent computation: none below z sigma, a linear ramp to whole at 2 z sigma, times k
    ratio = abs(rate) / (z * sigma)
    expected = gain * rate * (0.0 if ratio <= 1.0 else min(ratio - 1.0, 1.0))
    assert got == pytest.approx(expected, rel=1e-9, abs=1e-18)
    assert got * rate >= 0.0 and abs(got) <= abs(rate)  # never reversed, never more than the rate
    assert target_motion([rate], [sigma], [0.0], **kw, gain=gain)[0] == pytest.approx(gain * rate)
    assert target_motion([rate], [math.nan], [0.0], **kw, significance=z)[0] == rate  # sigma unknown: kept


def test_integral_is_off_by_default_and_antiwindup_freezes_it() -> None:
    task = Task(one(0.5 * A))
    plain = task.step(J_R)
    assert task.step(J_R, integral=[1.0]).command == plain.command  # ignored when off
    assert plain.integral.tolist() == [0.0]
    unsaturated = Task(one(0.01 * A), integral_gain=1.0)
    s = unsaturated.step(J_R, integral=[0.0])
    assert not s.saturated
    assert unsaturated.integrate([0.0], s, 0.1).tolist() == pytest.approx([0.001 * A])
    saturated = Task(one(A), integral_gain=1.0).step(J_R)
    assert saturated.saturated
    assert integrate_error([2e-4], saturated, 0.1, limit=1e-3).tolist() == [2e-4]
    assert integrate_error([9.9e-4], s, 10.0, limit=1e-3).tolist() == [1e-3]


# --- building from a track -------------------------------------------------------------------------


def test_pairs_from_track_clips_and_checks() -> None:
    track = TdoaTrack(stamp=1, tdoa=[1.0001 * A, -0.2 * A], measured=[True, False], desired=[0.5 * A, -0.5 * A])
    pairs = pairs_from_track(track, A, [1.0, 2.0])
    assert pairs[0][0].tau == A and pairs[1][0].l_hat == 2.0
    assert Task(pairs).error().tolist() == pytest.approx([0.5 * A, 0.3 * A])
    no_goal = TdoaTrack(stamp=1, tdoa=[0.0], measured=[True], desired=[math.nan])
    with pytest.raises(FeatureError):
        pairs_from_track(no_goal, A)


def test_task_refuses_bad_pairs() -> None:
    with pytest.raises(FeatureError):
        Task(())
    with pytest.raises(FeatureError):
        Task(((TdoaFeature(0.0, A), TdoaFeature(0.0, 2 * A)),))
