"""The tracker stage: the command rule, offline and step by step alike, servo's replay, bad inputs; the
`Tracker` protocol and the registry; the [track] settings' bounds; a simulated reverberant room.

The filters themselves are tested in tests/stages/trackers/.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pyroomacoustics as pra
import pytest
import soundfile as sf
from scipy.signal import fftconvolve

from soundservo.errors import BadInput
from soundservo.log.records import CmdVel, Message, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.pipeline import resolve_config
from soundservo.presets import PRESETS
from soundservo.settings import walk
from soundservo.stages.base import run_stage
from soundservo.stages.init_cluster import InitClusterConfig, init_cluster
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal
from soundservo.stages.track import TRACKERS, window_dt
from soundservo.stages.track import TrackerConfig as DefaultConfig
from soundservo.stages.trackers import Tracker as TrackerProtocol
from soundservo.stages.trackers import make_tracker
from tests.stages.trackers.streams import (
    DT,
    HOP_NS,
    SAMPLE,
    A,
    D,
    Tracker,
    TrackerConfig,
    TrackStage,
    exact_tdoa,
    init_of,
    peaks_of,
    stream,
)

# --- the stage: commands, determinism, bad inputs -----------------------------------------------------


def _log(peaks: list[TdoaPeaks], cmds: list[tuple[int, CmdVel]]) -> list[Message]:
    msgs = [Message("/tdoa/peaks", p.stamp, p) for p in peaks] + [Message("/cmd_vel", t, c) for t, c in cmds]
    return sorted(msgs, key=lambda m: m.log_time)  # stable: a peaks window comes before a command at its time


def test_command_stamped_at_a_window_applies_to_the_next_one() -> None:
    peaks = [peaks_of(i, []) for i in range(4)]
    cmd = CmdVel(0.0, 0.5)
    out = [m.record for m in run_stage(TrackStage(init_of([1e-4])), _log(peaks, [(peaks[1].stamp, cmd)]))]
    ref = Tracker([1e-4])
    expect = [ref.step(peaks[0], None, 0.0), ref.step(peaks[1], None, DT)]
    expect += [ref.step(peaks[2], cmd, DT), ref.step(peaks[3], cmd, DT)]
    assert out == expect
    assert out[1].tdoa[0] == 1e-4 and out[2].tdoa[0] < 1e-4  # turning left moves the source right
    # The same log with the command sorted before the window of its own time gives the same track.
    msgs = _log(peaks, [])
    msgs.insert(1, Message("/cmd_vel", peaks[1].stamp, cmd))
    assert [m.record for m in run_stage(TrackStage(init_of([1e-4])), msgs)] == out


@pytest.mark.parametrize("mode", list(TRACKERS))
def test_offline_stage_and_step_by_step_tracker_agree_bit_for_bit(mode: str) -> None:
    rng = np.random.default_rng(7)
    truth = np.column_stack([np.linspace(-6, -2, 80), np.linspace(5, 3, 80)]) * SAMPLE
    peaks = stream(truth, seed=8)
    cmds = [(p.stamp, CmdVel(float(rng.uniform(-0.2, 0.3)), float(rng.uniform(-0.5, 0.5)))) for p in peaks]
    config = TrackerConfig(filter=mode)
    offline = [m.record for m in run_stage(TrackStage(init_of(truth[0]), [0.0, 1e-4], config), _log(peaks, cmds))]
    servo, last, previous = Tracker(truth[0], config, desired=[0.0, 1e-4]), None, None
    online = []
    for p, (_, c) in zip(peaks, cmds, strict=True):
        online.append(servo.step(p, last, window_dt(previous, p.stamp)))
        last, previous = c, p.stamp
    assert offline == online
    again = [m.record for m in run_stage(TrackStage(init_of(truth[0]), [0.0, 1e-4], config), _log(peaks, cmds))]
    assert again == offline


def test_replaying_a_servo_log_reproduces_its_track() -> None:
    """Servo's loop (soundservo.stages.servo): init-cluster on the first N windows (commanding 0), then
    at the window that completes the init it builds the Tracker and steps it with the last command,
    dt from the previous window's stamp. TrackStage(start=init.stamp) on the logged peaks and
    commands must give the same /track bit for bit."""
    rng = np.random.default_rng(12)
    truth = np.column_stack([np.linspace(-6, -2, 90), np.linspace(5, 3, 90)]) * SAMPLE
    peaks = stream(truth, seed=13)
    n_init, log, init, tracker, cmd, previous, served = 15, [], None, None, CmdVel(0.0, 0.0), None, []
    for i, p in enumerate(peaks):
        log.append(Message("/tdoa/peaks", p.stamp, p))
        if i + 1 == n_init:
            init = init_cluster(peaks[:n_init], InitClusterConfig(sources=2, windows=n_init))
            tracker = Tracker(init, TrackerConfig(filter="kalman"), desired=[-1e-4, 1e-4], a=p.a)
        if tracker is not None:
            served.append(tracker.step(p, cmd, window_dt(previous, p.stamp)))
            cmd = CmdVel(float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.7, 0.7)))
        previous = p.stamp
        log.append(Message("/cmd_vel", p.stamp, cmd))
    stage = TrackStage(init, [-1e-4, 1e-4], TrackerConfig(filter="kalman"), start=init.stamp)
    assert [m.record for m in run_stage(stage, log)] == served


def test_bad_inputs() -> None:
    with pytest.raises(BadInput, match="differ in K"):
        TrackStage(init_of([1e-4, 2e-4]), [0.0])
    with pytest.raises(BadInput, match="ascending"):
        TrackStage(init_of([1e-4, 2e-4]), [3e-4, -3e-4])
    with pytest.raises(BadInput, match="ascending"):
        Tracker([2e-4, 1e-4])
    stage = TrackStage(init_of([1e-4]), [2 * A])
    with pytest.raises(BadInput, match=r"outside \[-A, A\]"):
        stage.process(Message("/tdoa/peaks", HOP_NS, peaks_of(0, [1e-4])))
    with pytest.raises(BadInput, match="no /tdoa/peaks"):
        list(run_stage(TrackStage(init_of([1e-4])), []))
    two = TrackStage(init_of([-1e-4, 1e-4]))
    with pytest.raises(BadInput, match=r"K > p"):
        list(run_stage(two, [Message("/tdoa/peaks", HOP_NS, peaks_of(0, [1e-4]))]))
    with pytest.raises(BadInput, match="at least 1"):
        Tracker([])
    with pytest.raises(BadInput, match=r"filter: expected one of 'paper', 'alpha-beta', 'kalman', 'grid', got 'pf'"):
        TrackerConfig(filter="pf")


def test_parameters_are_json_ready() -> None:
    stage = TrackStage(init_of([-1e-4, 1e-4]), None, TrackerConfig(filter="kalman"))
    params = json.loads(json.dumps(stage.parameters()))
    assert params["filter"] == "kalman" and params["desired"] == [None, None] and params["gate"] == 1.5
    assert params["kalman"]["meas_sigma"] == 1.0 and params["grid"]["gate_confidence"] is None  # its tables


# --- the protocol and the registry ---------------------------------------------------------------------


@pytest.mark.parametrize("name", list(TRACKERS))
def test_every_registered_filter_satisfies_the_protocol(name: str) -> None:
    tracker = make_tracker([-3 * SAMPLE, 4 * SAMPLE], TrackerConfig(filter=name), desired=[-1e-4, 1e-4])
    assert isinstance(tracker, TrackerProtocol) and tracker.k == 2
    for track in [tracker.step(peaks_of(i, [-3 * SAMPLE, 4 * SAMPLE]), None, DT) for i in range(3)]:
        assert isinstance(track, TdoaTrack) and track.tdoa.shape == (2,) and track.measured.all()
        np.testing.assert_array_equal(track.desired, [-1e-4, 1e-4])
    rate, sigma, windows = tracker.source_motion()
    assert rate.shape == sigma.shape == windows.shape == (2,) and not tracker.lost.any()


class HoldTracker:
    """A filter written against the protocol alone: it holds the init and never measures."""

    def __init__(self, init, config, *, desired=None, a=None) -> None:
        self.tau = np.asarray(init.tdoa if isinstance(init, TdoaInit) else init, dtype=np.float64)
        self.k = self.tau.size
        self.desired = np.full(self.k, np.nan) if desired is None else np.asarray(desired, dtype=np.float64)
        self.steps = 0

    @property
    def lost(self) -> np.ndarray:
        return np.full(self.k, self.steps > 2)

    def step(self, peaks: TdoaPeaks, cmd: CmdVel | None, dt: float) -> TdoaTrack:
        self.steps += 1
        return TdoaTrack(peaks.stamp, self.tau.copy(), np.zeros(self.k, dtype=bool), self.desired)

    def source_motion(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.zeros(self.k), np.full(self.k, np.inf), np.full(self.k, self.steps)


def test_a_filter_added_to_the_registry_runs_in_the_track_and_servo_stages(monkeypatch) -> None:
    monkeypatch.setitem(TRACKERS, "hold", HoldTracker)
    config = TrackerConfig(filter="hold")
    peaks = [peaks_of(i, [2e-4]) for i in range(4)]
    out = [m.record for m in run_stage(TrackStage(init_of([1e-4]), [0.0], config), _log(peaks, []))]
    assert [t.tdoa[0] for t in out] == [1e-4] * 4 and not any(t.measured[0] for t in out)
    servo = ServoStage(ServoConfig(desired=(0.0,)), config, init=init_of([1e-4]))
    tracks = [m.record for p in peaks for m in servo.process(Message("/tdoa/peaks", p.stamp, p)) if m.topic == "/track"]
    assert isinstance(servo.tracker, HoldTracker) and [t.tdoa[0] for t in tracks] == [1e-4] * 4
    monkeypatch.delitem(TRACKERS, "hold")
    with pytest.raises(BadInput, match="got 'hold'"):
        TrackerConfig(filter="hold")


# --- the settings: bounds in the declarations, the paper preset ----------------------------------------


def _bad_value(decl) -> float:
    """A value just outside the declaration's bounds."""
    if decl.ge is not None:
        return decl.ge - 1
    if decl.gt is not None:
        return decl.gt
    return decl.le + 1 if decl.le is not None else decl.lt


