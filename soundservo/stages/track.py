"""The tracker's stage: follow each source's TDOA through the GCC-PHAT peaks while the robot moves.

Paper sections III-B and III-C. Each window the TDOAs are predicted with equation 21 from the command
applied since the previous window, then corrected from the window's `/tdoa/peaks` by one filter of
`soundservo.stages.trackers`, chosen by `[track] filter`: "paper" (the nearest peak), "alpha-beta",
"kalman" or "grid" (the default; docs/design.md, "The tracker"). `servo` and the offline `TrackStage` share
the trackers and the command rule, so replaying a servo log gives its `/track` bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from soundservo.errors import BadInput
from soundservo.log import topics
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks
from soundservo.model import DEFAULT_MODEL
from soundservo.settings import Settings, declarations, derived, group, setting
from soundservo.stages.trackers import (
    TRACKERS,
    AlphaBetaConfig,
    GridConfig,
    KalmanConfig,
    NearestConfig,
    Tracker,
    make_tracker,
)

__all__ = ["TRACKERS", "TrackStage", "Tracker", "TrackerConfig", "make_tracker", "window_dt"]


@dataclass(frozen=True)
class TrackerConfig(Settings):
    """The [track] table: what every filter uses, the filter's name, and each filter's own table.

    Widths are in samples at `rate` (seconds = samples / rate).
    """

    gate: float = setting(
        2.5, paper=1.5, unit="samples", gt=0, help="Half-width of each source's gate around its prediction (samples)."
    )
    rate: float = derived(16000.0, source="tdoa", help="The processing rate the widths are counted at (Hz).")
    l_hat: float = derived(DEFAULT_MODEL.l_hat, source="model", help="Approximated source range l_hat of eq. 21 (m).")
    d_x: float = derived(DEFAULT_MODEL.d_x, source="model", help="Microphone midpoint ahead of the drive axle D_x (m).")
    filter: str = setting(
        "grid", paper="paper", help="The filter: paper (the nearest peak), alpha-beta, kalman or grid (a Bayes grid)."
    )
    min_score: float = setting(
        0.35, paper=0.0, ge=0, help="GCC-PHAT score below which a peak is no evidence (0: every peak counts)."
    )
    # the P3-DX firmware's TransAccel / RotAccel and the scenarios' 50 ms (measured)
    ego_latency: float = setting(
        0.05, paper=0.0, unit="s", ge=0, help="Delay from a command to the robot acting on it, in eq. 21's input (s)."
    )
    ego_accel_u: float | None = setting(
        0.3, paper=None, unit="m/s^2", gt=0, help="The robot's linear acceleration limit in eq. 21's input (off: none)."
    )
    ego_accel_omega: float | None = setting(
        math.radians(100),
        paper=None,
        unit="rad/s^2",
        gt=0,
        help="The robot's angular acceleration limit in eq. 21's input (off: none).",
    )
    nearest: NearestConfig = group(NearestConfig, help="The nearest-peak association of paper, alpha-beta, kalman.")
    alpha_beta: AlphaBetaConfig = group(AlphaBetaConfig, help="The alpha-beta filter.")
    kalman: KalmanConfig = group(KalmanConfig, help="The Kalman filter.")
    grid: GridConfig = group(GridConfig, help="The grid filter (a histogram Bayes filter).")

    def validate(self) -> None:
        if self.filter not in TRACKERS:
            choices = ", ".join(repr(name) for name in TRACKERS)
            raise BadInput(f"filter: expected one of {choices}, got {self.filter!r}")
        # derived values are checked in their own table; here for a config built in code
        if not (self.rate > 0 and self.l_hat > 0):
            raise BadInput(f"rate and l_hat must be positive, got {self.rate}, {self.l_hat}")
        for f in fields(self):  # a group given as a mapping in code would fail later, far from here
            kind = f.default_factory
            if declarations(TrackerConfig)[f.name].kind == "group" and not isinstance(getattr(self, f.name), kind):  # type: ignore[arg-type]
                raise BadInput(f"{f.name} must be a {kind.__name__} (the [track.{f.name}] table)")  # type: ignore[union-attr]


def window_dt(previous_stamp: int | None, stamp: int) -> float:
    """T_e (s) between two windows' stamps (ns); 0 for the first window."""
    return 0.0 if previous_stamp is None else (stamp - previous_stamp) * 1e-9


