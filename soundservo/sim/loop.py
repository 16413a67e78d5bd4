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
from dataclasses import dataclass
from typing import Any

import numpy as np

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks
from soundservo.log.topics import AUDIO
from soundservo.model import Accel, Limits
from soundservo.pipeline import Layer, PipelineConfig, resolve_config
from soundservo.robot.drive import as_logged, odometry_messages, send_commands
from soundservo.robot.unicycle import Unicycle
from soundservo.sim.approach import desired_distance
from soundservo.sim.scenario import Scenario
from soundservo.sim.truth import truth_messages
from soundservo.stages.capture import CaptureConfig, CaptureStage
from soundservo.stages.distance import DistanceStage
from soundservo.stages.init_cluster import InitClusterConfig, VoiceListener
from soundservo.stages.servo import ServoStage
from soundservo.stages.tdoa import StreamingResampler, TdoaConfig, TdoaStage

__all__ = ["SimRun", "desired_from_goal_pose", "sim_config", "window_blocks"]

_NS = 1_000_000_000


def sim_config(
    scenario: Scenario, *layers: Layer, preset: str | None = None, desired: tuple[float, ...] | None = None
) -> PipelineConfig:
    """The run's configuration: the preset (the scenario's `preset`, or `preset`), the scenario's
    [task.*] tables, then `layers` (a `--config` file, options). The model's d, c and D_x are the
    simulated robot's (`[robot]`, `[room]`): a layer that changes them is an error naming both.
    K = the scenario's sources; `desired` (tau*, s) fills [servo] desired when given."""
    r, path = scenario.robot, scenario.path
    tables: dict[str, Any] = {name: dict(t) for name, t in scenario.task.tables.items()}
    tables["servo"] = {"max_u": r.max_u, "max_omega": r.max_omega, **tables.get("servo", {})}
    if scenario.task.preset is not None:
        tables["preset"] = scenario.task.preset
    fixed = (f"{path} [robot]", {"d": r.d, "c": scenario.room.c, "d_x": r.d_x})
    config = resolve_config((str(path), tables), *layers, preset=preset, fixed=fixed)
    config = config.replace("init_cluster", sources=len(scenario.sources))
    return config if desired is None else config.replace("servo", desired=desired)


def _first_step_at(scenario: Scenario, pose: tuple[float, float, float], seconds: float,
                   tdoa: TdoaConfig, init: InitClusterConfig, rate: int) -> TdoaInit:  # fmt: skip
    """init-cluster on `seconds` of audio rendered with the robot still at `pose` (a fresh room): the
    peaks of its windows, and the audio itself for a voiced anchor, as `soundservo init-cluster` has them."""
    renderer = scenario.renderer(rate=rate)
    capture = CaptureStage(rate, 2, CaptureConfig())
    stage = TdoaStage(tdoa)
    listener = VoiceListener(init)
    block = round(tdoa.frames * tdoa.frame_length * rate)
    peaks: list[TdoaPeaks] = []
    for k in range(math.ceil(seconds * rate / block)):
        y = renderer.render(k * block, block, pose, scenario.source_positions(0.0))
        for audio in capture.push(y):
            listener.listen(audio.record, 0.0, len(peaks) < init.still_count)  # type: ignore[arg-type]  # as the stage
            peaks += [m.record for m in stage.process(audio)]  # type: ignore[misc]
    return listener.result(peaks)


