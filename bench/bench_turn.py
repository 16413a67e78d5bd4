"""Bench (a feasibility measure, issue 11): would a slow turn in place help the first step?

One source alone (the burst source of the generated rooms with the speech silent, paper-b's bursts at its
start pose, or the voice of the generated rooms), the robot still at five headings: the start heading
and +-10, +-20 deg (what a slow turn in place would visit; each heading rendered still). At each
heading, one source's first step (the 8 best clusters of its windows, each weighted by score x onset
correlation ^ onset_weight, as init-cluster ranks them) votes for the room-frame directions whose TDOA
at that heading is within one sample of the cluster (directions every degree, at the source's true
range and height: what a turn-compensated first step would have to estimate); the best-voted direction,
taken back to the start heading, is the pooled answer. Compared with one heading and the same total
number of windows: "one heading" = the default one-source first step over 5 x N windows at the start
heading, "pooled" = N windows at each of the five headings. Within 2 samples of the truth = found.

Not a product path: the stage does not turn the robot. It says how much a turn-compensated first step
could gain (README, "First step"). Tuning seeds 0-39 only (nothing here is tuned; report seeds with
--seeds 1000:1040).

Run: python bench/bench_turn.py [--seeds 0:40] [--condition bursts paper-b-bursts speech] [--windows 30]
[--cache /tmp/s2-fs-cache]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import rooms  # noqa: E402
from bench.bench_first_step import SAMPLE, tdoa_config  # noqa: E402
from soundservo.log.records import TdoaPeaks  # noqa: E402
from soundservo.sim.geometry import exact_tdoa  # noqa: E402
from soundservo.sim.scenario import load_scenario  # noqa: E402
from soundservo.stages.init_cluster import InitClusterConfig, cluster_peaks  # noqa: E402
from soundservo.stages.onsets import OnsetEvidence  # noqa: E402
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal  # noqa: E402

OFFSETS = (-20.0, -10.0, 0.0, 10.0, 20.0)  # deg, the headings of the turn
DIRECTIONS = np.radians(np.arange(0.0, 360.0, 1.0))  # room-frame directions voted for


@dataclasses.dataclass(frozen=True)
class Geometry:
    """What the vote needs: the microphones' offsets (m), the source's range from the axle and height
    above the microphones (m), and how to render the source alone at a robot pose."""

    d_x: float
    d: float
    c: float
    range_m: float
    dz: float
    position: tuple[float, float]  # the axle (m, room)
    heading: float  # rad, the start
    render: Callable[[tuple[float, float, float]], tuple[np.ndarray, float]]  # pose -> (audio (n, 2), TDOA s)


def geometry(condition: str, seed: int, seconds: float) -> Geometry:
    if condition in ("bursts", "speech"):
        room = rooms.still(seed, seconds)
        if condition == "bursts":
            room, src, h, col = dataclasses.replace(room, speaks=False), room.bursts_xy, room.heights[1], 1
        else:
            room, src, h, col = dataclasses.replace(room, bursts_xy=None), room.speech_path[0], room.heights[0], 0

        def render(pose: tuple[float, float, float]) -> tuple[np.ndarray, float]:
            turned = dataclasses.replace(room, robot=pose)
            return rooms.render(turned).astype(np.float64), float(rooms.truth(turned)[0][col])

        x, y, th = room.robot
        return Geometry(rooms.D_X, rooms.D, rooms.C, math.dist((x, y), src), h - rooms.MIC_HEIGHT, (x, y), th, render)
    base = dataclasses.replace(load_scenario(ROOT / "data" / "scenarios" / "paper-b.toml"), seed=seed)
    s = dataclasses.replace(base, sources=base.sources[1:])
    x, y, th = s.start_pose()

    def render_b(pose: tuple[float, float, float]) -> tuple[np.ndarray, float]:
        audio = s.renderer(rate=rooms.RATE).render(0, round(seconds * rooms.RATE), pose, s.source_positions(0.0))
        return audio, float(s.true_tdoa(pose, 0.0)[0])

    src = s.source_positions(0.0)[0]
    r = s.robot
    return Geometry(
        r.d_x, r.d, s.room.c, math.dist((x, y), src), s.sources[0].height - r.mic_height, (x, y), th, render_b
    )


def ranked_clusters(pcm: np.ndarray, peaks: list[TdoaPeaks]) -> tuple[np.ndarray, np.ndarray]:
    """The 8 best clusters' TDOAs (s) of `peaks` and their weights, score x onset correlation ^ g over the
    audio `pcm` (n, 2) heard until the last window ends, as init-cluster's one-source choice ranks them
    (the best weighs 1)."""
    config = InitClusterConfig(sources=1, windows=len(peaks))
    clusters = [c for c in cluster_peaks(peaks, config) if c.eligible][: config.candidates]
    onsets = OnsetEvidence()
    onsets.push(pcm[: round(peaks[-1].stamp * rooms.RATE / 1e9)])
    taus = np.array([c.tdoa for c in clusters])
    weight = np.array([c.score for c in clusters]) * np.maximum(onsets.correlation(taus), 1e-6) ** config.onset_weight
    return taus, weight / weight.max()


def predicted(g: Geometry, heading: float) -> np.ndarray:
    """TDOA (s) of a source in each of DIRECTIONS at the source's range, the robot at `heading`."""
    pts = np.column_stack(
        [g.position[0] + g.range_m * np.cos(DIRECTIONS), g.position[1] + g.range_m * np.sin(DIRECTIONS)]
    )
    return exact_tdoa((*g.position, heading), pts, g.d_x, g.d, g.c, dz=np.full(DIRECTIONS.size, g.dz))


