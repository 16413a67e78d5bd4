"""Which sound feature tracks the distance to the speaker? A still robot facing the speaker
of `approach.toml` (the paper-a room, RT60 0.58 s) at distances 0.5..3 m from the pair's midpoint M.

For each candidate (the DRR from the coherence, the band level, the level of the direct part) and each
distance: the mean over windows and its spread across windows and seeds; then the slope (dB per doubling
of distance), whether the means fall monotonically, and the distance noise of one window at 1 m (the
spread over the local slope, in m). Audio is rendered with the gain of a fixed capture (calibrated at
the scenario's start pose, as along a run) and cached (folder approach-distances-48k of the cache
root, see --cache).

    python -m bench.bench_distance --seeds 0-2            # tuning seeds
    python -m bench.bench_distance --seeds 100-109        # report seeds (disjoint)
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from pathlib import Path

import numpy as np

from bench import cache
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.sim.approach import still_recording
from soundservo.sim.scenario import load_scenario
from soundservo.stages.distance import DistanceConfig, distance_of_signal

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = "approach-distances-48k"  # cache folder: still recordings at each distance from the speaker
DISTANCES = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0)
KINDS = ("drr", "level", "direct")


def facing_pose(
    source: np.ndarray, start: tuple[float, float], r: float, d_x: float, heading_offset: float = 0.0
) -> tuple[float, float, float]:
    """The axle pose with M at r (m) from the source on the line to the `start` position (m), facing the
    source, then turned by `heading_offset` (rad)."""
    toward = math.atan2(source[1] - start[1], source[0] - start[0])
    m = (float(source[0]) - r * math.cos(toward), float(source[1]) - r * math.sin(toward))
    theta = toward + heading_offset
    return (m[0] - d_x * math.cos(theta), m[1] - d_x * math.sin(theta), theta)


def recording(scenario, r: float, seconds: float, offset_deg: float) -> np.ndarray:
    """`seconds` of the still robot with M at r (m) from the speaker, turned by `offset_deg` (float32,
    cached in RECORDINGS, named by the scenario, the pose and the code that renders)."""
    source, start = scenario.source_positions(0.0)[0], scenario.robot.position
    pose = facing_pose(source, start, r, scenario.robot.d_x, math.radians(offset_deg))
    code = [inspect.getsource(f) for f in (recording, facing_pose)]
    tag = cache.scenario_digest(scenario, pose, seconds, code, files=cache.module_files("soundservo.sim.approach"))
    path = cache.cache_dir(RECORDINGS) / f"{scenario.name}-s{scenario.seed}-r{r:.2f}-o{offset_deg:.0f}-{tag}.npy"
    return cache.cached_array(path, lambda: still_recording(scenario, pose, seconds).astype(np.float32))


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "data/scenarios/approach.toml"))
    add_seeds(ap, "0-2", "tuning 0-2, report 100-109")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--settle", type=float, default=1.5, help="s dropped at the start of each recording")
    ap.add_argument("--smoothing", type=float, nargs="+", default=[0.5])
    ap.add_argument("--band", type=float, nargs=2, default=None)
    ap.add_argument("--offset-deg", type=float, default=0.0, help="the robot turned away from the speaker")
    cache.add_option(ap)
    args = ap.parse_args()
    cache.use(args.cache)
    base = load_scenario(args.scenario)
    seeds: list[int] = args.seeds
    print(f"scenario {base.name}, seeds {seeds_text(seeds)}, {args.seconds:g} s per distance, "
          f"windows after {args.settle:g} s")  # fmt: skip
    for smoothing in args.smoothing:
        cfg = DistanceConfig(smoothing=smoothing)
        if args.band:
            cfg = dataclasses.replace(cfg, band=tuple(args.band))
        # values[kind][distance] -> list of per-seed arrays of window values
        values: dict[str, dict[float, list[np.ndarray]]] = {k: {r: [] for r in DISTANCES} for k in KINDS}
        for seed in seeds:
            s = dataclasses.replace(base, seed=seed)
            for r in DISTANCES:
                x = recording(s, r, args.seconds, args.offset_deg)
                recs = [q for q in distance_of_signal(x, 48000, cfg) if q.stamp * 1e-9 >= args.settle]
                for k in KINDS:
                    values[k][r].append(np.array([getattr(q, k) for q in recs]))
        print(
            f"\nsmoothing {smoothing:g} s, band {cfg.band[0]:g}-{cfg.band[1]:g} Hz, "
            f"frame {cfg.frame * 48000:.0f} samples"
        )
        print("r (m)  " + "  ".join(f"{k + ' mean':>11} {'sd win':>6} {'sd seed':>7}" for k in KINDS))
        for r in DISTANCES:
            cells = []
            for k in KINDS:
                per_seed = [v.mean() for v in values[k][r]]
                within = float(np.mean([v.std() for v in values[k][r]]))
                cells.append(f"{np.mean(per_seed):11.2f} {within:6.2f} {np.std(per_seed):7.2f}")
            print(f"{r:5.2f}  " + "  ".join(cells))
        print("\nfeature  slope dB/doubling  monotone  1-m window noise (m)  1-m seed noise (m)")
        for k in KINDS:
            means = np.array([np.mean([v.mean() for v in values[k][r]]) for r in DISTANCES])
            slope = np.polyfit(np.log2(DISTANCES), means, 1)[0]
            monotone = bool(np.all(np.diff(means) < 0))
            i = DISTANCES.index(1.0)
            local = (means[i + 1] - means[i - 1]) / (DISTANCES[i + 1] - DISTANCES[i - 1])  # dB per m at 1 m
            within = float(np.mean([v.std() for v in values[k][1.0]]))
            across = float(np.std([v.mean() for v in values[k][1.0]]))
            print(f"{k:7}  {slope:17.2f}  {monotone!s:>8}  {within / abs(local):21.2f}  {across / abs(local):18.2f}")


if __name__ == "__main__":
    main()