BOUNDED = [(path, decl) for path, _, _, decl in walk(DefaultConfig) if decl.kind == "setting" and decl.bounds_text()]


@pytest.mark.parametrize(("path", "decl"), BOUNDED, ids=[p for p, _ in BOUNDED])
def test_a_value_out_of_bounds_is_one_line_naming_the_table_and_key(path: str, decl) -> None:
    *groups, key = path.split(".")
    table: dict = {key: _bad_value(decl)}
    for g in reversed(groups):
        table = {g: table}
    with pytest.raises(BadInput) as err:
        resolve_config(("c.toml", {"track": table}))
    where = ".".join(["track", *groups])
    assert str(err.value).startswith(f"c.toml: [{where}]: {key} must be {decl.requirement()}"), str(err.value)
    assert "\n" not in str(err.value)


def test_bounds_cover_the_settings_that_had_range_checks_and_nan_is_refused() -> None:
    bounded = {p for p, _ in BOUNDED}
    assert {"gate", "ego_latency", "ego_accel_u", "ego_accel_omega", "nearest.reacquire_windows",
            "nearest.reacquire_count", "kalman.max_rate", "kalman.rate_decay", "alpha_beta.max_rate",
            "grid.step", "grid.max_rate", "grid.rate_step", "grid.sigma", "grid.diffusion", "grid.rate_diffusion",
            "grid.contrast", "grid.zero_weight", "grid.gate_confidence"} <= bounded  # fmt: skip
    with pytest.raises(BadInput, match=r"c\.toml: \[track\.grid\]: gate_confidence: must be finite"):
        resolve_config(("c.toml", {"track": {"grid": {"gate_confidence": math.nan}}}))
    with pytest.raises(BadInput, match=r"gate_confidence must be in \[0, 1\)"):
        TrackerConfig(grid={"gate_confidence": 1.0})


