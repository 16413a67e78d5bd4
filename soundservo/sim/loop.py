"""The closed loop in a simulated room: render audio for the current poses, run the live stages on
it (capture, tdoa, servo with its tracker and control law), move the robot, log everything.

One step is one TDOA window (850 samples at 16 kHz, about 10 frames of 256 samples at 48 kHz, 53 ms):
the renderer produces the step's audio for the robot pose and source positions at the middle of the
step (the geometry is held over a block), the same stage objects as `soundservo capture | tdoa | servo`
turn it into a command, and the kinematic unicycle (acceleration limits, command latency) executes it.
A step ends with the first 256-sample frame that completes its window, the resampler's look-ahead
included (`window_blocks`), so each window's command is given at the window's end plus under one frame
(5.3 ms), as live; fixed 2560-sample steps drifted against the 2550-sample windows and made a window
wait for the next step up to 53 ms. Ground truth goes to
`/sim/truth/*` once per step: the drive-axle pose, the source positions, and the true TDOAs from the
exact 3D geometry in the tracker's label order (ascending TDOA at the start).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soundservo.config import build_config
from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks
from soundservo.robot.base import Limits
from soundservo.robot.drive import odometry_messages, send_commands
from soundservo.robot.unicycle import Accel, Unicycle
from soundservo.sim.scenario import Scenario
from soundservo.sim.truth import truth_messages
from soundservo.stages.capture import CaptureConfig, CaptureStage
from soundservo.stages.init_cluster import InitClusterConfig, init_cluster
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.stages.tdoa import StreamingResampler, TdoaConfig, TdoaStage
from soundservo.stages.track import TrackerConfig

__all__ = [
    "SimRun",
    "desired_from_goal_pose",
    "init_config_for",
    "servo_config_for",
    "tdoa_config_for",
    "tracker_config_for",
    "window_blocks",
]

_NS = 1_000_000_000
Layers = list[tuple[str, dict[str, Any] | None]]


def servo_config_for(
    scenario: Scenario, desired: tuple[float, ...], overrides: dict[str, Any] | None = None
) -> ServoConfig:
    """The servo stage's config: the scenario's [task.control] and robot, then `overrides` (CLI/TOML)."""
    r = scenario.robot
    base = {"d_x": r.d_x, "max_u": r.max_u, "max_omega": r.max_omega, "desired": desired}
    return build_config(
        ServoConfig, ("scenario", base), (f"{scenario.path} [task.control]", dict(scenario.task.control)),
        *_layers(overrides),
    )  # fmt: skip


def tdoa_config_for(scenario: Scenario, overrides: Layers | dict[str, Any] | None = None) -> TdoaConfig:
    """The TDOA stage's config: paper defaults, the scenario's robot (d) and [task.tdoa], then `overrides`."""
    base = {"d": scenario.robot.d, "c": scenario.room.c}
    return build_config(
        TdoaConfig, ("scenario", base), (f"{scenario.path} [task.tdoa]", dict(scenario.task.tdoa)),
        *_layers(overrides),
    )  # fmt: skip


def tracker_config_for(
    scenario: Scenario, servo: ServoConfig, overrides: Layers | dict[str, Any] | None = None
) -> TrackerConfig:
    """The tracker's config: paper defaults, the control law's l_hat and d_x (the prediction must use the
    same model), the scenario's [task.track], then `overrides`."""
    base = {"l_hat": servo.l_hat, "d_x": servo.d_x}
    return build_config(
        TrackerConfig, ("scenario", base), (f"{scenario.path} [task.track]", dict(scenario.task.track)),
        *_layers(overrides),
    )  # fmt: skip


def init_config_for(scenario: Scenario, overrides: Layers | dict[str, Any] | None = None) -> InitClusterConfig:
    """init-cluster's config: paper defaults, K = the scenario's sources, [task.init_cluster], `overrides`."""
    base = {"sources": len(scenario.sources)}
    return build_config(
        InitClusterConfig, ("scenario", base),
        (f"{scenario.path} [task.init_cluster]", dict(scenario.task.init_cluster)), *_layers(overrides),
    )  # fmt: skip


