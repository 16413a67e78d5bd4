"""Metrics of one soundservo log: perception, accuracy against the simulator's truth, and control.

A log is read once into `LogData` (columns of numbers per topic; `/audio` is never decoded), then
`compute_metrics` turns it into named cells. A cell whose topics are missing is left empty (None) and
its reason is kept, so a table of many logs still lines up and the JSON says why a cell is blank.

Conventions (docs/design.md, "Conventions"): tau = t_right - t_left (s); a TDOA tau maps to the far-field bearing
beta = asin(tau / A) (A = d / c, from the `/tdoa/peaks` records, else the default model's);
times are the log's nanoseconds on the audio sample clock.

Definitions (thresholds are fields of `Thresholds`):

- Perception (`/tdoa/peaks`, `/track`):
  `windows` is the number of `/tdoa/peaks` records; `peaks_per_window` their mean number of peaks;
  `measured_fraction` the fraction of windows with at least one peak (the rest were gated out);
  `sound_fraction` the fraction of windows whose presence (TdoaPeaks.presence) is at least
  stages.confidence's PRESENCE_THRESHOLD, a source heard rather than the room's noise alone (empty for
  a log written before the field);
  `predicted_fraction` the fraction of (window, source) entries of `/track` whose value is the
  tracker's prediction (measured = False).
- Accuracy (needs `/sim/truth/tdoa`, the true TDOA of each source in the tracker's label order, which
  is interpolated linearly to each window's stamp and never extrapolated past its first or last sample):
  the best peak's error is, per window with a peak, its difference to the nearest true source TDOA;
  the tracked TDOA's error is, per window and label, tracked minus true. Each is summarised as the
  median, RMS and 95th percentile (numpy's linear percentile) of its absolute value, in microseconds
  and in degrees (|asin(tau_est / A) - asin(tau_true / A)|). An outlier is an absolute error larger
  than `outlier_s` (default one sample at 16 kHz, 62.5 us, the "within one sample" of docs/benchmarks.md);
  `*_outlier_rate` is the fraction of outliers.
- Label swaps (k >= 2 sources): in each window where the true TDOAs are more than 2 * outlier_s apart,
  the labels' assignment is the permutation of the true TDOAs that minimises the summed absolute error,
  provided every label then lies within outlier_s of its source (otherwise the window decides nothing).
  The assignment starts as the identity (the tracker's init labels the sources in order);
  `label_swaps` counts the windows where it changes, `swapped_fraction` is the fraction of deciding
  windows whose assignment is not the identity. With one source both are 0.
- Control (needs the truth): the bearing error of source i is asin(tau_i / A) - asin(tau*_i / A) (deg),
  tau_i the true TDOA and tau*_i the desired one (from `/track`); for one source with tau* = 0 (the
  paper's experiment a), when the robot and source poses are logged, it is the true bearing of the
  source seen from M instead (geometry, so a source behind the robot counts as up to 180 deg off,
  where asin cannot tell front from back). The error of a window is the largest |error| over sources
  (the infinity norm the gain uses). Control starts at the first `/track` record (the first window
  the control law sees a tracked feature; commands before it, during the tracker's init, are not
  control).
  `converge_time_s`: time from the control start to the first sample of the first run of samples
  with error < `converge_deg` (5 deg) lasting at least `hold_s` (1 s); empty if there is none.
  `steady_error_deg`: RMS error after convergence while every source is still (speed below
  `moving_speed`, or all samples when the source poses are not logged). `lag_max_deg`,
  `lag_mean_deg`, `lag_p95_deg`: largest, mean and 95th-percentile error after convergence while a
  source moves.
  `lag_mean_reachable_deg`, `lag_p95_reachable_deg`: the same mean and 95th percentile, counting only
  the samples where every source is within the robot's reach: an ideal follower, a heading that
  turns toward the source's direction from the drive axle (room frame, truth) at most `max_omega`
  (the run's parameters) per second and knows it exactly, starting on it at the control start, is
  within `reach_deg` of it. So a source whose angular rate seen from the robot exceeds max_omega is
  not counted, nor the time any robot at that limit needs to catch up with it afterwards: that lag
  is not a failure of the law. `lag_reachable_fraction`: the share of the moving samples after
  convergence that these two count.
  `lag_mean_followable_deg`, `lag_p95_followable_deg`, `lag_followable_fraction`: the same with the
  robot's acceleration and latency too (analysis.follower): the ideal follower also turns with
  |d omega/dt| <= accel_omega, knows the source's bearing and bearing rate at each instant but not
  their future, acts on what it knew `latency` s earlier, and closes the gap time-optimally. So a stop,
  a start or a reversal, which no robot with those limits follows within `reach_deg`, is not counted
  either. The limits are the simulator's robot (`robot.accel_omega`, `robot.latency`), else the
  tracker's model of it (`ego_accel_omega`, `ego_latency`); no acceleration limit known: empty.
  `final_error_deg`: error at the last sample.
  `success`: 1 when it converged and the final error is under `converge_deg`, else 0 (the success
  of bench/bench_sim.py, whose paper-b also asks every final TDOA within one sample of tau*).
  `effort_u_m`, `effort_omega_deg`: integral of |u| and |omega| over time (m, deg), each command held
  until the next one (the last command's duration is unknown and not counted).
  `path_length_m`: length of the robot's path (truth `/sim/truth/robot` when present, else `/odom`).
  `goal_distance_m`, `goal_heading_deg`: final truth pose against a `goal_pose` (or `goal`) =
  [x, y, theta] parameter of the run, when there is one. `odom_drift_m`: distance between the final
  odometry, carried into the room frame by the first truth pose, and the final truth pose.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soundservo.analysis.follower import follower_gap
from soundservo.log import topics
from soundservo.log.codec import ROS_TYPE, decode_columns, yaw_of
from soundservo.log.errors import LogError
from soundservo.log.reader import LogEntry, LogReader, parse_metadata
from soundservo.log.records import (
    CmdVel,
    Message,
    Odometry,
    Pose2D,
    PoseArray2D,
    TdoaPeaks,
    TdoaTrack,
)
from soundservo.log.writer import METADATA_NAME
from soundservo.model import DEFAULT_MODEL
from soundservo.stages.confidence import PRESENCE_THRESHOLD

__all__ = [
    "METRICS",
    "TOPICS",
    "BearingSeries",
    "LogData",
    "MetricResult",
    "Thresholds",
    "compute_metrics",
    "flatten_parameters",
    "load_log",
    "load_messages",
]

PAPER_A = DEFAULT_MODEL.a
TOPICS = frozenset(
    {
        topics.PEAKS,
        topics.TRACK,
        topics.CMD_VEL,
        topics.ODOM,
        topics.TRUTH_ROBOT,
        topics.TRUTH_SOURCES,
        topics.TRUTH_TDOA,
    }
)
# the record type of each topic the metrics read, as `_Collector.add` checks it (others are ignored)
TOPIC_TYPES = {
    topics.PEAKS: ROS_TYPE[TdoaPeaks],
    topics.TRACK: ROS_TYPE[TdoaTrack],
    topics.CMD_VEL: ROS_TYPE[CmdVel],
    topics.ODOM: ROS_TYPE[Odometry],
    topics.TRUTH_ROBOT: ROS_TYPE[Pose2D],
    topics.TRUTH_SOURCES: ROS_TYPE[PoseArray2D],
    topics.TRUTH_TDOA: ROS_TYPE[TdoaTrack],
}

# name -> (unit, one-line meaning); the order is the column order of every output
METRICS: dict[str, tuple[str, str]] = {
    "duration_s": ("s", "span of the log's messages"),
    "windows": ("", "number of /tdoa/peaks windows"),
    "peaks_per_window": ("", "mean number of peaks per window"),
    "measured_fraction": ("", "fraction of windows with at least one peak"),
    "sound_fraction": ("", "fraction of windows whose presence says a source is heard"),
    "predicted_fraction": ("", "fraction of tracked values that are predictions"),
    "best_peak_median_us": ("us", "median |error| of the best peak"),
    "best_peak_rms_us": ("us", "RMS error of the best peak"),
    "best_peak_p95_us": ("us", "95th percentile |error| of the best peak"),
    "best_peak_median_deg": ("deg", "median bearing |error| of the best peak"),
    "best_peak_rms_deg": ("deg", "RMS bearing error of the best peak"),
    "best_peak_p95_deg": ("deg", "95th percentile bearing |error| of the best peak"),
    "best_peak_outlier_rate": ("", "fraction of best peaks off by more than the outlier threshold"),
    "track_median_us": ("us", "median |error| of the tracked TDOAs"),
    "track_rms_us": ("us", "RMS error of the tracked TDOAs"),
    "track_p95_us": ("us", "95th percentile |error| of the tracked TDOAs"),
    "track_median_deg": ("deg", "median bearing |error| of the tracked TDOAs"),
    "track_rms_deg": ("deg", "RMS bearing error of the tracked TDOAs"),
    "track_p95_deg": ("deg", "95th percentile bearing |error| of the tracked TDOAs"),
    "track_outlier_rate": ("", "fraction of tracked values off by more than the outlier threshold"),
    "label_swaps": ("", "changes of the labels' assignment to the sources"),
    "swapped_fraction": ("", "fraction of deciding windows with swapped labels"),
    "success": ("", "1 if it converged and the final bearing error is under the same threshold, else 0"),
    "converge_time_s": ("s", "control start to |bearing error| < 5 deg held for 1 s"),
    "steady_error_deg": ("deg", "RMS bearing error after convergence, sources still"),
    "lag_max_deg": ("deg", "largest bearing error after convergence, a source moving"),
    "lag_mean_deg": ("deg", "mean bearing error after convergence, a source moving"),
    "lag_p95_deg": ("deg", "95th percentile of the bearing error after convergence, a source moving"),
    "lag_mean_reachable_deg": ("deg", "mean bearing error after convergence, a moving source within reach"),
    "lag_p95_reachable_deg": ("deg", "95th percentile of the same, a moving source within a max_omega turn's reach"),
    "lag_reachable_fraction": ("", "share of the moving samples after convergence within reach"),
    "lag_mean_followable_deg": ("deg", "mean bearing error after convergence, a moving source followable"),
    "lag_p95_followable_deg": (
        "deg", "95th percentile of the same, an ideal follower within the turn rate, acceleration and latency on it"
    ),
    "lag_followable_fraction": ("", "share of the moving samples after convergence an ideal follower is on"),
    "final_error_deg": ("deg", "bearing error at the end"),
    "effort_u_m": ("m", "integral of |u| over time"),
    "effort_omega_deg": ("deg", "integral of |omega| over time"),
    "path_length_m": ("m", "length of the robot's path"),
    "goal_distance_m": ("m", "final distance to the goal pose"),
    "goal_heading_deg": ("deg", "final heading error to the goal pose"),
    "odom_drift_m": ("m", "final odometry position error against the truth"),
}


@dataclass(frozen=True)
class Thresholds:
    """What the metrics count as an outlier, as converged and as moving.

    Attributes:
        outlier_s: an absolute TDOA error above this is an outlier (s; one sample at 16 kHz).
        converge_deg: bearing error below which the task counts as achieved (deg).
        hold_s: how long the error must stay below `converge_deg` (s).
        moving_speed: a source faster than this is moving (m/s).
        reach_deg: a source is within reach (or followable) while the ideal follower is within this of it (deg).
    """

    outlier_s: float = 1.0 / 16000.0
    converge_deg: float = 5.0
    hold_s: float = 1.0
    moving_speed: float = 0.01
    reach_deg: float = 1.0


def _arr(rows: list[Any], width: int | None = None, dtype: Any = np.float64) -> np.ndarray:
    """Stack rows of possibly different lengths into (n, width), padding with NaN (or False)."""
    if width is None:
        return np.asarray(rows, dtype=dtype)
    out = np.full((len(rows), width), np.nan if dtype is np.float64 else False, dtype=dtype)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


@dataclass
class LogData:
    """The numbers of one log, one group of arrays per topic. Times are int64 ns; TDOAs in s.

    Attributes:
        peaks_t, peaks_count, peaks_best, peaks_presence: per `/tdoa/peaks` window: stamp, number of
            peaks, best peak (NaN when there is none), presence (NaN in a log written before it).
            dots_t, dots_tau: every peak of every window, flattened.
        track_t, track_tau, track_measured, track_desired: per `/track` record, (n, k) in label order.
        truth_t, truth_tau: `/sim/truth/tdoa`, (n, k) in label order.
        cmd_t, cmd: `/cmd_vel` log times and (u m/s, omega rad/s).
        odom_t, odom: `/odom` stamps and (x m, y m, theta rad, u m/s, omega rad/s).
        robot_t, robot: `/sim/truth/robot` stamps and (x, y, theta).
        sources_t, sources: `/sim/truth/sources` stamps and (n, sources, 2) positions (m).
    """

    name: str
    a: float = PAPER_A
    a_known: bool = False
    start_ns: int = 0
    end_ns: int = 0
    truncated: bool = False
    problem: str | None = None
    stages: list[dict[str, Any]] = field(default_factory=list)
    peaks_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    peaks_count: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    peaks_best: np.ndarray = field(default_factory=lambda: np.zeros(0))
    peaks_presence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dots_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    dots_tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    track_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_tau: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    track_measured: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    track_desired: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    truth_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    truth_tau: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    cmd_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    cmd: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    odom_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    odom: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    robot_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    robot: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sources_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sources: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))

    @property
    def parameters(self) -> dict[str, Any]:
        """The run's parameters, flattened to 'stage.key' (see `flatten_parameters`)."""
        return flatten_parameters(self.stages)

    def parameter(self, *keys: str, default: Any = None) -> Any:
        """The value of the first of `keys` found at any depth of the run's parameters.

        'd_x' finds 'servo.d_x' as well as 'sim.servo.d_x'; among several matches the last one (in
        metadata order, then key order) wins.
        """
        flat = self.parameters
        for key in keys:
            hits = [v for k, v in flat.items() if k == key or k.endswith(f".{key}")]
            if hits:
                return hits[-1]
        return default