def desired_from_goal_pose(
    scenario: Scenario, tdoa: TdoaConfig, init: InitClusterConfig, rate: int
) -> tuple[float, ...]:
    """tau* as in the paper's experiment b: init-cluster on a recording simulated at the goal pose."""
    if scenario.task.goal_pose is None:
        raise BadInput(f"{scenario.path}: [task] desired = 'from_goal_pose' needs goal_pose")
    # a recording with the robot still at the goal (the paper's): the first step's still windows, no turn
    init = dataclasses.replace(init, sources=len(scenario.sources), desired=True, turn=0.0)
    seconds = 1.25 * init.window_count * tdoa.frames * tdoa.frame_length
    result = _first_step_at(scenario, scenario.task.goal_pose, seconds, tdoa, init, rate)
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

    The configuration is `sim_config`: the preset, the scenario's [task.*] tables, then `layers`
    (`soundservo sim --config` and options); a ready-made `config` replaces all that.

    Args:
        scenario: the scenario (seed included).
        duration: simulated time (s); None = the scenario's.
        layers: config layers on top of the scenario's, [(source name, tables), ...].
        preset: the preset to start from (None: the scenario's, else "default").
        config: a ready-made configuration (its [servo] desired is replaced by the scenario's goal).
        rate: capture rate (Hz).
        initial_tdoa: the tracker's initial TDOAs (s, ascending), e.g. from `init-cluster` on a
            recording; None = the servo stage's own init-cluster on its first windows (the paper).
    """

    scenario: Scenario
    duration: float | None = None
    layers: tuple[Layer, ...] = ()
    preset: str | None = None
    config: PipelineConfig | None = None
    rate: int = 48000
    initial_tdoa: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        s = self.scenario
        k = len(s.sources)
        config = self.config or sim_config(s, *self.layers, preset=self.preset)
        config = config.replace("init_cluster", sources=k)
        if s.task.desired_tdoa is not None:
            self.desired = tuple(s.task.desired_tdoa)
        else:
            self.desired = desired_from_goal_pose(s, config.tdoa, config.init_cluster, self.rate)
        self.config = config.replace("servo", desired=self.desired)
        if config.distance.servo and config.distance.desired is None:  # the distance goal s* from the goal pose
            self.config = self.config.replace("distance", desired=desired_distance(s, config.distance, self.rate))
        c = self.config
        given = None
        if self.initial_tdoa is not None:
            tau = np.asarray(self.initial_tdoa, dtype=np.float64)
            given = TdoaInit(0, tau, np.ones(k), np.zeros(k), 0)
        self.servo = ServoStage(c.servo, c.track, init=given, init_config=c.init_cluster, distance=c.distance)
        self.seconds = self.duration if self.duration is not None else s.task.duration
        r = s.robot
        limits = Limits(c.servo.max_u, c.servo.max_omega)
        self.robot = Unicycle(s.start_pose(), limits, Accel(r.accel_u, r.accel_omega), r.latency)
        self.block = round(c.tdoa.frames * c.tdoa.frame_length * self.rate)
        # labels: ascending true TDOA at the start (the order init-cluster gives them)
        self.labels = np.argsort(s.true_tdoa(s.start_pose(), 0.0), kind="stable")

    @property
    def tdoa(self) -> TdoaConfig:
        return self.config.tdoa  # type: ignore[union-attr]

    def parameters(self) -> dict[str, Any]:
        """The run's metadata: scenario, seed, the preset, the model and every stage's config as used."""
        s = self.scenario
        return {
            "scenario": str(s.path), "seed": s.seed, "duration": self.seconds, "rate": self.rate,
            "desired": list(self.desired),
            "goal_pose": None if s.task.goal_pose is None else list(s.task.goal_pose),
            # the robot's own limits beside the law's (servo.max_omega): analysis's followable lag reads them
            "robot": {"accel_u": s.robot.accel_u, "accel_omega": s.robot.accel_omega, "latency": s.robot.latency},
            **self.config.parameters("tdoa", "distance"),  # type: ignore[union-attr]
            **self.servo.parameters(),
        }  # fmt: skip

    def messages(self) -> Iterator[Message]:
        """Run the loop, yielding every message in time order (audio, peaks, servo, robot, truth)."""
        s, rate, n = self.scenario, self.rate, self.block
        renderer = s.renderer(rate=rate)
        capture = CaptureStage(rate, 2, CaptureConfig())
        # the TDOA stage takes the step's frames as one block: its streaming resampler costs per
        # call, and the peaks are the same (the window boundaries do not depend on the blocking)
        tdoa = TdoaStage(self.tdoa, batch=n)
        # the distance feature, only when the servo stacks it (a paper-a run is unchanged)
        distance = DistanceStage(self.config.distance) if self.servo.approach is not None else None  # type: ignore[union-attr]
        total = math.ceil(self.seconds * rate / n) * n
        for start, length in window_blocks(self.tdoa, rate, capture.config.frame, total):
            tdoa.batch = length  # drain at the step's last frame, which completes its window
            t_mid_ns = ((2 * start + length) * _NS) // (2 * rate)
            odom = self.robot.advance_to(t_mid_ns)
            pose = (odom.x, odom.y, odom.theta)
            sources = s.source_positions(t_mid_ns / _NS)
            yield from truth_messages(s, t_mid_ns, pose, self.labels, self.desired)
            y = s.rig.apply(renderer.render(start, length, pose, sources), start, s.seed)  # the card's faults
            for frame in capture.push(y):
                yield frame  # the ten /audio frames, as a live capture logs them
                if AUDIO in self.servo.topics:
                    self.servo.process(frame)  # the first step listens for a voice
                for d in distance.process(frame) if distance is not None else ():
                    yield d  # /distance before the window's peaks: the servo uses it for this window
                    self.servo.process(d)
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
        odom = self.robot.odometry()
        if odom is not None:
            self.servo.odometry(as_logged(odom))  # the first step's turn reads its heading as the log has it
        yield from odometry_messages(odom, peaks.log_time)
