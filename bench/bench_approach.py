"""Bench: come to the speaker and stop 1 m in front of it, by ear, on the approach scenarios.

Each seed is one closed-loop run of the simulator (its own random start heading, noise and tail
draws); s* comes from a recording simulated at the scenario's goal pose. The scenarios (--scenarios,
names in data/scenarios or paths): approach (the paper-a room, the speaker 3 m away), approach-far
(9 x 7 m, RT60 1.1 s, 5 dB SNR, 3.5 m away), approach-talker (approach plus a competing talker 6 dB
weaker and a dishwasher). Measured from the simulator's truth at the end of the run: the range from
the pair's midpoint M to the speaker and the bearing of the speaker seen from M.

    success: |range - 1 m| <= 0.2 m and |bearing| <= 5 deg at the end (the target: >= 95 % in
             approach, >= 90 % in the other two); "0.25": the same within 0.25 m;
    range err: |range - goal| at the end (m), median and 90th percentile over the seeds;
    bearing: |bearing| at the end (deg), median and 90th percentile;
    t reach: first time within 0.2 m and 5 deg (s), median over the seeds that got there.

Variants are option layers on top of the scenario (each --variant is a name followed by its
`table.key=value` settings), e.g.

    python -m bench.bench_approach --seeds 0-7 --variant base --variant s05 distance.smoothing=0.5

Tuning seeds: 0-19; report seeds: 1000-1039 (disjoint). Runs in parallel with --jobs (default 1).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.log.records import Pose2D
from soundservo.log.topics import TRUTH_ROBOT
from soundservo.sim.geometry import bearing, mic_midpoint
from soundservo.sim.loop import SimRun
from soundservo.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
GOAL_M, RANGE_TOL, BEARING_TOL = 1.0, 0.2, 5.0
LOOSE_TOL = 0.25  # m: the tolerance the bench counted before (a second column)
SCENARIOS = ("approach", "approach-far", "approach-talker")


def layer(settings: list[str]) -> dict[str, dict[str, Any]]:
    """`table.key=value` settings as a config layer (values parsed as TOML)."""
    tables: dict[str, dict[str, Any]] = {}
    for item in settings:
        key, _, value = item.partition("=")
        table, _, field = key.partition(".")
        tables.setdefault(table, {})[field] = tomllib.loads(f"v = {value}")["v"]
    return tables


def run_one(args: tuple[str, int, dict[str, dict[str, Any]], float | None]) -> dict[str, Any]:
    path, seed, tables, duration = args
    s = dataclasses.replace(load_scenario(path), seed=seed)
    t0 = time.perf_counter()
    run = SimRun(s, duration=duration, layers=(("bench", tables),) if tables else ())
    src = s.source_positions(0.0)[0]
    d_x = s.robot.d_x
    reach, pose = None, s.start_pose()
    for m in run.messages():
        if m.topic == TRUTH_ROBOT and isinstance(m.record, Pose2D):
            pose = (m.record.x, m.record.y, m.record.theta)
            ell = float(np.linalg.norm(src - mic_midpoint(np.array(pose), d_x)))
            beta = math.degrees(float(bearing(np.array(pose), src, d_x)))
            if reach is None and abs(ell - GOAL_M) <= RANGE_TOL and abs(beta) <= BEARING_TOL:
                reach = m.log_time * 1e-9
    ell = float(np.linalg.norm(src - mic_midpoint(np.array(pose), d_x)))
    beta = math.degrees(float(bearing(np.array(pose), src, d_x)))
    return {
        "seed": seed, "range": ell, "bearing": beta, "reach": reach, "wall": time.perf_counter() - t0,
        "ok": abs(ell - GOAL_M) <= RANGE_TOL and abs(beta) <= BEARING_TOL, "s_star": run.config.distance.desired,
        "loose": abs(ell - GOAL_M) <= LOOSE_TOL and abs(beta) <= BEARING_TOL,
    }  # fmt: skip


def scenario_path(name: str) -> str:
    """A scenario name (data/scenarios/NAME.toml) or a path, as a path."""
    path = ROOT / "data/scenarios" / f"{name}.toml"
    return str(path) if path.is_file() else name


def report(name: str, settings: list[str], rows: list[dict[str, Any]]) -> None:
    """One table row for a variant's runs."""
    err = np.array([abs(r["range"] - GOAL_M) for r in rows])
    bear = np.array([abs(r["bearing"]) for r in rows])
    reach = [r["reach"] for r in rows if r["reach"] is not None]
    ok, loose = sum(r["ok"] for r in rows), sum(r["loose"] for r in rows)
    print(
        f"{name:12} {ok:>3}/{len(rows):<4} {loose:>3}/{len(rows):<4} "
        f"{np.median(err):8.2f} / {np.percentile(err, 90):5.2f}     "
        f"{np.median(bear):8.1f} / {np.percentile(bear, 90):5.1f}     "
        f"{np.median(reach) if reach else math.nan:6.1f}   {' '.join(settings)}"
    )
    sys.stdout.flush()


def detail(r: dict[str, Any]) -> None:
    """One run's line (printed as the run ends, with --details)."""
    print(f"    seed {r['seed']:5d}: range {r['range']:.2f} m, bearing {r['bearing']:+6.1f} deg, "
          f"reach {r['reach']}, s* {r['s_star']:.2f} dB, wall {r['wall']:.0f} s", flush=True)  # fmt: skip


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), metavar="NAME",
                    help=f"scenario names in data/scenarios or paths [{' '.join(SCENARIOS)}]")  # fmt: skip
    add_seeds(ap, "0-7", "tuning 0-19, report 1000-1039")
    ap.add_argument("--duration", type=float, default=None, help="s (default: the scenario's)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--variant", nargs="+", action="append", metavar="NAME [table.key=value ...]")
    ap.add_argument("--details", action="store_true")
    args = ap.parse_args()
    variants = args.variant or [["default"]]
    seeds: list[int] = args.seeds
    for scenario in args.scenarios:
        path = scenario_path(scenario)
        if not Path(path).is_file():
            ap.error(f"no scenario {scenario!r} (a name in data/scenarios or a path)")
        print(f"scenario {Path(path).name}, seeds {seeds_text(seeds)}, goal {GOAL_M} m")
        print(f"{'variant':12} {'success':>8} {'0.25 m':>8} {'range err med/p90 (m)':>20} "
              f"{'bearing med/p90 (deg)':>22} {'t reach':>8}")  # fmt: skip
        for name, *settings in variants:
            jobs = [(path, seed, layer(settings), args.duration) for seed in seeds]
            rows = []
            with ProcessPoolExecutor(args.jobs) as pool:
                for row in pool.map(run_one, jobs):
                    rows.append(row)
                    if args.details:
                        detail(row)
            report(name, settings, rows)


if __name__ == "__main__":
    main()