class TrackStage:
    """Stage: consume `/tdoa/peaks` and `/cmd_vel`, emit one `/track` per window.

    The command used for a window is the latest `/cmd_vel` whose log time is before the window's end
    (a command stamped at a window's end was computed from that window and applies to the next one).

    `start` (ns): windows stamped before it are not tracked (no `/track`), only their stamps are kept
    for dt. Replaying a servo log whose init was clustered from its own first windows needs
    start = init.stamp: servo begins tracking at the window that completed the init.

    Attributes:
        lost_events: how many times a source became lost (the CLI warns when it is not 0).
        lost_windows: windows in which at least one source was lost.
    """

    name = "track"
    writes = frozenset({topics.TRACK})  # before `topics` names the class attribute below
    topics = frozenset({topics.PEAKS, topics.CMD_VEL})

    def __init__(
        self,
        init: TdoaInit,
        desired: TdoaInit | Sequence[float] | np.ndarray | None = None,
        config: TrackerConfig | None = None,
        *,
        start: int | None = None,
    ) -> None:
        self.init = init
        self.start = start
        self.config = config or TrackerConfig()
        self.tracker: Tracker = make_tracker(init, self.config, desired=desired)
        self._cmd: CmdVel | None = None
        self._pending: list[tuple[int, CmdVel]] = []
        self._previous: int | None = None
        self._max_peaks = 0
        self.windows = 0
        self._before_start = 0  # windows stamped before `start` (not tracked)
        self.lost_events = 0
        self.lost_windows = 0

    @property
    def lost(self) -> np.ndarray:
        """Per source: lost now."""
        return self.tracker.lost

    def process(self, msg: Message) -> list[Message]:
        rec = msg.record
        if isinstance(rec, CmdVel):
            self._pending.append((msg.log_time, rec))
            return []
        if not isinstance(rec, TdoaPeaks):
            return []
        self._apply_commands_before(msg.log_time)
        self._max_peaks = max(self._max_peaks, rec.tdoa.size)
        if self.start is not None and rec.stamp < self.start:
            self._previous = rec.stamp
            self._before_start += 1
            return []
        was_lost = self.tracker.lost
        track = self.tracker.step(rec, self._cmd, window_dt(self._previous, rec.stamp))
        self._previous = rec.stamp
        self.windows += 1
        self.lost_events += int(np.sum(self.tracker.lost & ~was_lost))
        self.lost_windows += int(np.any(self.tracker.lost))
        return [Message(topics.TRACK, msg.log_time, track)]

    def _apply_commands_before(self, t: int) -> None:
        while self._pending and self._pending[0][0] < t:
            self._cmd = self._pending.pop(0)[1]

    def finish(self) -> list[Message]:
        if self.windows == 0 and self._before_start:
            raise BadInput(
                f"its {self._before_start} /tdoa/peaks messages all come before the init's stamp "
                f"({self.start * 1e-9:.3f} s), where tracking starts: nothing to track (a log cut short?)"
            )
        if self.windows == 0:
            raise BadInput("no /tdoa/peaks messages in the input")
        if 0 < self._max_peaks < self.tracker.k:  # all windows gated says nothing about p
            raise BadInput(f"{self.tracker.k} sources but at most {self._max_peaks} peaks per window (K > p)")
        return []

    def parameters(self) -> dict[str, Any]:
        return {
            **asdict(self.config),
            "init": self.init.tdoa.tolist(),
            "start": self.start,
            "desired": [None if np.isnan(v) else float(v) for v in self.tracker.desired],
        }
