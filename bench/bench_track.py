"""Bench: the tracker on generated reverberant rooms with a source moving around the still robot.

Conditions (see bench/rooms.py; audio cached in the folder rooms-sim-16k of the cache root, see
--cache; the TDOA stage run with --tdoa):
    arc:        one speech source, still for 1 s, then on an arc around the robot at 4-20 deg/s over
                40-100 deg, 1-2.5 m away; room 5-9 x 4-7 x 2.6-3.4 m, RT60 --rt60 (0.58 s), SNR 10-25 dB,
                the paper-b robot fan and a ventilation noise; 8 s (150 windows);
    arc+bursts: the same with the paper's noise bursts (3-9 dB below the speech) still, 1-3 m away;
                both sources are tracked (K = 2), the speech is scored.
Init: the true TDOAs (--init truth: the tracker alone) or init-cluster on the still first second
(--init cluster, 18 windows). Per tracker: within 1 = fraction of windows whose speech track is within
one sample (62.5 us) of the exact TDOA (mean over rooms), rooms where it is under 50 %, the 10th
percentile over rooms, and the CPU time of one Tracker.step (us; ratios between rows are what count).

Run: python -m bench.bench_track [--seeds 0-39] [--tdoa-preset default|paper] [--tdoa KEY=VALUE ...]
[--condition arc arc+bursts] [--init truth cluster] [--gate-confidence T ...] [--cache DIR]
`--gate-confidence none 0.3 0.44` adds rows "default, gate T": the default tracker with its window-confidence
gate (`[track.grid] gate_confidence`, K = 1 only) at T, or off with none; `--gate-per-source` adds the
same rows with `gate_per_source` (K >= 2: each source gated on the confidence of its own peaks).
Tuning seeds: 0-39; report seeds: 1000-1039.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench import cache, rooms
from bench.bench_first_step import parse_settings, tdoa_config
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.config import build_config
from soundservo.errors import BadInput
from soundservo.log.records import Audio, TdoaPeaks
from soundservo.presets import PRESETS
from soundservo.stages.init_cluster import InitClusterConfig, VoiceListener
from soundservo.stages.tdoa import TdoaConfig
from soundservo.stages.track import TrackerConfig, make_tracker, window_dt

SAMPLE = rooms.SAMPLE
GEOMETRY = {"d_x": rooms.D_X, "l_hat": 1.5}
PAPER = PRESETS["paper"]["track"]  # every field at the paper's value
ROBUST = {"gate": 2.5, "min_score": 0.35}
TEST = {"nearest": {"reacquire_windows": 10, "reacquire_count": 4, "reacquire_score": 0.35}}  # motion-consistency
TRACKERS: dict[str, tuple[str, dict]] = {  # rows: a preset and a [track] table on top
    "paper": ("paper", {}),
    "alpha-beta": ("paper", {"filter": "alpha-beta"}),
    "kalman": ("paper", {"filter": "kalman"}),
    "alpha-beta robust": ("paper", {"filter": "alpha-beta", **ROBUST, **TEST}),
    "kalman robust": ("paper", {"filter": "kalman", **ROBUST, **TEST}),
    "kalman robust max_rate 8": ("paper", {"filter": "kalman", **ROBUST, **TEST, "kalman": {"max_rate": 8.0}}),
    "grid": ("paper", {"filter": "grid"}),
    "grid robust": ("paper", {"filter": "grid", **ROBUST}),
    "default": ("default", {}),
    # the grid's own-rate range and rate jumps for a target near the robot's turn rate (bench_sim's FAST)
    "default max_rate 16 jumps": ("default", {"grid": {"max_rate": 16.0, "rate_jump": 1.0}}),
}


def tracker_config(name: str) -> TrackerConfig:
    """The row's config: its preset's [track] (default: the code's defaults), then the row's table."""
    preset, table = TRACKERS[name]
    base = [("paper preset", PAPER)] if preset == "paper" else []
    return build_config(TrackerConfig, ("geometry", GEOMETRY), *base, (name, table))


def scene(condition: str, seed: int, rt60: float, tdoa: TdoaConfig) -> tuple[list[TdoaPeaks], np.ndarray, int, Audio]:
    """Peaks, truth per window (windows, K) in label order, the speech's label, and the audio as captured
    (16 kHz int16: what the first step also reads from /audio)."""
    room = rooms.arc(seed, rt60, bursts=condition == "arc+bursts")
    peaks = rooms.peaks_of(room, tdoa)
    truth = rooms.window_truth(peaks, room, tdoa)
    pcm = np.round(np.clip(rooms.render(room).astype(np.float64), -1, 1) * 32767).astype(np.int16)
    audio = Audio(0, rooms.RATE, pcm)
    if condition == "arc":
        return peaks, truth[:, :1], 0, audio
    order = np.argsort(truth[0])
    return peaks, truth[:, order], int(np.flatnonzero(order == 0)[0]), audio


def initial(
    peaks: list[TdoaPeaks], truth: np.ndarray, how: str, audio: Audio, first_step: dict[str, object]
) -> np.ndarray | None:
    """The tracker's initial TDOAs (s, ascending): the truth, or init-cluster's first step on the first
    18 windows (1 s, the source still) and the audio heard until the last of them ends, as the stage
    has them, with the InitClusterConfig fields `first_step` on top (--init-cluster); None when
    init-cluster refuses."""
    if how == "truth":
        return truth[0]
    first = peaks[:18]
    listener = VoiceListener(InitClusterConfig(sources=truth.shape[1], windows=18, **first_step))  # type: ignore[arg-type]
    listener.listen(Audio(audio.stamp, audio.rate, audio.samples[: round(first[-1].stamp * audio.rate / 1e9)]))
    try:
        return listener.result(first).tdoa
    except BadInput:
        return None


def run(peaks: list[TdoaPeaks], init: np.ndarray, config: TrackerConfig) -> tuple[np.ndarray, float]:
    """Tracked TDOAs (windows, K) and the CPU time per step (s)."""
    tracker, previous, out = make_tracker(init, config), None, []
    t0 = time.process_time()
    for p in peaks:
        out.append(tracker.step(p, None, window_dt(previous, p.stamp)).tdoa)
        previous = p.stamp
    return np.array(out), (time.process_time() - t0) / len(peaks)


def table(
    condition: str,
    seeds: list[int],
    rt60: float,
    tdoa: TdoaConfig,
    how: str,
    names: list[str],
    first_step: dict[str, object],
) -> None:
    within: dict[str, list[float]] = {n: [] for n in names}
    cost: dict[str, list[float]] = {n: [] for n in names}
    front = []
    for seed in seeds:
        peaks, truth, label, audio = scene(condition, seed, rt60, tdoa)
        best = np.mean(
            [p.tdoa.size > 0 and abs(p.tdoa[0] - t) <= SAMPLE for p, t in zip(peaks, truth[:, label], strict=True)]
        )
        in5 = np.mean([np.any(np.abs(p.tdoa - t) <= SAMPLE) for p, t in zip(peaks, truth[:, label], strict=True)])
        front.append((best, in5))
        init = initial(peaks, truth, how, audio, first_step)
        for name in names:
            if init is None:
                within[name].append(0.0)
                continue
            est, c = run(peaks, init, tracker_config(name))
            within[name].append(float(np.mean(np.abs(est[:, label] - truth[:, label]) <= SAMPLE)))
            cost[name].append(c)
    fb, f5 = np.mean(front, axis=0)
    print(f"\n{condition}, RT60 {rt60:g} s, init from {how}, {len(seeds)} rooms "
          f"(seeds {seeds_text(seeds)}); "
          f"front end: best peak within 1 sample {fb:.0%}, truth among the peaks {f5:.0%}")  # fmt: skip
    print(f"{'tracker':>26} {'within 1':>8} {'rooms <50%':>10} {'p10':>5} {'us/step':>7}")
    for name in names:
        w = np.array(within[name])
        us = np.mean(cost[name]) * 1e6 if cost[name] else np.nan
        print(f"{name:>26} {w.mean():8.1%} {int(np.sum(w < 0.5)):10d} {np.quantile(w, 0.1):5.2f} {us:7.0f}")


def main() -> None:
    ap = BenchParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_seeds(ap, "0-39", "tuning 0-39, report 1000-1039")
    ap.add_argument("--tdoa-preset", default="default", choices=["default", "paper"], help="TDOA settings base")
    ap.add_argument("--tdoa", nargs="*", default=[], metavar="KEY=VALUE", help="TdoaConfig settings on top")
    ap.add_argument("--condition", nargs="*", default=["arc", "arc+bursts"], choices=["arc", "arc+bursts"])
    ap.add_argument("--rt60", type=float, default=0.58)
    ap.add_argument("--init", nargs="*", default=["truth", "cluster"], choices=["truth", "cluster"])
    ap.add_argument("--trackers", nargs="*", default=list(TRACKERS), choices=list(TRACKERS))
    ap.add_argument(
        "--gate-confidence", nargs="*", default=[], metavar="T", help="rows: the default tracker gated at T (none: off)"
    )
    ap.add_argument("--gate-per-source", action="store_true", help="also the gate rows per source (K >= 2)")
    ap.add_argument("--init-cluster", nargs="*", default=[], metavar="KEY=VALUE", help="first-step settings on top")
    cache.add_option(ap)
    args = ap.parse_args()
    cache.use(args.cache)
    first_step = parse_settings(args.init_cluster)
    for per_source in (False, True) if args.gate_per_source else (False,):
        for value in args.gate_confidence:
            gate = None if value.lower() == "none" else float(value)
            name = f"default, gate {value.lower()}" + (" per source" if per_source else "")
            TRACKERS[name] = ("default", {"grid": {"gate_confidence": gate, "gate_per_source": per_source}})
            args.trackers.append(name)
    tdoa = tdoa_config(args.tdoa_preset, args.tdoa)
    print(f"tdoa: preset {args.tdoa_preset}, then {parse_settings(args.tdoa) or 'nothing'}")
    for condition in args.condition:
        for how in args.init:
            table(condition, args.seeds, args.rt60, tdoa, how, args.trackers, first_step)


if __name__ == "__main__":
    main()
