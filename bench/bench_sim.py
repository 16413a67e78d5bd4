"""Bench: the simulated closed loop over seeds, the paper's settings against the "robust" preset (issue 6).

For each shipped scenario (paper-a, paper-b, hard-behind) and each preset, `--seeds` seeds are run
with `soundservo sim` machinery (one log each, in a temporary folder, two at a time with
analysis.batch.map_logs) and measured from the simulator's truth with analysis.metrics:

    success: converged (|bearing error| < 5 deg held 1 s) and the final error under 5 deg; for
             paper-b also every final true TDOA within one sample (62.5 us) of its tau*;
    converge: time to converge (s), median over the seeds that converged;
    lag mean / lag p95: bearing error while the source moves, after convergence (deg; the paper
             reports under 10 deg, our goal is under 5), mean over seeds of each run's mean / 95th pct;
    tdoa err: final |true TDOA - tau*| (us), median over seeds and sources (paper-b's goal);
    wall/sim: wall time over simulated time of one run (speed; must be <= 1/3).

Presets:
    paper:  every stage at the paper's values (the code defaults; the scenario's [task.tdoa] and
            [task.track] tables, and any slower speed limit of [task.control], are reset by a
            --config file);
    robust: the scenario files as shipped (their [task.tdoa] and [task.track] tables, see the files).
The last column block gives robust / paper ratios from the same run.

Run: python bench/bench_sim.py [--seeds 20] [--jobs 2] [--duration S] [--scenarios paper-a,paper-b]
[--details] (20 seeds x 3 scenarios x 2 presets: about 5 min on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soundservo.analysis.batch import map_logs  # noqa: E402
from soundservo.analysis.metrics import Thresholds, _source_moving, compute_metrics, load_log  # noqa: E402
from soundservo.sim.run import SimJob, run_job  # noqa: E402
from soundservo.sim.scenario import load_scenario  # noqa: E402
from soundservo.stages.tdoa import TdoaConfig  # noqa: E402
from soundservo.stages.track import TrackerConfig  # noqa: E402

SCENARIOS = ROOT / "data" / "scenarios"
ONE_SAMPLE_US = 1e6 / 16000


# The control law's variants (issue 12), as config overrides (table -> values) on top of a preset.
# The paper's law: the regulator with the paper's gain, no moving-target term, no integral.
LAW_OFF = {"compensation": False, "gain": "paper", "gain_scale": 5.0, "gain_rate": 4000.0, "integral_gain": 0.0}
LAW_ON = {**LAW_OFF, "compensation": True}
VARIANTS: dict[str, tuple[str, dict[str, dict[str, Any]]]] = {
    "paper": ("paper", {"servo": LAW_OFF}),
    "robust": ("robust", {"servo": LAW_OFF}),
    "robust+ff": ("robust", {"servo": LAW_ON}),
    "robust+i": ("robust", {"servo": {**LAW_OFF, "integral_gain": 4.0}}),
    "robust+ff+i": ("robust", {"servo": {**LAW_ON, "integral_gain": 4.0}}),
    "robust+floor": ("robust", {"servo": {**LAW_OFF, "gain": "adaptive", "gain_zero": 5.0, "gain_infinity": 1.0}}),
    "robust+ff+floor": ("robust", {"servo": {**LAW_ON, "gain": "adaptive", "gain_zero": 5.0, "gain_infinity": 1.0}}),
    "robust+ff+floor2": ("robust", {"servo": {**LAW_ON, "gain": "adaptive", "gain_zero": 5.0, "gain_infinity": 2.0}}),
    "robust+ff+const3": ("robust", {"servo": {**LAW_ON, "gain": "constant", "gain_zero": 3.0}}),
    "default+shrink": ("robust", {"servo": {"compensation_shrink": True}}),
    "default+ahead": ("robust", {"servo": {"compensation_ahead": 3e-5}}),
    "default": ("robust", {}),  # the code defaults on top of the scenario files
}
# Seed sets: tune on one, report on the other (never the same).
SEED_SETS = {"tune": 0, "report": 1000}


def paper_tables(scenario: str) -> dict[str, dict[str, Any]]:
    """The tables that put back the paper's value of every key the scenario's tables set, and the
    robot's own speed limits (the Pioneer's, SPEC section 4) in place of a slower [task.control]."""
    s = load_scenario(SCENARIOS / f"{scenario}.toml")
    tables: dict[str, dict[str, Any]] = {}
    for table, cls, keys in (("tdoa", TdoaConfig, s.task.tdoa), ("track", TrackerConfig, s.task.track)):
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        tables[table] = {k: defaults[k] for k in keys}
    tables["servo"] = {"max_u": s.robot.max_u, "max_omega": s.robot.max_omega}
    return tables


def variant_config(folder: Path, scenario: str, variant: str) -> str | None:
    """A --config file for one variant: its preset's tables, then its overrides (None: nothing to set)."""
    preset, overrides = VARIANTS[variant]
    tables = paper_tables(scenario) if preset == "paper" else {}
    for table, values in overrides.items():
        tables[table] = {**tables.get(table, {}), **values}
    if not tables:
        return None
    lines = []
    for table, values in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path = folder / f"{variant}-{scenario}.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def measure(job: SimJob) -> dict[str, Any]:
    """Run one job to its log and measure it (in a worker process)."""
    t0 = time.monotonic()
    run_job(job)
    wall = time.monotonic() - t0
    d = load_log(job.output)
    m = compute_metrics(d)
    v = m.values
    lag_p95 = None
    b = m.bearing
    if b is not None and b.converged_at is not None:
        moving = _source_moving(d, b.t, Thresholds())
        sel = (b.t >= b.converged_at) & (moving if moving is not None else False)
        if np.any(sel):
            lag_p95 = float(np.percentile(b.norm_deg[sel], 95))
    err_us = np.abs(d.truth_tau[-1] - d.track_desired[-1]) * 1e6 if d.track_t.size and d.truth_t.size else None
    simulated = (d.end_ns - d.start_ns) / 1e9
    Path(job.output).unlink()
    return {
        "converge": v["converge_time_s"], "final": v["final_error_deg"], "lag_mean": v["lag_mean_deg"],
        "lag_p95": lag_p95, "tdoa_err": None if err_us is None else err_us.tolist(),
        "speed": wall / simulated if simulated > 0 else math.nan,
    }  # fmt: skip


