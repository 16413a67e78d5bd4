"""Metrics on tiny synthetic logs whose answers are worked out by hand in each test."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.analysis.follower import follower_gap
from soundservo.analysis.metrics import (
    METRICS,
    Thresholds,
    compute_metrics,
    flatten_parameters,
    load_log,
    load_messages,
)
from soundservo.analysis.metrics import _converged_at as converged_at
from soundservo.log.records import CmdVel, Message, Odometry, Pose2D, PoseArray2D, TdoaPeaks, TdoaTrack
from soundservo.log.writer import LogWriter

A = 0.31 / 343
US = 1e-6
S = 1_000_000_000  # ns per s


def peaks(t: int, taus: list[float]) -> Message:
    return Message("/tdoa/peaks", t, TdoaPeaks(t, taus, np.linspace(1, 0.5, len(taus)), A, 1e-3))


def track(t: int, taus, measured, desired) -> Message:
    return Message("/track", t, TdoaTrack(t, taus, measured, desired))


def truth(t: int, taus) -> Message:
    return Message("/sim/truth/tdoa", t, TdoaTrack(t, taus, [True] * len(taus), [np.nan] * len(taus)))


def deg(tau: float) -> float:
    return math.degrees(math.asin(tau / A))


def test_perception_counts():
    msgs = [peaks(i * S, [1e-4] * n) for i, n in enumerate([2, 0, 3, 1])]
    flags = [[True, True], [False, True], [False, False], [True, True]]
    msgs += [track(i * S, [0.0, 1e-4], f, [0.0, 0.0]) for i, f in enumerate(flags)]
    m = compute_metrics(load_messages(msgs))
    assert m.values["windows"] == 4
    assert m.values["peaks_per_window"] == 1.5  # (2 + 0 + 3 + 1) / 4
    assert m.values["measured_fraction"] == 0.75  # one window of four is empty
    assert m.values["predicted_fraction"] == 3 / 8  # three predicted entries of eight
    assert m.values["duration_s"] == 3.0


def test_sound_fraction_counts_the_windows_whose_presence_reaches_the_threshold():
    """sound_fraction: windows whose TdoaPeaks.presence >= PRESENCE_THRESHOLD; empty, with its reason,
    for a log written before the field (presence NaN)."""
    from soundservo.stages.confidence import PRESENCE_THRESHOLD as T

    values = [0.0, T - 1e-9, T, 0.99]
    rec = [TdoaPeaks(i * S, [1e-4], [0.8], A, 1e-3, 0.5, p) for i, p in enumerate(values)]
    msgs = [Message("/tdoa/peaks", r.stamp, r) for r in rec]
    assert compute_metrics(load_messages(msgs)).values["sound_fraction"] == 0.5
    old = compute_metrics(load_messages([peaks(i * S, [1e-4]) for i in range(3)]))  # presence NaN
    assert old.values.get("sound_fraction") is None and "before" in old.reasons["sound_fraction"]


def test_best_peak_errors_against_the_nearest_source():
    src = [-300 * US, 200 * US]
    # best peaks off by 10, -20, 30 and 100 us from the nearest source (the later peaks do not count)
    best = [-290 * US, 180 * US, -330 * US, 300 * US]
    msgs = [truth(0, src), truth(10 * S, src)]
    msgs += [peaks((i + 1) * S, [b, 0.0]) for i, b in enumerate(best)]
    msgs.append(peaks(20 * S, [0.0]))  # after the truth ends: not interpolated, not counted
    m = compute_metrics(load_messages(msgs)).values
    assert m["best_peak_median_us"] == pytest.approx(25.0)  # |errors| 10 20 30 100
    assert m["best_peak_rms_us"] == pytest.approx(math.sqrt((100 + 400 + 900 + 10000) / 4))
    assert m["best_peak_p95_us"] == pytest.approx(30 + 0.85 * 70)  # linear: index 0.95 * 3 = 2.85
    assert m["best_peak_outlier_rate"] == 0.25  # only 100 us > 62.5 us
    d = sorted(abs(deg(b) - deg(s)) for b, s in zip(best, [src[0], src[1], src[0], src[1]], strict=True))
    assert m["best_peak_median_deg"] == pytest.approx((d[1] + d[2]) / 2)
    assert m["best_peak_rms_deg"] == pytest.approx(math.sqrt(sum(x * x for x in d) / 4))


def test_track_errors_use_interpolated_truth_and_label_order():
    # truth moves linearly from 0 to 400 us over 4 s: at t = 1 s it is 100 us
    msgs = [truth(0, [0.0, -500 * US]), truth(4 * S, [400 * US, -500 * US])]
    msgs.append(track(1 * S, [110 * US, -500 * US], [True, True], [0.0, 0.0]))
    msgs.append(track(3 * S, [300 * US, -430 * US], [True, False], [0.0, 0.0]))
    m = compute_metrics(load_messages(msgs)).values
    # errors: +10, 0, 0, +70 us
    assert m["track_median_us"] == pytest.approx(5.0)
    assert m["track_rms_us"] == pytest.approx(math.sqrt((100 + 4900) / 4))
    assert m["track_outlier_rate"] == 0.25
    assert m["label_swaps"] == 0 and m["swapped_fraction"] == 0.0


def test_label_swaps_count_changes_of_assignment():
    src = [-300 * US, 300 * US]
    est = [  # per window: the two labels
        [-305 * US, 290 * US],  # identity
        [-300 * US, 300 * US],  # identity
        [295 * US, -310 * US],  # swapped: 1st change
        [300 * US, -300 * US],  # swapped
        [0.0, 0.0],  # both labels on no source: decides nothing
        [-300 * US, 300 * US],  # identity again: 2nd change
    ]
    msgs = [truth(i * S, src) for i in range(len(est))]
    msgs += [track(i * S, e, [True, True], [0.0, 0.0]) for i, e in enumerate(est)]
    m = compute_metrics(load_messages(msgs)).values
    assert m["label_swaps"] == 2
    assert m["swapped_fraction"] == 2 / 5  # five deciding windows, two swapped


def test_labels_of_sources_too_close_decide_nothing():
    src = [0.0, 100 * US]  # 100 us apart < 2 * 62.5 us
    msgs = [truth(0, src), track(0, [100 * US, 0.0], [True, True], [0.0, 0.0])]
    m = compute_metrics(load_messages(msgs))
    assert m.values["label_swaps"] == 0
    assert m.values["swapped_fraction"] is None and "told apart" in m.reasons["swapped_fraction"]


@given(st.lists(st.booleans(), min_size=1, max_size=40), st.floats(-30e-6, 30e-6))
@settings(max_examples=60, deadline=None)
def test_label_swaps_match_a_count_of_state_changes(states, noise):
    """Brute force: a random sequence of swapped / not swapped windows, counted directly."""
    src = np.array([-400 * US, 250 * US])
    msgs = []
    for i, swapped in enumerate(states):
        est = src[::-1] if swapped else src
        msgs += [truth(i * S, src), track(i * S, est + noise, [True, True], [0.0, 0.0])]
    m = compute_metrics(load_messages(msgs)).values
    changes = sum(a != b for a, b in zip([False, *states], states, strict=False))
    assert m["label_swaps"] == changes
    assert m["swapped_fraction"] == pytest.approx(sum(states) / len(states))


def _bearing_log(errors_deg: list[float], step_s: float = 0.1, *, desired: float = 0.0) -> list[Message]:
    """One source whose true TDOA makes the given bearing errors; control starts with /track at 0.05 s."""
    msgs = [track(S // 20, [desired], [True], [desired]), Message("/cmd_vel", 0, CmdVel(0.0, 0.0))]
    for i, e in enumerate(errors_deg):
        t = round((i + 1) * step_s * S)
        tau = A * math.sin(math.radians(e + deg(desired)))
        msgs.append(truth(t, [tau]))
    return msgs


def test_convergence_needs_the_error_held_for_one_second():
    # samples at 0.1 s ... : 30 20 10 4 3 6 | 4 x 11 (1.0 s from the first to the last)
    errors = [30, 20, 10, 4, 3, 6] + [4] * 11
    m = compute_metrics(load_messages(_bearing_log(errors)))
    # the first run under 5 deg (4, 3) is broken by the 6; the next starts at sample 7 (t = 0.7 s)
    assert m.values["converge_time_s"] == pytest.approx(0.7 - 0.05)
    assert m.values["steady_error_deg"] == pytest.approx(4.0)
    assert m.values["final_error_deg"] == pytest.approx(4.0)
    assert m.bearing is not None and not m.bearing.geometric


def test_no_convergence_when_the_run_is_too_short():
    m = compute_metrics(load_messages(_bearing_log([30, 4, 4, 4, 4, 4])))  # 0.4 s under 5 deg
    assert m.values["converge_time_s"] is None
    assert "did not converge" in m.reasons["converge_time_s"]
    assert m.values["final_error_deg"] == pytest.approx(4.0)


def test_bearing_error_of_a_nonzero_desired_tdoa_is_a_difference_of_angles():
    m = compute_metrics(load_messages(_bearing_log([-12.0] * 15, desired=300 * US)))
    assert m.values["final_error_deg"] == pytest.approx(12.0)


@given(st.lists(st.floats(0, 10), min_size=1, max_size=40), st.floats(0.05, 0.5))
@settings(max_examples=100, deadline=None)
def test_convergence_time_matches_brute_force(errors, step):
    t = np.round(np.arange(1, len(errors) + 1) * step * S).astype(np.int64)
    e = np.array(errors)
    th = Thresholds()
    expected = None
    for i in range(len(e)):  # the first sample from which the error stays under 5 deg for 1 s
        later = np.nonzero(t >= t[i] + th.hold_s * S)[0]
        if later.size and (e[i : later[0] + 1] < th.converge_deg).all():
            expected = int(t[i])
            break
    assert converged_at(t, e, 0, th) == expected


def _poses(t: int, robot, sources) -> list[Message]:
    return [
        Message("/sim/truth/robot", t, Pose2D(t, *robot)),
        Message("/sim/truth/sources", t, PoseArray2D(t, tuple((x, y, 0.0) for x, y in sources))),
    ]


def test_paper_a_uses_the_geometric_bearing_so_behind_is_180_deg_off():
    # tau* = 0 and a source straight behind: asin(tau / A) would say 0 deg; the geometry says 180
    msgs = [track(0, [0.0], [True], [0.0]), Message("/cmd_vel", 0, CmdVel(0.0, 0.0))]
    for i in range(3):
        msgs += _poses(i * S, (0.0, 0.0, 0.0), [(-2.0, 0.0)])
        msgs.append(truth(i * S, [0.0]))
    m = compute_metrics(load_messages(msgs))
    assert m.bearing is not None and m.bearing.geometric
    assert m.values["final_error_deg"] == pytest.approx(180.0)


def test_geometric_bearing_matches_the_simulator_geometry():
    geometry = pytest.importorskip("soundservo.sim.geometry")
    robot, src = (0.5, -0.2, 0.3), (1.0, 1.0)
    msgs = [track(0, [0.0], [True], [0.0]), Message("/cmd_vel", 0, CmdVel(0.0, 0.0))]
    msgs += _poses(0, robot, [src])
    stages = [{"stage": "sim", "parameters": {"servo": {"d_x": 0.3}}}]  # found at any depth
    m = compute_metrics(load_messages(msgs, stages=stages))
    expected = math.degrees(float(geometry.bearing(np.array(robot), np.array(src), 0.3)))
    assert m.values["final_error_deg"] == pytest.approx(abs(expected))
    # and by hand: M = (0.5 + 0.1 cos 0.3, -0.2 + 0.1 sin 0.3); bearing = atan2(dy, dx) - 0.3
    mx, my = 0.5 + 0.3 * math.cos(0.3), -0.2 + 0.3 * math.sin(0.3)
    assert m.values["final_error_deg"] == pytest.approx(math.degrees(math.atan2(1 - my, 1 - mx) - 0.3))


def test_steady_state_and_lag_split_on_source_motion():
    # converged from t = 1 s; the source is still until 3 s, then moves at 0.1 m/s from 3 s to 5 s
    errors = {1: 2.0, 2: 2.0, 3: 2.0, 4: 4.0, 5: 3.0}
    pos = {1: 0.0, 2: 0.0, 3: 0.0, 4: 0.1, 5: 0.2}
    msgs = [track(S, [0.0], [True], [0.0]), Message("/cmd_vel", 0, CmdVel(0.0, 0.0))]
    for s, e in errors.items():
        msgs.append(truth(s * S, [A * math.sin(math.radians(e))]))
        msgs.append(Message("/sim/truth/sources", s * S, PoseArray2D(s * S, ((2.0, pos[s], 0.0),))))
    m = compute_metrics(load_messages(msgs)).values
    assert m["converge_time_s"] == 0.0
    assert m["steady_error_deg"] == pytest.approx(2.0)  # samples at 1, 2, 3 s
    assert m["lag_max_deg"] == pytest.approx(4.0) and m["lag_mean_deg"] == pytest.approx(3.5)  # 4 and 5 s
    assert m["lag_p95_deg"] == pytest.approx(3.0 + 0.95 * (4.0 - 3.0))  # linear between the two samples


def test_effort_path_goal_and_odometry_drift():
    msgs = [
        Message("/cmd_vel", 0, CmdVel(0.1, 0.5)),
        Message("/cmd_vel", 1 * S, CmdVel(-0.2, -0.25)),
        Message("/cmd_vel", 3 * S, CmdVel(5.0, 9.0)),  # the last command: duration unknown
    ]
    # true path (0,0) -> (3,4) -> (3,0): 5 + 4 = 9 m; it starts at (1, 2) facing +y below
    truth_path = [(1.0, 2.0, math.pi / 2), (4.0, 6.0, 0.0), (4.0, 2.0, 0.0)]
    msgs += [Message("/sim/truth/robot", i * S, Pose2D(i * S, *p)) for i, p in enumerate(truth_path)]
    # odometry from its own origin: 1 m forward (its x) is 1 m along the room's +y from (1, 2): (1, 3)
    msgs += [Message("/odom", 0, Odometry(0, 0.0, 0.0, 0.0))]
    msgs += [Message("/odom", 2 * S, Odometry(2 * S, 1.0, 0.0, 0.0))]
    stages = [{"stage": "sim", "parameters": {"scenario": {"goal_pose": [4.0, 2.5, math.radians(10)]}}}]
    m = compute_metrics(load_messages(msgs, stages=stages)).values
    assert m["effort_u_m"] == pytest.approx(0.1 * 1 + 0.2 * 2)
    assert m["effort_omega_deg"] == pytest.approx(math.degrees(0.5 * 1 + 0.25 * 2))
    assert m["path_length_m"] == pytest.approx(5.0 + 4.0)
    assert m["goal_distance_m"] == pytest.approx(0.5) and m["goal_heading_deg"] == pytest.approx(10.0)
    assert m["odom_drift_m"] == pytest.approx(math.hypot(4.0 - 1.0, 2.0 - 3.0))  # truth (4, 2) at 2 s


def test_path_falls_back_to_odometry():
    msgs = [Message("/odom", i * S, Odometry(i * S, x, 0.0, 0.0)) for i, x in enumerate([0.0, 1.0, 0.5])]
    m = compute_metrics(load_messages(msgs))
    assert m.values["path_length_m"] == pytest.approx(1.5)
    assert m.values["odom_drift_m"] is None and "/sim/truth/robot" in m.reasons["odom_drift_m"]


def test_every_empty_cell_has_a_reason():
    m = compute_metrics(load_messages([peaks(0, [1e-4])]))
    assert set(m.values) == set(METRICS)
    empty = {k for k, v in m.values.items() if v is None}
    assert empty == set(m.reasons)
    assert "not a simulated log" in m.reasons["track_median_us"]
    assert "/cmd_vel" in m.reasons["effort_u_m"]
    assert m.values["windows"] == 1


def test_flatten_parameters_keeps_the_last_stage_and_nested_keys():
    stages = [
        {"stage": "tdoa", "version": "1", "parameters": {"pooling": "max", "band": {"low": 300}}},
        {"stage": "sim", "version": "1", "seed": 7, "parameters": {}},
        {"stage": "tdoa", "version": "1", "parameters": {"pooling": "sum"}},
    ]
    assert flatten_parameters(stages) == {"tdoa.pooling": "sum", "tdoa.band.low": 300, "sim.seed": 7}


def test_load_log_reads_a_file_and_its_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    with LogWriter(path) as w:
        w.write_metadata({"stage": "tdoa", "version": "0", "parameters": {"pooling": "max"}})
        for i in range(5):
            w.write(peaks(i * S // 19, [1e-4, -2e-4]))
    d = load_log(path)
    assert d.parameters == {"tdoa.pooling": "max"} and not d.truncated
    assert d.peaks_t.size == 5 and d.a == A and d.a_known


def _passing_log(speed: float, offset: float, max_omega: float) -> tuple[list[Message], np.ndarray, np.ndarray]:
    """A source walking past a still robot on the line y = offset at `speed`, the robot's heading lagging
    the source's direction by a different error at each 50 ms sample (tau* = 0, D_x = 0, so the error is
    the angle itself). Returns the messages, the samples' times (s) and their errors (deg)."""
    t = np.arange(0, 81) * 0.05  # s; the source at x = speed (t - 2): abeam at t = 2 s
    err = 0.5 + 0.1 * np.arange(t.size)  # deg: each sample's own value, so the selection shows
    msgs = [track(0, [0.0], [True], [0.0]), Message("/cmd_vel", 0, CmdVel(0.0, 0.0))]
    for ti, e in zip(t, err, strict=True):
        x = speed * (ti - 2.0)
        heading = math.atan2(offset, x) - math.radians(e)
        msgs += _poses(round(ti * S), (0.0, 0.0, heading), [(x, offset)])
    return msgs, t, err