def _layers(overrides: Layers | dict[str, Any] | None) -> Layers:
    """Override layers: a plain dict is one layer named "options"; a list of (source, dict) is kept."""
    if overrides is None:
        return []
    if isinstance(overrides, dict):
        return [("options", overrides)]
    return list(overrides)


def _audio_peaks(scenario: Scenario, pose: tuple[float, float, float], seconds: float,
                 tdoa: TdoaConfig, rate: int) -> list[TdoaPeaks]:  # fmt: skip
    """The peaks of `seconds` of audio rendered with the robot still at `pose` (a fresh room)."""
    renderer = scenario.renderer(rate=rate)
    capture = CaptureStage(rate, 2, CaptureConfig())
    stage = TdoaStage(tdoa)
    block = round(tdoa.frames * tdoa.frame_length * rate)
    peaks: list[TdoaPeaks] = []
    for k in range(math.ceil(seconds * rate / block)):
        y = renderer.render(k * block, block, pose, scenario.source_positions(0.0))
        for audio in capture.push(y):
            peaks += [m.record for m in stage.process(audio)]  # type: ignore[misc]
    return peaks


def desired_from_goal_pose(
    scenario: Scenario, tdoa: TdoaConfig, init: InitClusterConfig, rate: int
) -> tuple[float, ...]:
    """tau* as in the paper's experiment b: init-cluster on a recording simulated at the goal pose."""
    if scenario.task.goal_pose is None:
        raise BadInput(f"{scenario.path}: [task] desired = 'from_goal_pose' needs goal_pose")
    seconds = 1.25 * init.windows * tdoa.frames * tdoa.frame_length
    peaks = _audio_peaks(scenario, scenario.task.goal_pose, seconds, tdoa, rate)
    result = init_cluster(peaks, dataclasses.replace(init, sources=len(scenario.sources), desired=True))
    return tuple(float(v) for v in result.tdoa)