def success(row: dict[str, Any], scenario: str) -> bool:
    ok = row["converge"] is not None and row["final"] is not None and row["final"] < 5.0
    if scenario == "paper-b":
        ok = ok and row["tdoa_err"] is not None and max(row["tdoa_err"]) < ONE_SAMPLE_US
    return ok


def _median(values: list[float | None]) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def _mean(values: list[float | None]) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else math.nan


def summarise(rows: list[dict[str, Any]], scenario: str) -> dict[str, float]:
    return {
        "success": float(np.mean([success(r, scenario) for r in rows])) if rows else math.nan,
        "converge": _median([r["converge"] for r in rows]),
        "lag_mean": _mean([r["lag_mean"] for r in rows]),
        "lag_p95": _mean([r["lag_p95"] for r in rows]),
        "tdoa_err": _median([e for r in rows if r["tdoa_err"] for e in r["tdoa_err"]]),
        "speed": _median([r["speed"] for r in rows]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds [each scenario's]")
    ap.add_argument("--scenarios", default="paper-a,paper-b,hard-behind")
    ap.add_argument("--details", action="store_true", help="also print one row per run")
    ap.add_argument("--variants", default="paper,robust", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument(
        "--seed-set",
        choices=sorted(SEED_SETS),
        default="tune",
        help="tune: seeds 0..N-1 (used to choose settings); report: 1000..1000+N-1 (never tuned on)",
    )
    ap.add_argument("--skip", type=int, default=0, help="start this many seeds into the set (to run it in parts)")
    args = ap.parse_args()
    names = args.scenarios.split(",")
    variants = args.variants.split(",")
    first = SEED_SETS[args.seed_set] + args.skip
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        jobs, keys = [], []
        for name in names:
            configs = {v: variant_config(folder, name, v) for v in variants}
            for preset, config in configs.items():
                for seed in range(first, first + args.seeds):
                    out = str(folder / f"{name}-{preset}-{seed:03d}.mcap")
                    jobs.append(SimJob(str(SCENARIOS / f"{name}.toml"), out, seed, args.duration, config=config))
                    keys.append((name, preset))
        t0 = time.monotonic()
        outcomes = map_logs(measure, jobs, jobs=args.jobs, label="bench_sim")
        elapsed = time.monotonic() - t0
    results: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for key, o in zip(keys, outcomes, strict=True):
        if not o.ok:
            print(f"failed {key}: {o.error}", file=sys.stderr)
            continue
        results.setdefault(key, []).append(o.value)
        if args.details:
            print(key, o.value)
    print(f"seeds {first}-{first + args.seeds - 1} ({args.seed_set} set) per scenario and variant, "
          f"{len(jobs)} runs in {elapsed:.0f} s\n")  # fmt: skip
    print("| scenario | variant | success | converge s | lag mean deg | lag p95 deg | tdoa err us | wall/sim |")
    print("|---|---|---|---|---|---|---|---|")
    base = variants[0]
    for name in names:
        s = {p: summarise(results.get((name, p), []), name) for p in variants}
        for p in variants:
            r = s[p]
            print(f"| {name} | {p} | {r['success']:.0%} | {r['converge']:.2f} | {r['lag_mean']:.1f} | "
                  f"{r['lag_p95']:.1f} | {r['tdoa_err']:.0f} | {r['speed']:.3f} |")  # fmt: skip
        for p in variants[1:]:
            ratio = {k: s[p][k] / s[base][k] if s[base][k] else math.nan for k in s[base]}
            cells = " | ".join(
                f"{ratio[k]:.2f}" for k in ("success", "converge", "lag_mean", "lag_p95", "tdoa_err", "speed")
            )
            print(f"| {name} | {p}/{base} | {cells} |")


if __name__ == "__main__":
    main()
