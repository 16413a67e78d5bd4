"""Simulation scenarios: a TOML file read into frozen, validated dataclasses.

Layout of a scenario file (every key is listed in `data/scenarios/paper-a.toml`, with comments; a
source that pauses, `spurts`, in `pauses.toml`):

    seed = 1                      # one seed for every random draw (heading, signals, noise, tail)
    description = "..."
    [room]    size (m, 3), rt60 (s), snr_db, air_absorption
    [robot]   position (m), heading_deg (number or "random"), d_x, d, mic_height (m), max_u (m/s),
              max_omega_deg (deg/s), accel_u (m/s^2), accel_omega_deg (deg/s^2), latency (s)
    [[source]]  name, signal (a path relative to the file, or "bursts", "white", "fan", "ventilation"),
                level_db, height (m), position (m), start_time (s: still until then),
                spurts ([on s, off s]: heard for on, then silent for off, repeated from t = 0)
      [[source.waypoint]]  position (m), speed (m/s, to reach it), pause (s, still there after)
    [[noise]]   name, kind ("fan", "ventilation", "white", "bursts") or signal (a path), level_db,
                position (m), height (m), frame ("room" or "robot": a robot-frame noise moves with it)
    preset = "default"            # the stages' preset (`soundservo presets`); --preset replaces it
    [rig]     swapped (bool: channel 0 carries the right microphone), dead (0 or 1: that channel carries
              only the sound card's own noise), gain_db ([left, right] dB: input gain, +30 clips speech)
    [task]    duration (s), desired ("tdoa" or "from_goal_pose"), desired_tdoa_us (one per source),
              goal_pose ([x m, y m, heading deg]); and the stage tables on top of the preset, in the
              shape of a --config file: [task.servo], [task.tdoa], [task.track], [task.init_cluster],
              [task.model] (l_hat only: d, c and D_x are the simulated robot's, [robot] and [room])

Any problem raises `BadInput` naming the file and the key ("paper-a.toml: [room] rt60: must be > 0").
Unknown keys are errors too, so that a typo does not silently fall back to a default.

Random heading: with heading_deg = "random" the start heading is uniform in [-180, 180) deg, drawn from
`numpy.random.default_rng([seed, 100])`; `--seed` replaces the file's seed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from soundservo.errors import BadInput
from soundservo.model import DEFAULT_MODEL
from soundservo.sim.acoustics import Emitter, Renderer, RenderOptions, RoomModel
from soundservo.sim.geometry import exact_tdoa
from soundservo.sim.signals import NOISE_KINDS, LoopedSignal, file_signal, gated

__all__ = [
    "Motion",
    "NoiseSpec",
    "RigSpec",
    "RobotSpec",
    "Scenario",
    "SignalSpec",
    "SourceSpec",
    "TaskSpec",
    "Waypoint",
    "load_scenario",
    "parse_scenario",
]

_ROBOT_MARGIN = 0.2  # m: the robot's drive axle must start this far from the walls (P3-DX radius ~0.25)


# ------------------------------------------------------------------------------------------- values


@dataclass(frozen=True)
class Waypoint:
    """A point the source walks to (m), at `speed` (m/s), then stays still `pause` (s)."""

    position: tuple[float, float]
    speed: float
    pause: float = 0.0


@dataclass(frozen=True)
class Motion:
    """Piecewise-linear motion: still at `start` until `start_time` (s), then through the waypoints.

    After the last waypoint the source stays there.
    """

    start: tuple[float, float]
    waypoints: tuple[Waypoint, ...] = ()
    start_time: float = 0.0
    _knots: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        times, points = [0.0, self.start_time], [self.start, self.start]
        for w in self.waypoints:
            t = times[-1] + math.dist(points[-1], w.position) / w.speed
            times += [t, t + w.pause]
            points += [w.position, w.position]
        object.__setattr__(self, "_knots", (np.asarray(times), np.asarray(points, dtype=np.float64)))

    @property
    def end_time(self) -> float:
        """Time (s) after which the source is still for good."""
        return float(self._knots[0][-1])

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Position (m) at time t (s): shape (2,), or (n, 2) for an array of n times."""
        times, pts = self._knots
        tt = np.asarray(t, dtype=np.float64)
        return np.stack([np.interp(tt, times, pts[:, 0]), np.interp(tt, times, pts[:, 1])], axis=-1)