def test_a_filters_table_is_layered_key_by_key() -> None:
    """A file that sets one key of [track.grid] over the paper preset keeps the preset's other keys there."""
    cfg = resolve_config(("c.toml", {"track": {"filter": "grid", "grid": {"sigma": 1.0}}}), preset="paper").track
    assert (cfg.filter, cfg.grid.sigma, cfg.grid.gate_confidence, cfg.gate) == ("grid", 1.0, None, 1.5)
    logged = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("rate", "l_hat", "d_x")}  # [model]'s
    assert resolve_config(("log", {"track": logged})).track == cfg  # a log's parameters, replayed on the default


def test_the_paper_preset_is_the_papers_tracker() -> None:
    """Section III-B/C: the eq. 21 prediction, the nearest peak in a 1.5-sample gate, every peak a
    candidate, no re-acquisition test, the command as the robot's velocity."""
    paper = resolve_config(preset="paper").track
    assert (paper.filter, paper.gate, paper.min_score, paper.nearest.reacquire_windows) == ("paper", 1.5, 0.0, 0)
    assert (paper.ego_latency, paper.ego_accel_u, paper.ego_accel_omega) == (0.0, None, None)
    assert paper.nearest.score_weight == 0.0 and paper.grid.gate_confidence is None
    assert PRESETS["paper"]["track"]["nearest"]["reacquire_score"] == 0.4