def flatten_parameters(stages: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """{'tdoa.pooling': 'max', 'sim.seed': 3, ...} from the `soundservo` metadata records, in order.

    Nested tables become dotted keys; keys beside 'parameters' (other than 'stage' and 'version')
    are kept too, so a record {"stage": "sim", "seed": 3} gives 'sim.seed'. A stage that appears
    twice (copied upstream records) keeps its last values.
    """
    out: dict[str, Any] = {}

    def put(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                put(f"{prefix}.{k}", v)
        else:
            out[prefix] = value

    for stage in stages:
        name = str(stage.get("stage", "?"))
        for k, v in stage.items():
            if k == "parameters":
                put(name, v)
            elif k not in ("stage", "version"):
                put(f"{name}.{k}", v)
    return out


class _Collector:
    """Accumulates the messages of one log in lists; `freeze` turns them into `LogData`."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.lists: dict[str, list[Any]] = {k: [] for k in (
            "peaks_t", "peaks_count", "peaks_best", "peaks_presence", "dots_t", "dots_tau", "track_t", "track_tau",
            "track_measured", "track_desired", "truth_t", "truth_tau", "cmd_t", "cmd", "odom_t", "odom",
            "robot_t", "robot", "sources_t", "sources",
        )}  # fmt: skip
        self.a: float | None = None
        self.first: int | None = None
        self.last: int | None = None

    def add(self, msg: Message) -> None:
        L, r, t = self.lists, msg.record, msg.log_time
        self.first = t if self.first is None else min(self.first, t)
        self.last = t if self.last is None else max(self.last, t)
        if msg.topic == topics.PEAKS and isinstance(r, TdoaPeaks):
            self.a = r.a if self.a is None and r.a > 0 else self.a
            L["peaks_t"].append(r.stamp)
            L["peaks_count"].append(r.tdoa.size)
            L["peaks_best"].append(r.tdoa[0] if r.tdoa.size else np.nan)
            L["peaks_presence"].append(r.presence)
            L["dots_t"].extend([r.stamp] * r.tdoa.size)
            L["dots_tau"].extend(r.tdoa.tolist())
        elif msg.topic in (topics.TRACK, topics.TRUTH_TDOA) and isinstance(r, TdoaTrack):
            if msg.topic == topics.TRACK:
                L["track_t"].append(r.stamp)
                L["track_tau"].append(r.tdoa)
                L["track_measured"].append(r.measured)
                L["track_desired"].append(r.desired)
            else:
                L["truth_t"].append(r.stamp)
                L["truth_tau"].append(r.tdoa)
        elif msg.topic == topics.CMD_VEL and isinstance(r, CmdVel):
            L["cmd_t"].append(t)
            L["cmd"].append((r.u, r.omega))
        elif msg.topic == topics.ODOM and isinstance(r, Odometry):
            L["odom_t"].append(r.stamp)
            L["odom"].append((r.x, r.y, r.theta, r.u, r.omega))
        elif msg.topic == topics.TRUTH_ROBOT and isinstance(r, Pose2D):
            L["robot_t"].append(r.stamp)
            L["robot"].append((r.x, r.y, r.theta))
        elif msg.topic == topics.TRUTH_SOURCES and isinstance(r, PoseArray2D):
            L["sources_t"].append(r.stamp)
            L["sources"].append([p[:2] for p in r.poses])

    def add_many(self, topic: str, schema_name: str, entries: list[LogEntry]) -> None:
        """Add the messages of one topic and type, in log order: as `add` one by one would, but
        decoded into columns at once when they share one CDR layout (analyze's hot path)."""
        if entries and self._columns(topic, schema_name, entries):
            times = [e.log_time for e in entries]
            self.first = min(times) if self.first is None else min(self.first, *times)
            self.last = max(times) if self.last is None else max(self.last, *times)
            return
        for e in entries:
            self.add(e.message)

    def _columns(self, topic: str, schema_name: str, entries: list[LogEntry]) -> bool:
        """Fill the lists from columns; False (nothing added) when the fast path does not apply."""
        if TOPIC_TYPES.get(topic) != schema_name:
            return False
        if topic == "/tdoa/peaks":
            return self._peak_columns(entries)
        cols = decode_columns(schema_name, [e.data for e in entries])
        if cols is None:
            return False
        L = self.lists
        stamps = (cols["sec"][:, 0].astype(np.int64) * 1_000_000_000 + cols["nanosec"][:, 0]).tolist() if (
            "sec" in cols) else []  # fmt: skip
        if topic == "/cmd_vel":
            L["cmd_t"].extend(e.log_time for e in entries)
            L["cmd"].extend(zip(cols["linear"][:, 0].tolist(), cols["angular"][:, 2].tolist(), strict=True))
        elif topic in ("/track", "/sim/truth/tdoa"):
            prefix = "track" if topic == "/track" else "truth"
            L[f"{prefix}_t"].extend(stamps)
            L[f"{prefix}_tau"].extend(cols["tdoa"])
            if topic == "/track":
                L["track_measured"].extend(cols["measured"].view(bool))
                L["track_desired"].extend(cols["desired"])
        elif topic == "/odom":
            pose, twist = cols["pose"], cols["twist"]
            yaw = yaw_of(pose[:, 3:7])
            L["odom_t"].extend(stamps)
            L["odom"].extend(zip(pose[:, 0].tolist(), pose[:, 1].tolist(), yaw, twist[:, 0].tolist(),
                                 twist[:, 5].tolist(), strict=True))  # fmt: skip
        elif topic == "/sim/truth/robot":
            pose = cols["pose"]
            L["robot_t"].extend(stamps)
            L["robot"].extend(zip(pose[:, 0].tolist(), pose[:, 1].tolist(), yaw_of(pose[:, 3:7]), strict=True))
        elif topic == "/sim/truth/sources":
            poses = cols["poses"].reshape(len(entries), -1, 7)
            L["sources_t"].extend(stamps)
            L["sources"].extend([tuple(p) for p in row] for row in poses[:, :, :2].tolist())
        return True

    def _peak_columns(self, entries: list[LogEntry]) -> bool:
        """/tdoa/peaks: windows differ in their number of peaks, so one column decode per size."""
        groups: dict[int, list[int]] = {}
        for i, e in enumerate(entries):
            groups.setdefault(len(e.data), []).append(i)
        n = len(entries)
        decoded = []
        for idx in groups.values():
            cols = decode_columns(TOPIC_TYPES["/tdoa/peaks"], [entries[i].data for i in idx])
            if cols is None:
                return False
            decoded.append((np.asarray(idx), cols))
        width = max(1, *(c["tdoa"].shape[1] for _, c in decoded))  # one NaN column at least
        stamps, counts = np.zeros(n, np.int64), np.zeros(n, np.int64)
        a, tdoa, presence = np.zeros(n), np.full((n, width), np.nan), np.zeros(n)
        for idx, c in decoded:
            stamps[idx] = c["sec"][:, 0].astype(np.int64) * 1_000_000_000 + c["nanosec"][:, 0]
            counts[idx] = c["tdoa"].shape[1]
            a[idx] = c["a"][:, 0]
            presence[idx] = c["presence"][:, 0]
            tdoa[idx, : c["tdoa"].shape[1]] = c["tdoa"]
        positive = np.flatnonzero(a > 0)
        if self.a is None and positive.size:
            self.a = float(a[positive[0]])
        L = self.lists
        L["peaks_t"].extend(stamps.tolist())
        L["peaks_count"].extend(counts.tolist())
        L["peaks_best"].extend(np.where(counts > 0, tdoa[:, 0], np.nan).tolist())
        L["peaks_presence"].extend(presence.tolist())
        L["dots_t"].extend(np.repeat(stamps, counts).tolist())
        L["dots_tau"].extend(tdoa[np.arange(width) < counts[:, None]].tolist())
        return True

    def freeze(self, stages: list[dict[str, Any]], truncated: bool, problem: str | None) -> LogData:
        L = self.lists
        k_track = max((len(x) for x in L["track_tau"]), default=0)
        k_truth = max((len(x) for x in L["truth_tau"]), default=0)
        n_src = max((len(x) for x in L["sources"]), default=0)
        sources = np.full((len(L["sources"]), n_src, 2), np.nan)
        for i, s in enumerate(L["sources"]):
            if len(s):  # a record of no source leaves its row NaN
                sources[i, : len(s)] = s
        i64 = np.int64
        return LogData(
            name=self.name, a=self.a or PAPER_A, a_known=self.a is not None,
            start_ns=self.first or 0, end_ns=self.last or 0, truncated=truncated, problem=problem,
            stages=stages,
            peaks_t=_arr(L["peaks_t"], dtype=i64), peaks_count=_arr(L["peaks_count"], dtype=i64),
            peaks_best=_arr(L["peaks_best"]), peaks_presence=_arr(L["peaks_presence"]),
            dots_t=_arr(L["dots_t"], dtype=i64), dots_tau=_arr(L["dots_tau"]),
            track_t=_arr(L["track_t"], dtype=i64), track_tau=_arr(L["track_tau"], k_track),
            track_measured=_arr(L["track_measured"], k_track, bool),
            track_desired=_arr(L["track_desired"], k_track),
            truth_t=_arr(L["truth_t"], dtype=i64), truth_tau=_arr(L["truth_tau"], k_truth),
            cmd_t=_arr(L["cmd_t"], dtype=i64), cmd=_arr(L["cmd"]).reshape(-1, 2),
            odom_t=_arr(L["odom_t"], dtype=i64), odom=_arr(L["odom"]).reshape(-1, 5),
            robot_t=_arr(L["robot_t"], dtype=i64), robot=_arr(L["robot"]).reshape(-1, 3),
            sources_t=_arr(L["sources_t"], dtype=i64), sources=sources,
        )  # fmt: skip


def load_messages(
    messages: Iterable[Message], *, name: str = "<memory>", stages: list[dict[str, Any]] | None = None
) -> LogData:
    """`LogData` from messages in memory (for tests and notebooks)."""
    c = _Collector(name)
    for m in messages:
        if m.topic in TOPICS:
            c.add(m)
    return c.freeze(stages or [], False, None)


def load_log(source: str | Path) -> LogData:
    """Read the topics the metrics need from a log (a path or '-'); a truncated log is read to its end.

    Raises:
        LogError: the file cannot be read as a soundservo log (a BadInput).
    """
    groups: dict[tuple[str, str], list[LogEntry]] = {}
    with LogReader(source, topics=TOPICS) as reader:
        c = _Collector(reader.name)
        for e in reader.entries():
            key = (e.topic, e.schema_name)
            group = groups.get(key)
            if group is None:
                groups[key] = group = []
            group.append(e)
    if not reader.counts:
        cut = f" ({reader.problem})" if reader.truncated and reader.problem else ""
        raise LogError(f"{reader.name}: holds no messages{cut}, nothing to analyse")
    # each topic's lists are in its own message order, whatever the order of the topics
    for (topic, schema_name), entries in groups.items():
        c.add_many(topic, schema_name, entries)
    stages = [parse_metadata(v) for n, v in reader.metadata if n == METADATA_NAME]
    return c.freeze(stages, reader.truncated, reader.problem)


@dataclass(frozen=True)
class BearingSeries:
    """The true bearing error over time, for the error figure and the control metrics.

    Attributes:
        t: sample times (ns). error_deg: (n, k) signed error of each source (deg).
        control_start: the first /track stamp (ns). converged_at: start of the converged run (ns).
        geometric: True when the error is the geometric bearing (tau* = 0, poses logged).
    """

    t: np.ndarray
    error_deg: np.ndarray
    control_start: int | None
    converged_at: int | None
    geometric: bool

    @property
    def norm_deg(self) -> np.ndarray:
        """The largest |error| over sources at each sample (deg)."""
        return np.nanmax(np.abs(self.error_deg), axis=1) if self.error_deg.size else np.zeros(0)


@dataclass
class MetricResult:
    """The metrics of one log: `values[name]` is a number or None; `reasons[name]` says why it is None."""

    values: dict[str, float | int | None]
    reasons: dict[str, str]
    bearing: BearingSeries | None = None

    def __init__(self) -> None:
        self.values = dict.fromkeys(METRICS)
        self.reasons = {}
        self.bearing = None

    def set(self, **values: float | None) -> None:
        for k, v in values.items():
            if k not in METRICS:
                raise KeyError(k)
            self.values[k] = None if v is None or (isinstance(v, float) and math.isnan(v)) else v

    def missing(self, reason: str, *names: str) -> None:
        for n in names:
            if self.values.get(n) is None and n not in self.reasons:
                self.reasons[n] = reason


def _angle_deg(tau: np.ndarray, a: float) -> np.ndarray:
    """Far-field bearing asin(tau / A) in degrees; |tau| > A is clipped to +-90 deg."""
    return np.degrees(np.arcsin(np.clip(tau / a, -1.0, 1.0)))


def _interp(t: np.ndarray, ts: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values (n, k) linearly interpolated at times t; NaN outside [ts[0], ts[-1]] (never extrapolated)."""
    out = np.full((t.size, values.shape[1]), np.nan)
    if ts.size == 0:
        return out
    inside = (t >= ts[0]) & (t <= ts[-1])
    tf, tsf = t.astype(np.float64), ts.astype(np.float64)
    for j in range(values.shape[1]):
        ok = np.isfinite(values[:, j])
        if ok.any():
            out[inside, j] = np.interp(tf[inside], tsf[ok], values[ok, j])
    return out


def _held(t: np.ndarray, ts: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values of the latest sample at or before each time t (zero-order hold); NaN before the first."""
    idx = np.searchsorted(ts, t, side="right") - 1
    out = np.full((t.size, *values.shape[1:]), np.nan)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def _stats(err: np.ndarray) -> tuple[float, float, float]:
    """Median |err|, RMS and 95th percentile |err| (same unit as err); NaN when empty."""
    if err.size == 0:
        return math.nan, math.nan, math.nan
    a = np.abs(err)
    return float(np.median(a)), float(np.sqrt(np.mean(a**2))), float(np.percentile(a, 95))


def _perception(d: LogData, m: MetricResult) -> None:
    span = (d.end_ns - d.start_ns) / 1e9
    m.set(duration_s=span)
    if d.peaks_t.size:
        m.set(
            windows=int(d.peaks_t.size),
            peaks_per_window=float(d.peaks_count.mean()),
            measured_fraction=float(np.mean(d.peaks_count > 0)),
        )
    m.missing("no /tdoa/peaks", "windows", "peaks_per_window", "measured_fraction")
    known = np.isfinite(d.peaks_presence)
    if known.any():
        m.set(sound_fraction=float(np.mean(d.peaks_presence[known] >= PRESENCE_THRESHOLD)))
    elif d.peaks_t.size:
        m.missing("no presence in /tdoa/peaks (a log written before it)", "sound_fraction")
    m.missing("no /tdoa/peaks", "sound_fraction")
    valid = np.isfinite(d.track_tau)
    if valid.any():
        m.set(predicted_fraction=float(np.mean(~d.track_measured[valid])))
    m.missing("no /track", "predicted_fraction")


def _error_cells(m: MetricResult, prefix: str, err_s: np.ndarray, err_deg: np.ndarray, th: Thresholds) -> None:
    med, rms, p95 = _stats(err_s)
    dmed, drms, dp95 = _stats(err_deg)
    rate = float(np.mean(np.abs(err_s) > th.outlier_s)) if err_s.size else math.nan
    m.set(**{
        f"{prefix}_median_us": med * 1e6, f"{prefix}_rms_us": rms * 1e6, f"{prefix}_p95_us": p95 * 1e6,
        f"{prefix}_median_deg": dmed, f"{prefix}_rms_deg": drms, f"{prefix}_p95_deg": dp95,
        f"{prefix}_outlier_rate": rate,
    })  # fmt: skip


_STATS = ("median_us", "rms_us", "p95_us", "median_deg", "rms_deg", "p95_deg", "outlier_rate")
_BEST = [f"best_peak_{s}" for s in _STATS]
_TRACK = [n.replace("best_peak", "track") for n in _BEST]


def _accuracy(d: LogData, m: MetricResult, th: Thresholds) -> None:
    if d.truth_t.size == 0:
        why = "no /sim/truth/tdoa (not a simulated log)"
        m.missing(why, *_BEST, *_TRACK, "label_swaps", "swapped_fraction")
        return
    # best peak: against the nearest true source, in windows that have a peak and a truth
    truth = _interp(d.peaks_t, d.truth_t, d.truth_tau)
    diff = d.peaks_best[:, None] - truth
    ok = np.isfinite(d.peaks_best) & np.isfinite(truth).any(axis=1)
    if ok.any():
        j = np.nanargmin(np.abs(diff[ok]), axis=1)
        best, true = d.peaks_best[ok], truth[ok][np.arange(j.size), j]
        _error_cells(m, "best_peak", best - true, _angle_deg(best, d.a) - _angle_deg(true, d.a), th)
    m.missing("no window with a peak during the truth", *_BEST)
    if d.track_t.size == 0:
        m.missing("no /track", *_TRACK, "label_swaps", "swapped_fraction")
        return
    k = min(d.track_tau.shape[1], d.truth_tau.shape[1])
    tracked = d.track_tau[:, :k]
    truth = _interp(d.track_t, d.truth_t, d.truth_tau[:, :k])
    both = np.isfinite(tracked) & np.isfinite(truth)
    if both.any():
        est, true = tracked[both], truth[both]
        _error_cells(m, "track", est - true, _angle_deg(est, d.a) - _angle_deg(true, d.a), th)
    m.missing("no tracked value during the truth", *_TRACK)
    _swaps(tracked, truth, m, th)


def _swaps(tracked: np.ndarray, truth: np.ndarray, m: MetricResult, th: Thresholds) -> None:
    """Label swaps as defined in the module docstring."""
    k = tracked.shape[1]
    if k < 2:
        m.set(label_swaps=0, swapped_fraction=0.0)
        return
    identity = tuple(range(k))
    perms = list(itertools.permutations(range(k)))
    state, changes, decided, swapped = identity, 0, 0, 0
    for est, true in zip(tracked, truth, strict=True):
        if not (np.isfinite(est).all() and np.isfinite(true).all()):
            continue
        gaps = np.abs(true[:, None] - true[None, :])[np.triu_indices(k, 1)]
        if gaps.min() <= 2 * th.outlier_s:
            continue  # sources too close to tell which label is which
        costs = [np.abs(est - true[list(p)]) for p in perms]
        best = int(np.argmin([c.sum() for c in costs]))
        if costs[best].max() > th.outlier_s:
            continue  # some label is on no source: this window decides nothing
        decided += 1
        changes += perms[best] != state
        state = perms[best]
        swapped += state != identity
    m.set(label_swaps=int(changes), swapped_fraction=swapped / decided if decided else None)
    m.missing("no window where the labels could be told apart", "swapped_fraction")


def _bearing_series(d: LogData) -> BearingSeries | None:
    """The bearing error of each source at each truth sample, or None without truth and /track."""
    if d.track_t.size == 0 or (d.truth_t.size == 0 and d.robot_t.size == 0):
        return None
    desired = d.track_desired
    start = int(d.track_t[0])
    single_zero = desired.shape[1] == 1 and np.allclose(np.nan_to_num(desired, nan=1.0), 0.0)
    if single_zero and d.robot_t.size and d.sources_t.size:
        t = d.robot_t[d.robot_t >= d.track_t[0]]
        src = _held(t, d.sources_t, d.sources[:, :1, :])[:, 0, :]
        pose = d.robot[np.searchsorted(d.robot_t, t)]
        err = np.degrees(_bearing(pose, src, float(d.parameter("d_x", default=DEFAULT_MODEL.d_x))))[:, None]
        return BearingSeries(t, err, start, None, True)
    if d.truth_t.size == 0:
        return None
    t = d.truth_t[d.truth_t >= d.track_t[0]]
    k = min(desired.shape[1], d.truth_tau.shape[1])
    want = _held(t, d.track_t, desired[:, :k])
    true = d.truth_tau[np.searchsorted(d.truth_t, t), :k]
    err = _angle_deg(true, d.a) - _angle_deg(want, d.a)
    keep = np.isfinite(err).any(axis=1)
    return BearingSeries(t[keep], err[keep], start, None, False)


def _bearing(pose: np.ndarray, src: np.ndarray, d_x: float) -> np.ndarray:
    """Bearing (rad, wrapped to (-pi, pi]) of a source seen from M, D_x ahead of the axle."""
    mx = pose[:, 0] + d_x * np.cos(pose[:, 2])
    my = pose[:, 1] + d_x * np.sin(pose[:, 2])
    b = np.arctan2(src[:, 1] - my, src[:, 0] - mx) - pose[:, 2]
    return np.arctan2(np.sin(b), np.cos(b))


def _converged_at(t: np.ndarray, norm: np.ndarray, start: int, th: Thresholds) -> int | None:
    """Start time (ns) of the first run of samples after `start` under converge_deg lasting hold_s."""
    run_start: int | None = None
    for ti, ei in zip(t, norm, strict=True):
        if ti < start:
            continue
        if ei < th.converge_deg:
            run_start = int(ti) if run_start is None else run_start
            if ti - run_start >= th.hold_s * 1e9:
                return run_start
        else:
            run_start = None
    return None


def _source_moving(d: LogData, t: np.ndarray, th: Thresholds) -> np.ndarray | None:
    """Per time t, whether some source moves faster than moving_speed (None without source poses)."""
    if d.sources_t.size == 0:
        return None
    if d.sources_t.size == 1:
        return np.zeros(t.size, bool)
    dt = np.diff(d.sources_t) / 1e9
    step = np.nanmax(np.linalg.norm(np.diff(d.sources, axis=0), axis=2), axis=1)
    speed = step / np.where(dt > 0, dt, np.inf)
    # segment i spans (sources_t[i], sources_t[i+1]]: a sample belongs to the segment that ends at or after it
    seg = np.clip(np.searchsorted(d.sources_t, t, side="left") - 1, 0, speed.size - 1)
    return speed[seg] > th.moving_speed


_LAG = ("lag_max_deg", "lag_mean_deg", "lag_p95_deg")
_REACHABLE = ("lag_mean_reachable_deg", "lag_p95_reachable_deg", "lag_reachable_fraction")
_FOLLOWABLE = ("lag_mean_followable_deg", "lag_p95_followable_deg", "lag_followable_fraction")
_CONTROL = ["success", "converge_time_s", "steady_error_deg", *_LAG, *_REACHABLE, *_FOLLOWABLE, "final_error_deg"]


def ideal_lag(d: LogData, t: np.ndarray, max_omega: float) -> np.ndarray | None:
    """Per time t (ns, ascending), the largest error (deg) over sources of an ideal follower of each: a
    heading that starts on the source's direction from the drive axle (room frame, truth) at t[0] and
    then turns toward it by at most max_omega (rad/s) times each step. None without the truth poses."""
    angle = _source_angles(d, t)  # (n, k)
    if angle is None:
        return None
    step = max_omega * np.diff(t, prepend=t[0]) / 1e9
    heading, out = angle[0].copy(), np.zeros(t.size)
    for i in range(t.size):
        gap = np.remainder(angle[i] - heading + math.pi, 2 * math.pi) - math.pi
        heading += np.clip(gap, -step[i], step[i])
        out[i] = float(np.max(np.abs(gap - np.clip(gap, -step[i], step[i]))))
    return np.degrees(out)


def followable_lag(d: LogData, t: np.ndarray, max_omega: float, accel: float, latency: float) -> np.ndarray | None:
    """Per time t (ns, ascending), the largest error (deg) over sources of an ideal follower of each
    within the turn rate max_omega (rad/s), the acceleration accel (rad/s^2) and the latency (s):
    analysis.follower on the source's direction from the drive axle (room frame, truth), starting on
    it at t[0]. None without the truth poses."""
    angle = _source_angles(d, t)
    if angle is None:
        return None
    seconds = (t - t[0]) / 1e9
    gaps = [follower_gap(seconds, np.unwrap(a), max_omega, accel, latency) for a in angle.T]
    return np.degrees(np.max(gaps, axis=0))


def _source_angles(d: LogData, t: np.ndarray) -> np.ndarray | None:
    """(n, k) direction (rad, room frame) of each source from the drive axle at t; None without truth."""
    if d.robot_t.size == 0 or d.sources_t.size == 0 or t.size == 0:
        return None
    src = _held(t, d.sources_t, d.sources)
    robot = _held(t, d.robot_t, d.robot)
    if not (np.isfinite(src).all() and np.isfinite(robot).all()):
        return None
    return np.arctan2(src[..., 1] - robot[:, None, 1], src[..., 0] - robot[:, None, 0])


def _lag_within(m: MetricResult, names: tuple[str, str, str], ideal: np.ndarray, norm: np.ndarray,
                sel: np.ndarray, th: Thresholds, why: str) -> None:  # fmt: skip
    """The (mean, p95, fraction) cells `names` of the samples `sel` at which `ideal` is within reach_deg."""
    within = sel & (ideal <= th.reach_deg)
    m.set(**{names[2]: float(np.count_nonzero(within) / np.count_nonzero(sel))})
    if within.any():
        lag = norm[within]
        m.set(**{names[0]: float(lag.mean()), names[1]: float(np.percentile(lag, 95))})
    m.missing(why, *names)


def _reachable_lag(
    d: LogData, m: MetricResult, t: np.ndarray, norm: np.ndarray, sel: np.ndarray, th: Thresholds
) -> None:
    """The lag cells counting only the samples `sel` at which the sources are within the robot's reach
    (its turn rate alone, then with its acceleration and latency too)."""
    limit = d.parameter("max_omega")
    if not isinstance(limit, int | float):
        m.missing("no max_omega in the run's parameters", *_REACHABLE, *_FOLLOWABLE)
        return
    ideal = ideal_lag(d, t, float(limit))
    if ideal is None:
        m.missing("no truth poses", *_REACHABLE, *_FOLLOWABLE)
        return
    _lag_within(m, _REACHABLE, ideal, norm, sel, th, "the sources moved faster than max_omega whenever they moved")
    accel = d.parameter("robot.accel_omega", "ego_accel_omega")
    if not isinstance(accel, int | float) or accel <= 0:
        m.missing("no angular acceleration limit in the run's parameters", *_FOLLOWABLE)
        return
    latency = d.parameter("robot.latency", "ego_latency", default=0.0)
    latency = float(latency) if isinstance(latency, int | float) else 0.0
    followable = followable_lag(d, t, float(limit), float(accel), latency)
    why = "no follower within the robot's turn limits was on a moving source"
    _lag_within(m, _FOLLOWABLE, followable, norm, sel, th, why)  # type: ignore[arg-type]


def _control(d: LogData, m: MetricResult, th: Thresholds) -> None:
    series = _bearing_series(d)
    if series is None or series.t.size == 0:
        why = "no /sim/truth (not a simulated log)"
        if d.track_t.size == 0:
            why = "no /track (desired TDOAs unknown)"
        m.missing(why, *_CONTROL)
    else:
        norm = series.norm_deg
        start = series.control_start if series.control_start is not None else int(series.t[0])
        conv = _converged_at(series.t, norm, start, th)
        series = BearingSeries(series.t, series.error_deg, start, conv, series.geometric)
        m.bearing = series
        m.set(final_error_deg=float(norm[-1]))
        # bench/bench_sim.py's success (its paper-b also asks every final TDOA within one sample of tau*)
        m.set(success=int(conv is not None and float(norm[-1]) < th.converge_deg))
        if conv is None:
            why = f"did not converge (error < {th.converge_deg:g} deg not held {th.hold_s:g} s)"
            m.missing(why, *_CONTROL)
        else:
            m.set(converge_time_s=(conv - start) / 1e9)
            after = series.t >= conv
            moving = _source_moving(d, series.t, th)
            still = after if moving is None else after & ~moving
            if still.any():
                m.set(steady_error_deg=float(np.sqrt(np.mean(norm[still] ** 2))))
            m.missing("no still source after convergence", "steady_error_deg")
            if moving is None:
                m.missing("no /sim/truth/sources (source motion unknown)", *_LAG, *_REACHABLE, *_FOLLOWABLE)
            elif (after & moving).any():
                lag = norm[after & moving]
                m.set(lag_max_deg=float(lag.max()), lag_mean_deg=float(lag.mean()),
                      lag_p95_deg=float(np.percentile(lag, 95)))  # fmt: skip
                _reachable_lag(d, m, series.t, norm, after & moving, th)
            m.missing("no source moved after convergence", *_LAG, *_REACHABLE, *_FOLLOWABLE)
    _motion(d, m)


def _motion(d: LogData, m: MetricResult) -> None:
    if d.cmd_t.size:
        dt = np.diff(d.cmd_t) / 1e9
        m.set(
            effort_u_m=float(np.sum(np.abs(d.cmd[:-1, 0]) * dt)),
            effort_omega_deg=float(np.degrees(np.sum(np.abs(d.cmd[:-1, 1]) * dt))),
        )
    m.missing("no /cmd_vel", "effort_u_m", "effort_omega_deg")
    path = d.robot[:, :2] if d.robot_t.size else d.odom[:, :2]
    if len(path):
        m.set(path_length_m=float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))))
    m.missing("no /odom and no /sim/truth/robot", "path_length_m")
    goal = d.parameter("goal_pose", "goal")
    if d.robot_t.size and isinstance(goal, list | tuple) and len(goal) >= 2:
        x, y, th = d.robot[-1]
        m.set(goal_distance_m=math.hypot(x - goal[0], y - goal[1]))
        if len(goal) >= 3:
            m.set(goal_heading_deg=abs(math.degrees(math.remainder(th - goal[2], 2 * math.pi))))
    m.missing("no /sim/truth/robot" if not d.robot_t.size else "no goal pose in the run's parameters",
              "goal_distance_m", "goal_heading_deg")  # fmt: skip
    if d.robot_t.size and d.odom_t.size:
        m.set(odom_drift_m=_odom_drift(d))
    m.missing("needs both /odom and /sim/truth/robot", "odom_drift_m")


def _odom_drift(d: LogData) -> float:
    """Final odometry position, carried to the room by the truth at the first odometry, minus the truth."""
    first = _held(d.odom_t[:1], d.robot_t, d.robot)[0]
    if not np.isfinite(first).all():
        first = d.robot[0]
    last_truth = _held(d.odom_t[-1:], d.robot_t, d.robot)[0]
    o0, o1 = d.odom[0, :3], d.odom[-1, :3]
    # the rigid map that takes the first odometry pose onto the first truth pose, applied to the last one
    rot = first[2] - o0[2]
    c, s = math.cos(rot), math.sin(rot)
    dx, dy = o1[0] - o0[0], o1[1] - o0[1]
    x = first[0] + c * dx - s * dy
    y = first[1] + s * dx + c * dy
    return math.hypot(x - last_truth[0], y - last_truth[1])


def compute_metrics(d: LogData, thresholds: Thresholds | None = None) -> MetricResult:
    """Every metric of METRICS for one log; cells the log cannot give are None, with a reason."""
    th = thresholds or Thresholds()
    m = MetricResult()
    _perception(d, m)
    _accuracy(d, m, th)
    _control(d, m, th)
    for name, value in m.values.items():
        if value is None and name not in m.reasons:
            m.reasons[name] = "not available"
    return m