@dataclass(frozen=True)
class SignalSpec:
    """What an emitter plays: a generated `kind` ("bursts", "white", "fan", "ventilation") or a `path`."""

    kind: str
    path: Path | None = None

    def make(self, rate: int, seed: int) -> LoopedSignal:
        """The signal at `rate` (Hz); random kinds are drawn with `seed`."""
        if self.path is not None:
            return file_signal(self.path, rate)
        return NOISE_KINDS[self.kind](rate, seed)


@dataclass(frozen=True)
class SourceSpec:
    """A target source: its signal, emitted level (dB), height (m) and motion in the room; `spurts`
    (on s, off s): heard for on, then silent for off, repeated from t = 0 (None: always heard)."""

    name: str
    signal: SignalSpec
    level_db: float
    height: float
    motion: Motion
    spurts: tuple[float, float] | None = None

    def make(self, rate: int, seed: int) -> LoopedSignal:
        """The signal it emits at `rate` (Hz), silent between spurts."""
        signal = self.signal.make(rate, seed)
        return signal if self.spurts is None else gated(signal, *self.spurts)


@dataclass(frozen=True)
class NoiseSpec:
    """A disturbing source, still in the room frame, or fixed on the robot when frame == "robot"."""

    name: str
    signal: SignalSpec
    level_db: float
    position: tuple[float, float]
    height: float
    frame: Literal["room", "robot"] = "room"


@dataclass(frozen=True)
class RobotSpec:
    """The simulated robot (SI units; angles in rad).

    Attributes:
        position: start of the drive axle (m). heading: start heading (rad), None for random.
        d_x: microphone midpoint ahead of the axle (m). d: microphone spacing (m).
        mic_height: microphones above the floor (m). max_u, max_omega: velocity limits (m/s, rad/s).
        accel_u, accel_omega: acceleration limits (m/s^2, rad/s^2). latency: command latency (s).
    """

    position: tuple[float, float]
    heading: float | None
    d_x: float = DEFAULT_MODEL.d_x
    d: float = DEFAULT_MODEL.d
    mic_height: float = 0.5
    max_u: float = 0.3
    max_omega: float = math.radians(45)
    accel_u: float = 0.3
    accel_omega: float = math.radians(100)
    latency: float = 0.05

    def start_pose(self, seed: int) -> tuple[float, float, float]:
        """(x m, y m, theta rad); a random heading is uniform in [-pi, pi) from default_rng([seed, 100])."""
        th = self.heading
        if th is None:
            th = float(np.random.default_rng([seed, 100]).uniform(-math.pi, math.pi))
        return (self.position[0], self.position[1], th)


@dataclass(frozen=True)
class RigSpec:
    """The sound card as the robot's user wired it: the faults `soundservo check` must find.

    Attributes:
        swapped: channel 0 carries the right microphone. dead: the channel (0 or 1) that carries only
            the card's own noise (1 LSB RMS), None for none. gain_db: input gain of each channel (dB),
            applied before the conversion to int16, which clips.
    """

    swapped: bool = False
    dead: int | None = None
    gain_db: tuple[float, float] = (0.0, 0.0)

    @property
    def faulty(self) -> bool:
        return self.swapped or self.dead is not None or self.gain_db != (0.0, 0.0)

    def apply(self, y: np.ndarray, start: int, seed: int) -> np.ndarray:
        """The block `y` (n, 2) from sample `start` as the card delivers it (`y` itself when no fault)."""
        if not self.faulty:
            return y
        out = y * (10.0 ** (np.asarray(self.gain_db) / 20.0))[None, :]
        if self.dead is not None:
            card = np.random.default_rng([seed, 300, start]).standard_normal(len(y))
            out[:, self.dead] = card / 32768.0
        return out[:, ::-1] if self.swapped else out


@dataclass(frozen=True)
class TaskSpec:
    """What the controller must do.

    Attributes:
        duration: simulated time (s).
        desired_tdoa: tau* of each source (s), or None when taken from a recording at `goal_pose`.
        goal_pose: (x m, y m, theta rad) where tau* is measured, for desired = "from_goal_pose"; with
            desired = "tdoa" it may be given too, for the distance feature's s*.
        tables: the stage tables ([task.servo], [task.tdoa], ...) as written, by config table name
            ("servo", "tdoa", "track", "init_cluster", "model", "distance"); checked when the file is loaded.
        preset: the file's `preset` (None: not given).
    """

    duration: float
    desired_tdoa: tuple[float, ...] | None
    goal_pose: tuple[float, float, float] | None
    tables: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))
    preset: str | None = None