def found(condition: str, seed: int, windows: int, tdoa: TdoaConfig, seconds: float) -> tuple[bool, bool]:
    """(one heading over 5 x `windows` windows, pooled over the five headings with `windows` each)."""
    g = geometry(condition, seed, seconds)
    votes = np.zeros(DIRECTIONS.size)
    for off in OFFSETS:
        heading = g.heading + math.radians(off)
        audio, truth = g.render((*g.position, heading))
        pcm = np.round(np.clip(audio, -1, 1) * 32767) / 32768
        peaks = tdoa_of_signal(pcm, rooms.RATE, tdoa)[: len(OFFSETS) * windows]  # once; the start uses them all
        taus, weight = ranked_clusters(pcm, peaks[:windows])
        pred = predicted(g, heading)
        for tau, w in zip(taus, weight, strict=True):
            votes += w * (np.abs(pred - tau) <= SAMPLE)
        if off == 0:
            start_truth, start_pred = truth, pred
            one_taus, one_weight = ranked_clusters(pcm, peaks)
            one = abs(one_taus[int(np.argmax(one_weight))] - truth) <= 2 * SAMPLE
    return bool(one), bool(abs(start_pred[int(np.argmax(votes))] - start_truth) <= 2 * SAMPLE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0:40", help="START:STOP seeds")
    ap.add_argument(
        "--condition", nargs="*", default=["bursts", "paper-b-bursts"], choices=["bursts", "paper-b-bursts", "speech"]
    )
    ap.add_argument("--windows", type=int, default=30, help="windows per heading (one heading gets 5 x as many)")
    ap.add_argument("--cache", type=Path, default=rooms.CACHE, help="audio cache directory (rendered if absent)")
    args = ap.parse_args()
    rooms.CACHE = args.cache
    lo, hi = (int(v) for v in args.seeds.split(":"))
    tdoa = tdoa_config("default", [])
    seconds = (len(OFFSETS) * args.windows + 3) * 0.0534  # the one-heading run's windows and a margin
    print(f"seeds {lo}-{hi - 1}; {args.windows} windows per heading at {', '.join(f'{o:+g}' for o in OFFSETS)} deg")
    print(f"{'condition':>16} {'one heading':>12} {'pooled':>8}  misses (seed: one, pooled)")
    for condition in args.condition:
        rows = {seed: found(condition, seed, args.windows, tdoa, seconds) for seed in range(lo, hi)}
        one, pooled = (np.mean([r[i] for r in rows.values()]) for i in (0, 1))
        misses = " ".join(f"{s}:{int(a)}{int(b)}" for s, (a, b) in rows.items() if not (a and b))
        print(f"{condition:>16} {one:12.0%} {pooled:8.0%}  {misses}")


if __name__ == "__main__":
    main()