# --- a simulated reverberant room (pyroomacoustics) ---------------------------------------------------

SPEECH = Path(__file__).resolve().parents[2] / "data" / "speech" / "librispeech_198-209-0000.ogg"
ROOM = (7.0, 5.5, 3.0)  # m
ROBOT = np.array([3.0, 2.6])  # drive axle in the room (m), heading +x
HEIGHT = 1.2  # microphones and sources (m)
D_X = 0.1


def bursts(seconds: float, rate: int, seed: int) -> np.ndarray:
    """The paper's second source: 25 ms of white Gaussian noise, then 25 ms of silence, in a loop."""
    x = np.random.default_rng(seed).normal(0, 0.1, round(seconds * rate))
    on = (np.arange(x.size) // round(0.025 * rate)) % 2 == 0
    return x * on


def mics() -> np.ndarray:
    """(3, 2) room coordinates of the left and right microphones (robot heading +x, left = +y)."""
    m = ROBOT + np.array([D_X, 0.0])
    return np.array([[m[0], m[0]], [m[1] + D / 2, m[1] - D / 2], [HEIGHT, HEIGHT]])


def _rir(position: np.ndarray, rt60: float, order: int | None, rate: int) -> list[np.ndarray]:
    absorption, full_order = pra.inverse_sabine(rt60, ROOM)
    room = pra.ShoeBox(ROOM, fs=rate, materials=pra.Material(absorption), max_order=order or full_order)
    room.add_source([position[0], position[1], HEIGHT])
    room.add_microphone_array(mics())
    room.compute_rir()
    return [np.asarray(room.rir[m][0]) for m in range(2)]


def render(
    paths: list[np.ndarray],
    signals: list[np.ndarray],
    *,
    rt60: float,
    snr_db: float,
    rate: int = 16000,
    block: float = 0.1,
    early_order: int = 10,
    seed: int = 0,
) -> np.ndarray:
    """Two-channel capture (n, 2) of moving sources in a shoebox room.

    Each source's signal is cut into blocks of `block` s; block b is convolved with the room response
    at paths[s][b] (room (x, y), m). The early part (image sources up to `early_order`) is computed
    per block; the late part (higher orders) once, at the path's middle, since the diffuse tail hardly
    depends on the position: full-order RIR there minus its early part, so nothing is counted twice.
    White noise, independent per microphone, sets the SNR (re the mean power of the reverberant sum).
    """
    n = signals[0].size
    out = np.zeros((n, 2))
    step = round(block * rate)
    for path, sig in zip(paths, signals, strict=True):
        mid = path[len(path) // 2]
        full, early = _rir(mid, rt60, None, rate), _rir(mid, rt60, early_order, rate)
        for m in range(2):
            tail = full[m].copy()
            tail[: early[m].size] -= early[m]
            out[:, m] += fftconvolve(sig, tail)[:n]
        for b, pos in enumerate(path):
            lo = b * step
            for m, h in enumerate(_rir(pos, rt60, early_order, rate)):
                wet = fftconvolve(sig[lo : lo + step], h)
                end = min(n, lo + wet.size)
                out[lo:end, m] += wet[: end - lo]
    noise = np.random.default_rng(seed).normal(size=out.shape)
    return out + noise * np.sqrt(np.mean(out**2) / 10 ** (snr_db / 10))


def arc(bearings_deg: np.ndarray, radius: float) -> np.ndarray:
    """Room positions (b, 2) on a circle of `radius` around M at the given bearings (CCW from ahead)."""
    b = np.radians(bearings_deg)
    return ROBOT + np.array([D_X, 0.0]) + radius * np.column_stack([np.cos(b), np.sin(b)])


def truth_of(path: np.ndarray) -> np.ndarray:
    """Exact (near-field) TDOA of each block position, robot still at ROBOT heading +x."""
    return np.array([exact_tdoa(p - ROBOT, 0.0, 0.0, 0.0, D_X) for p in path])


def window_truth(tracks: list[TdoaTrack], truth_blocks: np.ndarray, block: float) -> np.ndarray:
    """Truth of each window: the block holding the window's centre (26.6 ms before its end)."""
    centre = np.array([t.stamp for t in tracks]) * 1e-9 - 0.0266
    return truth_blocks[np.clip((centre / block).astype(int), 0, truth_blocks.size - 1)]


# The front end these numbers were measured with (paper frames, Hann, max pooling, no score gate). With
# issue 11's defaults (coherence over 3 windows) the best peak is within one sample in 72 % and 76 % of
# these windows (47 % and 35 % here), but the Kalman tracker follows 99 % and 69 %: its tuning for the
# new front end (smoother peaks that lag a fast source by up to a window) is issue 11's tracker part.
FRONT_END = TdoaConfig(
    analysis_frame=None,
    frame_overlap=0.0,
    context=1,
    weighting="phat",
    pooling="max",
    gate_score=None,
    onset_frames=0,
    context_decay=1.0,
)


@pytest.fixture(scope="module")
def moving_source_runs():
    """Two runs of 5 s of real read speech (LibriSpeech, data/speech; two different 5 s segments) at
    RT60 0.58 s and 20 dB SNR: the source still for 1 s at -40 deg, then on an arc of radius 1.5 m to
    +40 deg in 4 s (20 deg/s, up to ~0.6 sample of TDOA per window). Returns (peaks, truth) per run."""
    block, rate = 0.1, 16000
    path = arc(np.r_[np.full(10, -40.0), np.linspace(-40, 40, 40)], 1.5)
    voice, voice_rate = sf.read(SPEECH, dtype="float64")
    assert voice_rate == rate
    voice = 0.1 * voice / np.max(np.abs(voice))
    runs = []
    for start in (0, 5):
        x = render([path], [voice[start * rate : (start + 5) * rate]], rt60=0.58, snr_db=20.0, rate=rate, block=block)
        runs.append((tdoa_of_signal(x, rate, FRONT_END), truth_of(path)))
    return runs, block


# Measured (this fixture, the defaults, 94 windows per run): paper 36 % and 39 %, kalman 95 % and 91 %
# of the windows within one sample. The front end alone puts its best peak within one sample in 47 %
# and 35 % of the windows, the truth among its 5 peaks in 76 % and 66 %. So the paper's nearest-peak
# tracker does not reach "most windows" on real speech in this room (SPEC section 7 found the same);
# the Kalman filter (beyond the paper), which bridges the windows without the true peak, does.
@pytest.mark.parametrize(("mode", "floor"), [("paper", 0.3), ("kalman", 0.8), ("grid", 0.8)])
def test_reverberant_room_moving_source_tracked_within_one_sample(moving_source_runs, mode, floor) -> None:
    runs, block = moving_source_runs
    fractions = []
    for peaks, truth_blocks in runs:
        init = init_cluster(peaks[:15], InitClusterConfig(sources=1, windows=15))  # the still first second
        assert abs(init.tdoa[0] - truth_blocks[0]) < 0.5 * SAMPLE
        stage = TrackStage(init, [0.0], TrackerConfig(filter=mode, d_x=D_X, l_hat=1.5))
        tracks = [m.record for m in run_stage(stage, [Message("/tdoa/peaks", p.stamp, p) for p in peaks])]
        err = np.abs(np.array([t.tdoa[0] for t in tracks]) - window_truth(tracks, truth_blocks, block))
        fractions.append(float(np.mean(err <= SAMPLE)))
    print(f"{mode}: {', '.join(f'{f:.0%}' for f in fractions)} of {len(tracks)} windows within one sample")
    assert min(fractions) >= floor, fractions