@dataclass(frozen=True)
class Scenario:
    """A whole scenario, as read from `path`. `seed` may be replaced (`dataclasses.replace`)."""

    path: Path
    description: str
    seed: int
    room: RoomModel
    sources: tuple[SourceSpec, ...]
    noises: tuple[NoiseSpec, ...]
    robot: RobotSpec
    task: TaskSpec
    rig: RigSpec = RigSpec()

    @property
    def name(self) -> str:
        return self.path.stem

    def start_pose(self) -> tuple[float, float, float]:
        return self.robot.start_pose(self.seed)

    def source_positions(self, t: float) -> np.ndarray:
        """(n_sources, 2) positions (m) of the target sources at time t (s), scenario order."""
        return np.stack([s.motion.position(t) for s in self.sources]).reshape(-1, 2)

    def true_tdoa(self, pose: tuple[float, float, float], t: float) -> np.ndarray:
        """Exact TDOA (s) of every target source at time t (s) for the robot at `pose` (3D heights)."""
        dz = np.array([s.height for s in self.sources]) - self.robot.mic_height
        r = self.robot
        return exact_tdoa(pose, self.source_positions(t), r.d_x, r.d, self.room.c, dz=dz)

    def renderer(self, *, rate: int = 48000, options: RenderOptions | None = None) -> Renderer:
        """A `Renderer` for this scenario; signals are drawn from the scenario seed."""
        sources = [
            Emitter(s.make(rate, _seed(self.seed, i)), s.level_db, s.height, None, False, True)
            for i, s in enumerate(self.sources)
        ]
        noises = [
            Emitter(
                n.signal.make(rate, _seed(self.seed, len(sources) + i)),
                n.level_db,
                n.height,
                n.position,
                n.frame == "robot",
                False,
            )
            for i, n in enumerate(self.noises)
        ]
        r = self.robot
        return Renderer(
            self.room, sources, noises, d_x=r.d_x, d=r.d, mic_height=r.mic_height, rate=rate,
            seed=self.seed, options=options,
        )  # fmt: skip


def _seed(seed: int, emitter: int) -> int:
    """An independent seed for each emitter's signal, derived from the scenario seed."""
    return int(np.random.SeedSequence([seed, 200 + emitter]).generate_state(1)[0])


# ------------------------------------------------------------------------------------------- parsing


_REQUIRED: Any = object()


def _is_number(x: object) -> bool:
    return not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x)


