"""Synthetic peak streams with known truth and the exact two-microphone geometry, for the tracker tests.

Without a config the trackers get the paper preset's, and a test's changes apply on top of it (the default
preset's tracker is tested in tests/test_presets.py); a filter's own table is given as a dict of its fields,
e.g. `TrackerConfig(filter="kalman", kalman={"max_rate": 3.0})`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from soundservo.log.records import CmdVel, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.pipeline import preset_config
from soundservo.stages import track as _track
from soundservo.stages.trackers import Tracker as TrackerProtocol
from soundservo.stages.trackers import make_tracker

RATE = 16000.0
SAMPLE = 1.0 / RATE
C = 343.0
D = 0.31
A = D / C
HOP_NS = 53_125_000  # 850 samples at 16 kHz
DT = HOP_NS * 1e-9


def config(preset: str = "paper", **overrides: object) -> _track.TrackerConfig:
    """The [track] config of `preset` with fields changed; a group's changes as a dict of its fields."""
    base = preset_config(_track.TrackerConfig, preset)
    groups = {k: dataclasses.replace(getattr(base, k), **v) for k, v in overrides.items() if isinstance(v, dict)}
    return dataclasses.replace(base, **{**overrides, **groups})


def TrackerConfig(**overrides: object) -> _track.TrackerConfig:  # noqa: N802
    return config("paper", **overrides)


def Tracker(init, config=None, **kw) -> TrackerProtocol:  # noqa: N802
    return make_tracker(init, config or TrackerConfig(), **kw)


def TrackStage(init, desired=None, config=None, **kw) -> _track.TrackStage:  # noqa: N802
    return _track.TrackStage(init, desired, config or TrackerConfig(), **kw)


def peaks_of(i: int, tdoa: list[float]) -> TdoaPeaks:
    return TdoaPeaks(stamp=(i + 1) * HOP_NS, tdoa=tdoa, score=np.linspace(1, 0.5, len(tdoa)), a=A, energy=1e-3)


def init_of(tdoa: list[float]) -> TdoaInit:
    return TdoaInit(stamp=0, tdoa=tdoa, frequency=[1.0] * len(tdoa), mean_rank=[0.0] * len(tdoa), windows=40)