def window_blocks(tdoa: TdoaConfig, rate: int, frame: int, total: int) -> Iterator[tuple[int, int]]:
    """(start, length) of capture-rate blocks, each ending with the first `frame`-sample frame after
    which the TDOA stage can complete one more window (its resampler's look-ahead included), until
    `total` samples are covered. So every block yields exactly one window, and no window waits for
    the next block."""
    plan = tdoa.plan()
    probe = StreamingResampler(rate, plan.rate)
    n = 4 * rate
    offset = -(-n * probe.up // probe.down) - probe.process(np.zeros((n, 2))).shape[0]  # look-ahead (output)
    start, j = 0, 0
    while start < total:
        outputs = j * plan.hop + plan.window  # output samples that complete window j
        needed = ((outputs + offset - 1) * probe.down) // probe.up + 1  # input samples that give them
        end = max(-(-needed // frame) * frame, start + frame)
        yield start, end - start
        start, j = end, j + 1


@dataclass
class SimRun:
    """One closed-loop run of a scenario; iterate `messages()` to run it.

    Each stage's config is the paper's defaults, then the scenario's [task.tdoa], [task.track],
    [task.init_cluster] and [task.control] tables, then the override layers (`soundservo sim --config`
    tables [tdoa], [track], [init_cluster], [servo]). A config given ready-made replaces all that.

    Args:
        scenario: the scenario (seed included).
        duration: simulated time (s); None = the scenario's.
        servo_overrides, tdoa_overrides, track_overrides, init_overrides: settings on top of the
            scenario's, as a dict or as build_config layers [(source name, dict), ...].
        tdoa, tracker, init: ready-made stage configs (None: built as above).
        rate: capture rate (Hz).
        initial_tdoa: the tracker's initial TDOAs (s, ascending), e.g. from `init-cluster` on a
            recording; None = the servo stage's own init-cluster on its first windows (the paper).
    """

    scenario: Scenario
    duration: float | None = None
    servo_overrides: Layers | dict[str, Any] = field(default_factory=dict)
    tdoa: TdoaConfig | None = None
    tracker: TrackerConfig | None = None
    init: InitClusterConfig | None = None
    rate: int = 48000
    tdoa_overrides: Layers | dict[str, Any] = field(default_factory=dict)
    track_overrides: Layers | dict[str, Any] = field(default_factory=dict)
    init_overrides: Layers | dict[str, Any] = field(default_factory=dict)
    initial_tdoa: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        s = self.scenario
        k = len(s.sources)
        self.tdoa = self.tdoa or tdoa_config_for(s, self.tdoa_overrides)
        self.init = dataclasses.replace(self.init or init_config_for(s, self.init_overrides), sources=k)
        if s.task.desired_tdoa is not None:
            self.desired = tuple(s.task.desired_tdoa)
        else:
            self.desired = desired_from_goal_pose(s, self.tdoa, self.init, self.rate)
        self.servo_config = servo_config_for(s, self.desired, self.servo_overrides)
        c = self.servo_config
        self.tracker = self.tracker or tracker_config_for(s, c, self.track_overrides)
        if (self.tracker.l_hat, self.tracker.d_x) != (c.l_hat, c.d_x):
            raise BadInput("the tracker and the control law must use the same l_hat and d_x")
        given = None
        if self.initial_tdoa is not None:
            tau = np.asarray(self.initial_tdoa, dtype=np.float64)
            given = TdoaInit(0, tau, np.ones(k), np.zeros(k), 0)
        self.servo = ServoStage(c, self.tracker, init=given, init_config=self.init)
        self.seconds = self.duration if self.duration is not None else s.task.duration
        r = s.robot
        self.robot = Unicycle(s.start_pose(), Limits(c.max_u, c.max_omega), Accel(r.accel_u, r.accel_omega), r.latency)
        self.block = round(self.tdoa.frames * self.tdoa.frame_length * self.rate)
        # labels: ascending true TDOA at the start (the order init-cluster gives them)
        self.labels = np.argsort(s.true_tdoa(s.start_pose(), 0.0), kind="stable")

    def parameters(self) -> dict[str, Any]:
        """The run's metadata: scenario, seed, and every stage's config as used (tdoa, track, servo, init)."""
        s = self.scenario
        return {
            "scenario": str(s.path), "seed": s.seed, "duration": self.seconds, "rate": self.rate,
            "desired": list(self.desired), "tdoa": self.tdoa.to_dict(),  # type: ignore[union-attr]
            "goal_pose": None if s.task.goal_pose is None else list(s.task.goal_pose),
            **self.servo.parameters(),
        }  # fmt: skip

    def messages(self) -> Iterator[Message]:
        """Run the loop, yielding every message in time order (audio, peaks, servo, robot, truth)."""
        s, rate, n = self.scenario, self.rate, self.block
        renderer = s.renderer(rate=rate)
        capture = CaptureStage(rate, 2, CaptureConfig())
        # the TDOA stage takes the step's frames as one block: its streaming resampler costs per
        # call, and the peaks are the same (the window boundaries do not depend on the blocking)
        tdoa = TdoaStage(self.tdoa, batch=n)  # type: ignore[arg-type]
        total = math.ceil(self.seconds * rate / n) * n
        for start, length in window_blocks(self.tdoa, rate, capture.config.frame, total):  # type: ignore[arg-type]
            tdoa.batch = length  # drain at the step's last frame, which completes its window
            t_mid_ns = ((2 * start + length) * _NS) // (2 * rate)
            odom = self.robot.advance_to(t_mid_ns)
            pose = (odom.x, odom.y, odom.theta)
            sources = s.source_positions(t_mid_ns / _NS)
            yield from truth_messages(s, t_mid_ns, pose, self.labels, self.desired)
            for frame in capture.push(renderer.render(start, length, pose, sources)):
                yield frame  # the ten /audio frames, as a live capture logs them
                for peaks in tdoa.process(frame):
                    yield peaks
                    yield from self._control(peaks)
            if self.servo.done:
                break

    def _control(self, peaks: Message) -> Iterator[Message]:
        sent = send_commands(self.servo.process(peaks), self.robot)
        for msg in sent:  # as in `soundservo servo`: the log and the prediction hold what was sent
            if isinstance(msg.record, CmdVel):
                self.servo.applied(msg.record)
        yield from sent
        yield from odometry_messages(self.robot.odometry(), peaks.log_time)