class _Table:
    """One TOML table being read: typed getters that name the file and key on error, then `done()`."""

    def __init__(self, data: object, where: str, path: Path) -> None:
        self.where, self.path = where, path
        if not isinstance(data, Mapping):
            raise self._error("", f"must be a table, got {type(data).__name__}")
        self.data, self.seen = data, set()

    def _error(self, key: str, msg: str) -> BadInput:
        at = f"[{self.where}] " if self.where else ""
        return BadInput(f"{self.path}: {at}{key}: {msg}" if key else f"{self.path}: {at}{msg}")

    def fail(self, key: str, msg: str) -> BadInput:
        return self._error(key, msg)

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise self._error(key, "missing")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = _REQUIRED, *, lo: float = -math.inf, positive: bool = False) -> float:
        v = self.raw(key, default)
        if not _is_number(v):
            raise self._error(key, f"must be a number, got {v!r}")
        if positive and v <= 0:
            raise self._error(key, f"must be > 0, got {v!r}")
        if v < lo:
            raise self._error(key, f"must be >= {lo}, got {v!r}")
        return float(v)

    def integer(self, key: str, default: Any = _REQUIRED) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise self._error(key, f"must be an integer >= 0, got {v!r}")
        return v

    def boolean(self, key: str, default: Any = _REQUIRED) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self._error(key, f"must be true or false, got {v!r}")
        return v

    def string(self, key: str, default: Any = _REQUIRED, *, choices: tuple[str, ...] = ()) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str) or (choices and v not in choices):
            want = " or ".join(repr(c) for c in choices) if choices else "a string"
            raise self._error(key, f"must be {want}, got {v!r}")
        return v

    def vector(self, key: str, n: int, default: Any = _REQUIRED) -> tuple[float, ...]:
        v = self.raw(key, default)
        ok = isinstance(v, list | tuple) and len(v) == n
        if not ok or not all(_is_number(x) for x in v):
            raise self._error(key, f"must be {n} numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def table(self, key: str) -> _Table:
        where = f"{self.where}.{key}" if self.where else key
        return _Table(self.raw(key, {}), where, self.path)

    def tables(self, key: str) -> list[_Table]:
        v = self.raw(key, [])
        where = f"{self.where}.{key}" if self.where else key
        if not isinstance(v, list):
            raise self._error(key, "must be an array of tables ([[...]])")
        return [_Table(t, f"{where} {i + 1}", self.path) for i, t in enumerate(v)]

    def done(self) -> None:
        extra = sorted(set(self.data) - self.seen, key=str)
        if extra:
            raise self._error(str(extra[0]), "unknown key")


def _inside(t: _Table, key: str, xy: tuple[float, ...], room: RoomModel, margin: float = 0.0) -> None:
    lx, ly, _ = room.size
    if not (margin < xy[0] < lx - margin and margin < xy[1] < ly - margin):
        where = f" (at least {margin} m from the walls)" if margin else ""
        raise t.fail(key, f"{list(xy)} is outside the room {list(room.size)} m{where}")


def _height(t: _Table, key: str, default: float, room: RoomModel) -> float:
    h = t.number(key, default)
    if not 0.0 < h < room.size[2]:
        raise t.fail(key, f"must be inside the room's height (0, {room.size[2]}) m, got {h}")
    return h


def _signal(t: _Table, key: str, value: str) -> SignalSpec:
    if value in NOISE_KINDS:
        return SignalSpec(value)
    p = (t.path.parent / value).resolve()
    if not p.is_file():
        raise t.fail(key, f"no such file {p} (nor a generated kind: {', '.join(NOISE_KINDS)})")
    return SignalSpec("file", p)


def _room(t: _Table) -> RoomModel:
    size = t.vector("size", 3)
    if min(size) <= 0:
        raise t.fail("size", f"must be 3 positive lengths (m), got {list(size)}")
    rt60 = t.number("rt60", positive=True)
    snr, air = t.number("snr_db"), t.boolean("air_absorption", True)
    try:
        room = RoomModel(size, rt60, snr, air)  # type: ignore[arg-type]
    except BadInput as err:
        raise t.fail("rt60", str(err)) from err
    t.done()
    return room


def _motion(t: _Table, room: RoomModel) -> Motion:
    start = t.vector("position", 2)
    _inside(t, "position", start, room)
    waypoints = []
    for w in t.tables("waypoint"):
        p = w.vector("position", 2)
        _inside(w, "position", p, room)
        waypoints.append(Waypoint(p, w.number("speed", positive=True), w.number("pause", 0.0, lo=0.0)))
        w.done()
    return Motion(start, tuple(waypoints), t.number("start_time", 0.0, lo=0.0))  # type: ignore[arg-type]


def _source(t: _Table, i: int, room: RoomModel) -> SourceSpec:
    name = t.string("name", f"source{i}")
    sig = _signal(t, "signal", t.string("signal"))
    spurts = t.vector("spurts", 2, None) if "spurts" in t.data else None
    if spurts is not None and (spurts[0] <= 0 or spurts[1] < 0):
        raise t.fail("spurts", f"must be [on > 0, off >= 0] s, got {list(spurts)}")
    level, height = t.number("level_db", 0.0), _height(t, "height", 1.2, room)
    spec = SourceSpec(name, sig, level, height, _motion(t, room), spurts)  # type: ignore[arg-type]
    t.done()
    return spec


def _noise(t: _Table, i: int, room: RoomModel) -> NoiseSpec:
    name = t.string("name", f"noise{i}")
    if "signal" in t.data:
        sig = _signal(t, "signal", t.string("signal"))
    else:
        sig = SignalSpec(t.string("kind", choices=tuple(NOISE_KINDS)))
    frame = t.string("frame", "room", choices=("room", "robot"))
    pos = t.vector("position", 2)
    if frame == "room":
        _inside(t, "position", pos, room)
    elif math.hypot(*pos) > 1.0:
        raise t.fail("position", f"a noise on the robot must be within 1 m of the axle, got {list(pos)}")
    spec = NoiseSpec(name, sig, t.number("level_db", 0.0), pos, _height(t, "height", 1.0, room), frame)  # type: ignore[arg-type]
    t.done()
    return spec


def _robot(t: _Table, room: RoomModel) -> RobotSpec:
    pos = t.vector("position", 2)
    _inside(t, "position", pos, room, _ROBOT_MARGIN)
    h = t.raw("heading_deg", "random")
    heading = None if h == "random" else math.radians(t.number("heading_deg"))
    spec = RobotSpec(
        pos,  # type: ignore[arg-type]
        heading,
        d_x=t.number("d_x", DEFAULT_MODEL.d_x),
        d=t.number("d", DEFAULT_MODEL.d, positive=True),
        mic_height=_height(t, "mic_height", 0.5, room),
        max_u=t.number("max_u", 0.3, positive=True),
        max_omega=math.radians(t.number("max_omega_deg", 45.0, positive=True)),
        accel_u=t.number("accel_u", 0.3, positive=True),
        accel_omega=math.radians(t.number("accel_omega_deg", 100.0, positive=True)),
        latency=t.number("latency", 0.05, lo=0.0),
    )
    t.done()
    return spec


def _rig(t: _Table) -> RigSpec:
    dead = t.raw("dead", None)
    if dead is not None and (isinstance(dead, bool) or dead not in (0, 1)):
        raise t.fail("dead", f"must be channel 0 or 1, got {dead!r}")
    spec = RigSpec(t.boolean("swapped", False), dead, t.vector("gain_db", 2, (0.0, 0.0)))  # type: ignore[arg-type]
    t.done()
    return spec


def _task(t: _Table, n_sources: int, room: RoomModel) -> TaskSpec:
    duration = t.number("duration", positive=True)
    mode = t.string("desired", "tdoa", choices=("tdoa", "from_goal_pose"))
    desired, goal = None, None
    if mode == "tdoa":
        us = t.vector("desired_tdoa_us", n_sources, [0.0] * n_sources)
        desired = tuple(v * 1e-6 for v in us)
    if mode == "from_goal_pose" or "goal_pose" in t.data:  # with "tdoa": where [distance] s* is measured
        g = t.vector("goal_pose", 3)
        _inside(t, "goal_pose", g[:2], room, _ROBOT_MARGIN)
        goal = (g[0], g[1], math.radians(g[2]))
    tables = {name: dict(t.table(name).data) for name in _TASK_TABLES if name in t.data}
    t.done()
    return TaskSpec(duration, desired, goal, MappingProxyType(tables))


# the stage tables a scenario's [task] may hold (config table names); the model's d, c, D_x are [robot]'s
_TASK_TABLES = ("servo", "tdoa", "track", "init_cluster", "model", "distance")


def _check_tables(path: Path, task: TaskSpec, robot: RobotSpec, preset: str | None) -> None:
    """Resolve the run's configuration now, so that a bad table, key or value is reported when the
    scenario is loaded, naming the file and the table ([task.tdoa], not [tdoa])."""
    from soundservo.pipeline import resolve_config

    tables: dict[str, Any] = {}
    for name, table in task.tables.items():
        if not isinstance(table, Mapping):
            raise BadInput(f"{path}: [task.{name}] must be a table")
        tables[name] = table
    for key in tables.get("model", {}):
        if key != "l_hat":
            raise BadInput(f"{path}: [task.model] {key}: the simulated robot's; set it in [robot] (or [room] for c)")
    tables["servo"] = {"max_u": robot.max_u, "max_omega": robot.max_omega, **tables.get("servo", {})}
    try:
        resolve_config((str(path), {**tables, **({"preset": preset} if preset is not None else {})}))
    except BadInput as err:
        message = str(err)
        for name in _TASK_TABLES:
            message = message.replace(f"[{name}]", f"[task.{name}]").replace(f"[{name}.", f"[task.{name}.")
        raise BadInput(message) from err


def parse_scenario(data: Mapping[str, Any], path: Path | str) -> Scenario:
    """Build a `Scenario` from parsed TOML `data`; `path` names the file in errors and anchors relative
    signal paths. Raises `BadInput` for anything wrong."""
    p = Path(path)
    top = _Table(data, "", p)
    seed = top.integer("seed", 0)
    description = top.string("description", "")
    room = _room(top.table("room"))
    sources = tuple(_source(t, i, room) for i, t in enumerate(top.tables("source")))
    if not sources:
        raise top.fail("source", "a scenario needs at least one [[source]]")
    noises = tuple(_noise(t, i, room) for i, t in enumerate(top.tables("noise")))
    robot = _robot(top.table("robot"), room)
    rig = _rig(top.table("rig"))
    preset = top.raw("preset", None)
    if preset is not None and not isinstance(preset, str):
        raise top.fail("preset", f"must be a preset name, got {preset!r}")
    task = dataclasses.replace(_task(top.table("task"), len(sources), room), preset=preset)
    _check_tables(p, task, robot, preset)
    top.done()
    return Scenario(p, description, seed, room, sources, noises, robot, task, rig)


def load_scenario(path: Path | str) -> Scenario:
    """Read and validate a scenario TOML file. Raises `BadInput` naming the file and the bad key."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise BadInput(f"{p}: cannot read scenario: {err.strerror or err}") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise BadInput(f"{p}: not valid TOML: {err}") from err
    return parse_scenario(data, p)