def _ideal_within(t: np.ndarray, angle: np.ndarray, max_omega: float, tol_deg: float) -> np.ndarray:
    """Written out independently: a heading on the unwrapped angle at t[0], then rate-limited toward it."""
    heading, out = angle[0], []
    for i in range(t.size):
        dt = t[i] - t[i - 1] if i else 0.0
        heading = min(max(angle[i], heading - max_omega * dt), heading + max_omega * dt)
        out.append(math.degrees(abs(angle[i] - heading)) <= tol_deg)
    return np.array(out)


def test_reachable_lag_counts_only_a_source_within_the_turn_rate():
    speed, offset, max_omega = 1.0, 0.8, 0.785
    msgs, t, err = _passing_log(speed, offset, max_omega)
    stages = [{"stage": "sim", "parameters": {"servo": {"d_x": 0.0, "max_omega": max_omega}}}]
    m = compute_metrics(load_messages(msgs, stages=stages), Thresholds(converge_deg=100.0, hold_s=0.0)).values
    # exact geometry: a point passing at distance p with speed v turns at v p / (p^2 + s^2) seen from the axle
    s = speed * (t - 2.0)
    rate = speed * offset / (offset**2 + s**2)
    angle = np.arctan2(offset, s)  # 158 deg down to 22 deg, seen from the axle at the origin: no wrap
    within = _ideal_within(t, angle, max_omega, 1.0)
    first_out = int(np.argmax(rate > max_omega))  # abeam it turns at 1.25 rad/s: out of reach for |s| < 0.6 m
    assert within[:first_out].all() and not within[first_out:].all()  # in reach until the rate exceeds the
    assert 0 < within.sum() < np.count_nonzero(rate <= max_omega)  # limit, then out while the follower catches up
    assert m["converge_time_s"] == 0.0
    assert m["lag_mean_deg"] == pytest.approx(err.mean())
    assert m["lag_mean_reachable_deg"] == pytest.approx(err[within].mean())
    assert m["lag_p95_reachable_deg"] == pytest.approx(np.percentile(err[within], 95))
    assert m["lag_reachable_fraction"] == pytest.approx(within.mean())