def stream(
    truth: np.ndarray,
    *,
    spurious: int = 2,
    zero: bool = True,
    echo: float | None = 3.0,
    dropouts: tuple[range, ...] = (),
    jitter: float = 0.15,
    true_first: float = 0.0,
    gated: bool = True,
    seed: int = 0,
) -> list[TdoaPeaks]:
    """Peaks of windows with known truth (windows x sources, s): each true TDOA jittered by `jitter`
    samples, an echo that follows the first source at +`echo` samples, the tau = 0 artefact, random
    spurious peaks. In the windows of `dropouts` the sources are silent: the tdoa stage's energy gate
    gives an empty window (`gated`), or (not gated) another sound leaves only spurious/artefact peaks.
    The peaks are in a random order (rank says nothing), except that with probability `true_first`
    the true peaks come first (the direct path is usually the strongest)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, row in enumerate(truth):
        silent = any(i in r for r in dropouts)
        if silent and gated:
            out.append(peaks_of(i, []))
            continue
        true = [] if silent else [t + rng.normal(0, jitter * SAMPLE) for t in row]
        other = [min(row[0] + echo * SAMPLE, A)] if echo is not None and not silent else []
        other += list(rng.uniform(-A, A, spurious)) + ([0.0] if zero else [])
        if rng.random() < true_first:
            peaks = true + [other[j] for j in rng.permutation(len(other))]
        else:
            peaks = [(true + other)[j] for j in rng.permutation(len(true) + len(other))]
        out.append(peaks_of(i, peaks))
    return out


def run(tracker: TrackerProtocol, peaks: list[TdoaPeaks], cmd: CmdVel | None = None) -> list[TdoaTrack]:
    return [tracker.step(p, cmd, DT) for p in peaks]


def within(tracks: list[TdoaTrack], truth: np.ndarray, samples: float) -> np.ndarray:
    """Per window and source: |tracked - truth| <= samples."""
    return np.abs(np.array([t.tdoa for t in tracks]) - truth) <= samples * SAMPLE


def exact_tdoa(source_world: np.ndarray, x: float, y: float, theta: float, d_x: float) -> float:
    """tau = (|S - M_right| - |S - M_left|) / c, microphones at (d_x, +-d/2) in the robot frame."""
    c, s = np.cos(theta), np.sin(theta)
    rel = source_world - np.array([x, y])
    sx, sy = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]  # source in the robot frame
    left, right = np.hypot(sx - d_x, sy - D / 2), np.hypot(sx - d_x, sy + D / 2)
    return float((right - left) / C)


def scored(i: int, taus: list[float], scores: list[float]) -> TdoaPeaks:
    return TdoaPeaks(stamp=(i + 1) * HOP_NS, tdoa=taus, score=scores, a=A, energy=1e-3)


def jump_stream(n: int, before: float, after: float, at: int, seed: int = 0) -> tuple[np.ndarray, list[TdoaPeaks]]:
    """One source at `before` samples that jumps to `after` at window `at` (faster than any gate):
    its peak scores 0.8, two spurious peaks score 0.2, an artefact at 0 scores 0.9 (a fan)."""
    rng = np.random.default_rng(seed)
    truth = np.where(np.arange(n) < at, before, after) * SAMPLE
    peaks = []
    for i, t in enumerate(truth):
        taus = [t + rng.normal(0, 0.1 * SAMPLE), 0.0, *rng.uniform(-A, A, 2)]
        peaks.append(scored(i, taus, [0.8, 0.9, 0.2, 0.2]))
    return truth, peaks


def clutter_stream(truth: np.ndarray, seed: int, presence: float = 0.4, spurious: int = 5) -> list[TdoaPeaks]:
    """A reverberant room's peaks in miniature: the true peak (jitter 0.2 sample) in only `presence` of
    the windows, `spurious` peaks uniform over [-A, A] in every window, all with the same score
    distribution (0.2-0.5, so a score says little), in a random order."""
    rng = np.random.default_rng(seed)
    out = []
    for i, t in enumerate(truth[:, 0]):
        taus = list(rng.uniform(-A, A, spurious))
        if rng.random() < presence:
            taus.append(t + rng.normal(0, 0.2 * SAMPLE))
        taus = [taus[j] for j in rng.permutation(len(taus))]
        out.append(scored(i, taus, list(rng.uniform(0.2, 0.5, len(taus)))))
    return out


def turning_rms(config: _track.TrackerConfig) -> float:
    """RMS error (samples, after 20 windows) of the track of a still source while the robot turns at
    0.3 rad/s, its peaks jittered by 0.5 sample (l_hat = 2 m, the source's range)."""
    d_x, omega, n = 0.1, 0.3, 100
    source = np.array([d_x + 2.0, 0.4])
    truth = np.array([exact_tdoa(source, 0, 0, omega * DT * (i + 1), d_x) for i in range(n)])[:, None]
    peaks = stream(truth, jitter=0.5, spurious=1, echo=None, zero=False, seed=9)
    tracks = run(Tracker([truth[0, 0]], dataclasses.replace(config, l_hat=2.0)), peaks, CmdVel(0.0, omega))
    return float(np.sqrt(np.mean((np.array([t.tdoa for t in tracks]) - truth)[20:] ** 2)) / SAMPLE)


def constant_rate(r: float = 3.0, n: int = 100) -> tuple[np.ndarray, list[TdoaPeaks]]:
    """A source whose TDOA moves at a constant r samples/s from -6 samples (robot still), and its peaks."""
    truth = ((-6.0 + r * DT * np.arange(n)) * SAMPLE)[:, None]
    return truth, stream(truth, spurious=1, zero=False, echo=None, jitter=0.1, seed=3)


def kicked(config: _track.TrackerConfig, kicks: int = 4) -> TrackerProtocol:
    """A still source at 2 samples for 10 windows, then `kicks` spurious peaks, each 2.3 samples ahead
    of the tracker's prediction (inside a 2.5-sample gate): wrong takes in a row."""
    tracker = Tracker([2 * SAMPLE], config)
    run(tracker, [scored(i, [2 * SAMPLE], [0.9]) for i in range(10)])
    for i in range(kicks):
        ahead = tracker.predict(None, DT, A)[0] + 2.3 * SAMPLE
        tracker.step(scored(10 + i, [ahead], [0.9]), None, DT)
    return tracker
