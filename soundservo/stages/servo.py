"""The servo stage: TDOA peaks in, tracked TDOAs and velocity commands out (the closed loop's brain).

Each window: the tracker (paper III-B/C) predicts the TDOAs with the command it sent for the previous
window and takes the nearest peaks; the task (paper II, eq. 8) turns the tracked TDOAs and their
desired values into (u, omega). Without an init, the stage first runs init-cluster on its own first
windows while commanding zero (the robot must be still for it, paper III-B); with two or more sources
it then commands a slow turn in place (init-cluster's `turn`, the heading read back from the robot's
odometry, `odometry()`), and then starts tracking.

The stage is pure: the command it emits on `/cmd_vel` is the one it feeds back to its prediction, so
`soundservo track` replayed on its log reproduces its `/track` bit for bit. Sending the command to a
robot and logging odometry is the caller's job (`soundservo servo`, the simulator).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soundservo.config import config_dict
from soundservo.errors import BadInput
from soundservo.log import topics
from soundservo.log.records import Audio, CmdVel, Distance, Message, Odometry, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.model import DEFAULT_MODEL, RobotModel, tdoa_jacobian
from soundservo.settings import Settings, derived, run_value, setting
from soundservo.stages.approach import Approach
from soundservo.stages.control import (
    AdaptiveGain,
    Gain,
    Inputs,
    Limits,
    PaperGain,
    Task,
    WhichL,
    pairs_from_track,
    target_motion,
)
from soundservo.stages.distance import DistanceConfig
from soundservo.stages.features import check_tdoa_range
from soundservo.stages.init_cluster import FirstStep, InitClusterConfig
from soundservo.stages.init_cluster.turn import turn_profile
from soundservo.stages.track import Tracker, TrackerConfig, make_tracker, window_dt

TURN_GAIN = 1.0  # 1/s, the first step's turn: heading error (rad) fed back from odometry to omega

__all__ = ["CMD_TOPIC", "INIT_TOPIC", "TRACK_TOPIC", "ServoConfig", "ServoStage"]

PEAKS_TOPIC, TRACK_TOPIC, CMD_TOPIC, INIT_TOPIC = topics.PEAKS, topics.TRACK, topics.CMD_VEL, topics.INIT


class InputsChoice(enum.StrEnum):
    """The inputs the law drives: AUTO is omega for one source, (u, omega) for more (the paper)."""

    AUTO = "auto"
    OMEGA = "omega"
    U_OMEGA = "u-omega"


class GainKind(enum.StrEnum):
    """The gain lambda(||e||_inf): the paper's, ViSP's adaptive form, or a constant."""

    PAPER = "paper"  # gain_scale exp(-gain_rate x)
    ADAPTIVE = "adaptive"  # gain_zero, gain_infinity, gain_slope
    CONSTANT = "constant"  # gain_zero


# The moving-target term's fades (control.target_motion): |de/dt_hat| at most 4e-4 s/s per source (a
# bearing rate of about 0.45 rad/s in front of the pair, A = 0.9 ms; `compensation_reach` ties the bound
# to max_omega instead); faded out over a track's first `compensation_hold` s of prediction (and
# `compensation_sigma`).
COMPENSATION_MAX = 4e-4
# How long ||e||_inf must stay under stop_error before the run ends (s): a few control periods.
STOP_HOLD = 1.0


@dataclass(frozen=True)
class ServoConfig(Settings):
    """Settings of the control law and of the run (the `[servo]` table); docs/design.md, "The control law".

    The default law is the paper's regulator (eq. 8) plus the moving-target term -J^+ de/dt_hat fed by the
    tracker's estimate of each TDOA's own rate (`compensation`); the `paper` preset turns that off.
    """

    desired: tuple[float, ...] = run_value((0.0,), unit="s", help="tau* of each source, in label order.")
    l_hat: float = derived(DEFAULT_MODEL.l_hat, source="model", unit="m", help="l_hat, from [model].")
    d_x: float = derived(DEFAULT_MODEL.d_x, source="model", unit="m", help="D_x, from [model].")
    inputs: InputsChoice = setting(
        InputsChoice.AUTO, paper=InputsChoice.AUTO, help="Inputs driven: auto = omega for one source, u-omega for more."
    )
    use_l: WhichL = setting(
        WhichL.CURRENT, paper=WhichL.CURRENT, help="Where the interaction matrix is evaluated: current, goal or mean."
    )
    gain: GainKind = setting(
        GainKind.PAPER, paper=GainKind.PAPER, help="lambda(x): paper (scale exp(-rate x)), adaptive (ViSP), constant."
    )
    gain_scale: float = setting(5.0, paper=5.0, unit="1/s", gt=0, help="Paper gain: lambda at zero error.")
    gain_rate: float = setting(4000.0, paper=4000.0, unit="1/s", ge=0, help="Paper gain: decay with ||e||_inf (s).")
    gain_zero: float = setting(
        5.0, paper=5.0, unit="1/s", gt=0, help="Adaptive gain at zero error (constant: the gain)."
    )
    gain_infinity: float = setting(0.5, paper=0.5, unit="1/s", gt=0, help="Adaptive gain at a large error.")
    gain_slope: float = setting(20000.0, paper=20000.0, unit="1/s^2", gt=0, help="Adaptive gain's slope at zero error.")
    max_u: float = setting(0.3, paper=0.3, unit="m/s", gt=0, help="Largest |u|; the command is scaled into the limits.")
    max_omega: float = setting(math.radians(45), paper=math.radians(45), unit="rad/s", gt=0, help="Largest |omega|.")
    integral_gain: float = setting(0.0, paper=0.0, unit="1/s^2", ge=0, help="k_i of the integral term (0 = off).")
    stop_error: float | None = setting(
        None, paper=None, unit="s", gt=0, help="End the run once ||e||_inf stays below this for 1 s; off = never."
    )
    hold_when_lost: bool = setting(True, paper=True, help="Command zero while any source is lost (predicted blind).")
    compensation: bool = setting(True, paper=False, help="The moving-target term: feed the sources' own rates forward.")
    compensation_ahead: float | None = setting(
        None, paper=None, unit="s", gt=0, help="Error ahead of the source's motion at which the term lets go."
    )
    compensation_shrink: bool = setting(
        True, paper=False, help="Scale each rate r by r^2 / (r^2 + sigma^2): no jitter from a still source."
    )
    compensation_gain: float = setting(1.0, paper=1.0, ge=0, le=1, help="Share of the rate fed forward.")
    compensation_reach: float | None = setting(
        None, paper=None, ge=0, help="Bound the term at this share of the rate a max_omega turn gives (off: 4e-4 s/s)."
    )
    compensation_sigma: float | None = setting(
        1.5e-4,
        paper=1.5e-4,
        unit="s/s",
        gt=0,
        help="Rate spread where the term starts to fade, gone at twice it (off: never).",
    )
    compensation_hold: float = setting(
        0.5, paper=0.5, unit="s", gt=0, help="Prediction time over which the term fades out (a silence of the source)."
    )
    compensation_significance: float = setting(
        0.0, paper=0.0, unit="sigma", ge=0, help="No term below |r| = z sigma, whole from 2 z sigma (0 = off)."
    )

    def validate(self) -> None:
        if not self.desired:
            raise ValueError("desired needs one TDOA per source")
        if self.l_hat <= 0:
            raise ValueError(f"l_hat must be > 0 m, got {self.l_hat}")

    def make_gain(self) -> Gain:
        """The gain lambda(||e||_inf) this config names."""
        if self.gain == "paper":
            return PaperGain(self.gain_scale, self.gain_rate)
        if self.gain == "constant":
            return AdaptiveGain.constant(self.gain_zero)
        return AdaptiveGain(self.gain_zero, self.gain_infinity, self.gain_slope)

    @property
    def limits(self) -> Limits:
        return Limits(self.max_u, self.max_omega)


@dataclass
class ServoStage:
    """Stage `/tdoa/peaks` -> `/track`, `/cmd_vel` (and `/tdoa/init` when it initialises itself).

    Args:
        config: the control law's parameters (desired TDOAs included).
        tracker_config: the tracker's (shared with `soundservo track`).
        init: the initial TDOAs (from `init-cluster`); None = cluster the first windows.
        init_config: used when init is None.
        distance: the distance task (`stages.approach`): with distance.servo on, the stage
            also takes `/distance` and stacks that feature with the TDOA; None or off = the paper's task.
    """

    config: ServoConfig = field(default_factory=ServoConfig)
    tracker_config: TrackerConfig = field(default_factory=TrackerConfig)
    init: TdoaInit | None = None
    init_config: InitClusterConfig | None = None
    name: str = "servo"
    topics: frozenset[str] = frozenset({PEAKS_TOPIC})
    distance: DistanceConfig | None = None

    def __post_init__(self) -> None:
        self.approach = Approach(self.distance) if self.distance is not None and self.distance.servo else None
        if self.approach is not None:
            self.topics = self.topics | {topics.DISTANCE}
        k = len(self.config.desired)
        if self.init is not None and self.init.tdoa.size != k:
            raise BadInput(f"the init holds {self.init.tdoa.size} TDOA(s) but {k} desired value(s) were given")
        if self.init_config is None:
            self.init_config = InitClusterConfig(sources=k, rate=self.tracker_config.rate)
        elif self.init_config.sources != k:
            raise BadInput(f"init-cluster is set for {self.init_config.sources} sources, desired values for {k}")
        self._init_given = self.init is not None
        self._first = FirstStep(self.init_config)  # its own first step, when no init was given
        if not self._init_given and self.init_config.listens:  # the first step also listens (voice, onsets)
            self.topics = self.topics | {topics.AUDIO}
        self.tracker: Tracker | None = None
        self._previous: int | None = None
        self._cmd = CmdVel(0.0, 0.0)
        self._integral: np.ndarray | None = None
        self._small_since: int | None = None
        self.done = False
        self.windows = 0
        self.last_error: np.ndarray | None = None
        self.last_feedforward: np.ndarray | None = None  # de/dt_hat (s/s) the law used, None = off
        self._robot = RobotModel(d_x=self.config.d_x, l_hat=self.config.l_hat)
        self._gain = self.config.make_gain()

    @property
    def writes(self) -> frozenset[str]:
        """Its topics, with the robot's odometry the CLI adds; `/tdoa/init` only when it clusters itself."""
        own = {TRACK_TOPIC, CMD_TOPIC, topics.ODOM, topics.TF}
        return frozenset(own if self._init_given else {*own, INIT_TOPIC})

    def process(self, msg: Message) -> list[Message]:
        peaks = msg.record
        if isinstance(peaks, Audio):
            if self.init is None:
                self._first.audio(peaks)
            return []
        if isinstance(peaks, Distance) and self.approach is not None:
            self.approach.observe(peaks)
            return []
        if not isinstance(peaks, TdoaPeaks):
            return []
        self.windows += 1
        if self.tracker is None:
            out = self._initialise(msg.log_time, peaks)
            if self.tracker is None:
                return [*out, Message(CMD_TOPIC, msg.log_time, self._cmd)]
        else:
            out = []
        dt = window_dt(self._previous, peaks.stamp)
        track = self.tracker.step(peaks, self._cmd, dt)
        self._previous = peaks.stamp
        self._cmd = self._command(track, peaks, dt)
        return [*out, Message(TRACK_TOPIC, msg.log_time, track), Message(CMD_TOPIC, msg.log_time, self._cmd)]

    def _initialise(self, t: int, peaks: TdoaPeaks) -> list[Message]:
        if self.init is None:
            if not self._first.window(peaks):
                self._previous = peaks.stamp
                self._cmd = self._turn_command()
                return []
            self.init = self._first.result()
            self.topics = self.topics - {topics.AUDIO}  # heard enough: the run no longer decodes /audio
            out = [Message(INIT_TOPIC, t, self.init)]
        else:
            out = []
        check_tdoa_range(self.config.desired, peaks.a)
        self.tracker = make_tracker(self.init, self.tracker_config, desired=np.array(self.config.desired), a=peaks.a)
        return out

    def odometry(self, odom: Odometry) -> None:
        """The robot's odometry after a command (the caller's, as it logs /odom): the first step's turn
        in place reads its heading from it."""
        if self.init is None:
            self._first.odometry(odom)

    def _turn_command(self) -> CmdVel:
        """The first step's command after its latest window: zero while it listens still, then the turn
        in place (`init_cluster.turn.turn_profile`, its heading error from odometry fed back)."""
        c, windows = self._first.config, self._first.windows
        done = len(windows) - c.still_count
        if not c.turning or done < 0:
            return CmdVel(0.0, 0.0)
        period = (windows[-1].stamp - windows[0].stamp) * 1e-9 / max(len(windows) - 1, 1)
        target, rate = turn_profile(done / c.turn_windows, math.radians(c.turn), c.turn_windows * period)
        omega = rate + TURN_GAIN * (target - self._first.heading.delta)
        return CmdVel(0.0, float(np.clip(omega, -self.config.max_omega, self.config.max_omega)))

    def _command(self, track: TdoaTrack, peaks: TdoaPeaks, dt: float) -> CmdVel:
        """The law's command for this window; dt (s) since the previous one (for the integral)."""
        if self.done or (self.config.hold_when_lost and bool(np.any(self.tracker.lost))):  # type: ignore[union-attr]
            self.last_feedforward = None
            return CmdVel(0.0, 0.0)
        c = self.config
        task = Task(
            pairs_from_track(track, peaks.a, c.l_hat), gain=self._gain, use_l=WhichL(c.use_l),
            inputs=None if c.inputs == "auto" else Inputs(c.inputs), limits=c.limits,
            integral_gain=c.integral_gain,
        )  # fmt: skip
        ff = self._feedforward(task.error(), track.tdoa, peaks.a, dt)
        step = task.step(self._robot, integral=self._integral, feedforward=ff)
        if c.integral_gain > 0:
            self._integral = task.integrate(self._integral, step, dt)
        self.last_error = step.error
        self.last_feedforward = None if not c.compensation else step.feedforward
        if self._stop_reached(float(np.max(np.abs(step.error))), peaks.stamp):
            self.done = True
            return CmdVel(0.0, 0.0)
        if self.approach is not None:  # face the speaker, then approach to the goal distance
            return self.approach.command(step, float(track.tdoa[0]), peaks.a, self._robot, c.limits)
        return CmdVel(*step.command)

    def _feedforward(self, error: np.ndarray, tau: np.ndarray, a: float, dt: float) -> np.ndarray | None:
        """de/dt_hat (s/s) of the moving-target term, None when off. tau* is constant, so the error's
        own rate is the TDOA's: the tracker's source-rate state, bounded and faded (target_motion)."""
        c = self.config
        if not c.compensation:
            return None
        rate, sigma, windows = self.tracker.source_motion()  # type: ignore[union-attr]
        limit: float | np.ndarray = COMPENSATION_MAX
        if c.compensation_reach is not None:  # the rate a turn at max_omega gives each TDOA, |J_omega| max_omega
            j_omega = tdoa_jacobian(np.clip(tau, -a, a), a, c.l_hat, c.d_x)[:, 1]
            limit = c.compensation_reach * c.max_omega * np.abs(j_omega)
        sigma_ref = math.inf if c.compensation_sigma is None else c.compensation_sigma
        return target_motion(rate, sigma, windows * dt, limit=limit, sigma_ref=sigma_ref,
                             hold=c.compensation_hold, error=error,
                             ahead=math.inf if c.compensation_ahead is None else c.compensation_ahead,
                             shrink=c.compensation_shrink, gain=c.compensation_gain,
                             significance=c.compensation_significance)  # fmt: skip

    def applied(self, cmd: CmdVel) -> None:
        """The command the robot was actually sent for this window (after its own rounding): the
        next prediction uses it, so that the log's /cmd_vel replays the same /track."""
        self._cmd = cmd

    def _stop_reached(self, err: float, stamp: int) -> bool:
        if self.config.stop_error is None or err >= self.config.stop_error:
            self._small_since = None
            return False
        self._small_since = stamp if self._small_since is None else self._small_since
        return (stamp - self._small_since) * 1e-9 >= STOP_HOLD

    def finish(self) -> list[Message]:
        return []

    def parameters(self) -> dict[str, Any]:
        return {
            "servo": config_dict(self.config),
            "track": config_dict(self.tracker_config),
            "init": None if self.init is None else self.init.tdoa.tolist(),
            "init_cluster": config_dict(self.init_config),
        }