def test_followable_lag_counts_only_what_a_robot_with_that_acceleration_follows():
    speed, offset, max_omega, accel = 1.0, 0.8, 0.785, 0.5  # rad/s^2: the passing source turns at up to 1 rad/s^2
    msgs, t, err = _passing_log(speed, offset, max_omega)
    robot = {"accel_omega": accel, "latency": 0.05}
    stages = [{"stage": "sim", "parameters": {"servo": {"d_x": 0.0, "max_omega": max_omega}, "robot": robot}}]
    m = compute_metrics(load_messages(msgs, stages=stages), Thresholds(converge_deg=100.0, hold_s=0.0)).values
    angle = np.arctan2(offset, speed * (t - 2.0))
    within = np.degrees(follower_gap(t, angle, max_omega, accel, 0.05)) <= 1.0
    reachable = _ideal_within(t, angle, max_omega, 1.0)
    assert not within[reachable].all() and not (within & ~reachable).any()  # a subset: the acceleration too
    assert m["lag_mean_followable_deg"] == pytest.approx(err[within].mean())
    assert m["lag_p95_followable_deg"] == pytest.approx(np.percentile(err[within], 95))
    assert m["lag_followable_fraction"] == pytest.approx(within.mean())
    assert m["lag_followable_fraction"] < m["lag_reachable_fraction"]


def test_followable_lag_needs_an_acceleration_limit():
    msgs, _, _ = _passing_log(1.0, 0.8, 0.785)
    stages = [{"stage": "sim", "parameters": {"servo": {"d_x": 0.0, "max_omega": 0.785}}}]
    m = compute_metrics(load_messages(msgs, stages=stages), Thresholds(converge_deg=100.0, hold_s=0.0))
    assert m.values["lag_p95_reachable_deg"] is not None and m.values["lag_p95_followable_deg"] is None
    assert "acceleration" in m.reasons["lag_p95_followable_deg"]


def test_reachable_lag_needs_the_robots_limit():
    msgs, _, _ = _passing_log(1.0, 0.8, 0.785)
    m = compute_metrics(load_messages(msgs), Thresholds(converge_deg=100.0, hold_s=0.0))
    assert m.values["lag_mean_deg"] is not None and m.values["lag_p95_reachable_deg"] is None
    assert "max_omega" in m.reasons["lag_p95_reachable_deg"]
