"""Bench: the simulated closed loop over seeds, the paper's settings against the default preset.

For each shipped scenario (paper-a, paper-b, hard-behind, fast-target; others by name) and each variant,
the `--seeds` are run with `soundservo sim` machinery (one log each, in a temporary folder, two at a time with
analysis.batch.map_logs) and measured from the simulator's truth with analysis.metrics:

    success: converged (|bearing error| < 5 deg held 1 s) and the final error under 5 deg; for
             paper-b also every final true TDOA within one sample (62.5 us) of its tau*;
    converge: time to converge (s), median over the seeds that converged;
    lag mean / lag p95: bearing error while the source moves, after convergence (deg; the paper
             reports under 10 deg, our goal is under 5), mean over seeds of each run's mean / 95th pct;
    reach p95: the same 95th percentile counting only the times the source's angular rate seen from
             the robot is within its max_omega (analysis.metrics' lag_p95_reachable_deg), mean over
             seeds; reach max: the largest of the runs' values;
    follow p95: the same counting only the times an ideal follower within the robot's turn rate,
             angular acceleration and latency is on the source (analysis.metrics'
             lag_p95_followable_deg: neither a stretch faster than max_omega, nor a stop, start or
             reversal no such robot follows, counts), mean over seeds; follow max: the largest of the
             runs' values; follow < 10: the share of runs under 10 deg (fast-target's goal);
    tdoa err: final |true TDOA - tau*| (us), median over seeds and sources (paper-b's goal);
    wall/sim: wall time over simulated time of one run (speed; must be <= 1/3).

Variants (`VARIANTS`: a preset by name, and option layers on top of the scenario, nothing copied):
    default: the scenario files as shipped (they name the `default` preset, and may change single
             settings of it, each with its reason in the file);
    paper:   `--preset paper`, with the robot's own speed limits (the scenario's [robot] max_u and
             max_omega, the Pioneer's) in place of a scenario's slower [task.servo] limits: every
             stage at the paper's values.
    law-off: the default preset with the paper's law (the regulator, the paper's gain, no
             moving-target term), the tracker as in the default (it models the robot);
    law-off-no-ego: the default before the moving-target law (law-off, and equation 21 driven by
             the command);
    term-no-ego: the default law with equation 21 driven by the command (the tracker without ego_*);
             ff-paper-gain, floor-only, term+floor, default+i, no-shrink, default+ahead: the parts
             of the law one at a time;
    fast:    for a target near the robot's turn rate (FAST: the grid's rate jumps, the term bounded by
             what a max_omega turn gives, no fade on the rate's spread, no shrink, compensation_ahead);
    fast-follow: FAST and the term kept through the target's silences (hold_when_lost off, the term
             faded over 1.5 s of prediction, compensation_hold);
    first-still: the default with the two-source first step still (init_cluster.turn = 0, before its
             turn in place); first-best, first-onset-0.5: earlier first-step rules;
    anything else is read as options on the default, `key=value;table.key=value` (a key without a
             table is [servo]'s), e.g. "compensation_gain=0.7;track.ego_latency=0.1" (for tuning).
The ratio lines give default / paper and default / law-off from the same run.

Seeds: `--seeds 1000-1039` (or 1000:1040, as `soundservo sim --seeds`). Settings were tuned on seeds
0-39; report on a disjoint set (the README's table: --seeds 1000-1039).

Run: python -m bench.bench_sim [--seeds 1000-1039] [--jobs 2] [--duration S]
[--scenarios paper-a,paper-b] [--variants default,paper] [--details] (40 seeds x 4 scenarios x 2
variants: about 20 min on 2 free cores).
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.analysis.batch import map_logs
from soundservo.analysis.metrics import Thresholds, _source_moving, compute_metrics, load_log
from soundservo.sim.run import SimJob, run_job
from soundservo.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "data" / "scenarios"
ONE_SAMPLE_US = 1e6 / 16000
FOLLOW_GOAL_DEG = 10.0  # fast-target's goal: each run's follow p95 under this


def _pioneer_limits(scenario: str) -> dict[str, dict[str, float]]:
    r = load_scenario(SCENARIOS / f"{scenario}.toml").robot
    return {"servo": {"max_u": r.max_u, "max_omega": r.max_omega}}


# The control law's variants on top of the default preset: the paper's law (the regulator
# with the paper's gain, no moving-target term) and the parts of the default law one at a time.
LAW_OFF = {"compensation": False, "gain": "paper", "integral_gain": 0.0}
_LAW = {
    "law-off": LAW_OFF,
    "ff-paper-gain": {**LAW_OFF, "compensation": True},
    "floor-only": {**LAW_OFF, "gain": "adaptive", "gain_zero": 5.0, "gain_infinity": 1.0},
    "term+floor": {**LAW_OFF, "compensation": True, "gain": "adaptive", "gain_zero": 5.0, "gain_infinity": 1.0},
    "default+i": {"integral_gain": 4.0},
    "no-shrink": {"compensation_shrink": False},
    "default+ahead": {"compensation_ahead": 3e-5},
}
# equation 21 driven by the command (the paper's, and the tracker before the moving-target law)
EGO_OFF = {"ego_latency": 0.0, "ego_accel_u": None, "ego_accel_omega": None}

# a target near the robot's turn rate (fast-target): rate jumps in the grid, the term bounded by what
# a max_omega turn gives, not faded on the rate's spread nor shrunk, letting go ahead of the source
FAST = {
    "track": {"grid": {"max_rate": 16.0, "rate_jump": 1.0}},
    "servo": {"compensation_reach": 1.0, "compensation_sigma": None, "compensation_shrink": False,
              "compensation_ahead": 3e-5},
}  # fmt: skip
# FAST, and the term kept through a silence of the source: the law acting on the predicted track
# while it is lost, the term faded over 1.5 s of prediction instead of 0.5 s
FAST_FOLLOW = {"track": FAST["track"], "servo": {**FAST["servo"], "hold_when_lost": False, "compensation_hold": 1.5}}

# name -> (preset, function of the scenario name giving option tables on top of the scenario)
VARIANTS: dict[str, tuple[str | None, Any]] = {
    "default": (None, lambda scenario: {}),
    "paper": ("paper", _pioneer_limits),
    **{name: (None, lambda scenario, law=law: {"servo": law}) for name, law in _LAW.items()},
    "law-off-no-ego": (None, lambda scenario: {"servo": LAW_OFF, "track": EGO_OFF}),
    "term-no-ego": (None, lambda scenario: {"track": EGO_OFF}),
    "fast": (None, lambda scenario: FAST),
    "fast-follow": (None, lambda scenario: FAST_FOLLOW),
    # the first step: the paper's selection of the K best-scored clusters, and longer listening
    "first-best": (None, lambda scenario: {"init_cluster": {"selection": "best"}}),
    "first-n40": (None, lambda scenario: {"init_cluster": {"multi_windows": 40}}),
    "first-n100": (None, lambda scenario: {"init_cluster": {"multi_windows": 100}}),
    "first-no-anchor": (None, lambda scenario: {"init_cluster": {"selection": "coactivity"}}),  # before the anchor
    "first-no-onset": (None, lambda scenario: {"init_cluster": {"anchored_onset_weight": 0.0, "onset_weight": 0.0}}),
    "first-n200": (None, lambda scenario: {"init_cluster": {"multi_windows": 200}}),
    "first-onset-0.5": (None, lambda scenario: {"init_cluster": {"onset_weight": 0.5}}),  # one source, before
    "first-still": (None, lambda scenario: {"init_cluster": {"turn": 0.0}}),  # two sources: no turn (before)
    # front-end candidates (onset weighting over the 4 frames before each frame)
    "onset4": (None, lambda scenario: {"tdoa": {"onset_frames": 4}}),
    "onset4-d0.7": (None, lambda scenario: {"tdoa": {"onset_frames": 4, "context_decay": 0.7}}),
    "no-onset": (None, lambda scenario: {"tdoa": {"onset_frames": 0, "context_decay": 0.5}}),  # before
    "confidence-gate": (None, lambda scenario: {"tdoa": {"gate_confidence": 0.38}}),
    "band200": (None, lambda scenario: {"tdoa": {"band": (200.0, 8000.0)}}),  # only 200 Hz-Nyquist
    "band300": (None, lambda scenario: {"tdoa": {"band": (300.0, 8000.0)}}),
    "full-band": (None, lambda scenario: {"tdoa": {"band": None}}),
}


def _parsed(value: str) -> Any:
    """An option's value written on the command line: true/false, none, a number, else the string."""
    low = value.lower()
    if low in ("true", "false"):
        return low == "true"
    if low == "none":
        return None
    try:
        return float(value)
    except ValueError:
        return value


def _variant(variant: str) -> tuple[str | None, Any]:
    """A named variant, or options on the default: "compensation=true;track.ego_latency=0.05" (a key
    without a table is [servo]'s)."""
    if variant in VARIANTS:
        return VARIANTS[variant]
    tables: dict[str, dict[str, Any]] = {}
    for part in variant.split(";"):
        key, value = part.split("=", 1)
        table, _, name = key.rpartition(".")
        head, *groups = (table or "servo").split(".")  # "track.grid.sigma": [track.grid] sigma
        node = tables.setdefault(head, {})
        for group in groups:
            node = node.setdefault(group, {})
        node[name] = _parsed(value)
    return None, lambda scenario: tables


def _job(name: str, variant: str, seed: int, folder: Path, duration: float | None) -> SimJob:
    preset, options = _variant(variant)
    tables = tuple((t, tuple(v.items())) for t, v in options(name).items())
    out = str(folder / f"{name}-{abs(hash(variant))}-{seed:04d}.mcap")
    return SimJob(str(SCENARIOS / f"{name}.toml"), out, seed, duration, options=tables, preset=preset)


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
        "lag_p95": lag_p95, "reach_p95": v["lag_p95_reachable_deg"], "follow_p95": v["lag_p95_followable_deg"],
        "tdoa_err": None if err_us is None else err_us.tolist(),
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
        "reach_p95": _mean([r["reach_p95"] for r in rows]),
        "reach_max": max((r["reach_p95"] for r in rows if r["reach_p95"] is not None), default=math.nan),
        "follow_p95": _mean([r.get("follow_p95") for r in rows]),
        "follow_max": max((r["follow_p95"] for r in rows if r.get("follow_p95") is not None), default=math.nan),
        "follow_ok": float(np.mean([(r.get("follow_p95") or math.inf) < FOLLOW_GOAL_DEG for r in rows])) if rows
        else math.nan,
        "tdoa_err": _median([e for r in rows if r["tdoa_err"] for e in r["tdoa_err"]]),
        "speed": _median([r["speed"] for r in rows]),
    }


def main() -> None:
    ap = BenchParser(description=__doc__.split("\n")[0])
    add_seeds(ap, "1000-1019", "tuning 0-39, report 1000-1039")
    ap.add_argument("--variants", default="default,paper")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds [each scenario's]")
    ap.add_argument("--scenarios", default="paper-a,paper-b,hard-behind,fast-target")
    ap.add_argument("--details", action="store_true", help="also print one row per run")
    args = ap.parse_args()
    names = args.scenarios.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        jobs, keys = [], []
        variants = args.variants.split(",")
        for name in names:
            for variant in variants:
                for seed in args.seeds:
                    jobs.append(_job(name, variant, seed, folder, args.duration))
                    keys.append((name, variant))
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
    seeds = f"seeds {seeds_text(args.seeds)}"
    print(f"{len(args.seeds)} seeds per scenario and variant ({seeds}), {len(jobs)} runs in {elapsed:.0f} s\n")
    print("| scenario | variant | success | converge s | lag mean deg | lag p95 deg | reach p95 deg | reach max deg "
          "| follow p95 deg | follow max deg | follow < 10 | tdoa err us | wall/sim |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        s = {p: summarise(results.get((name, p), []), name) for p in variants}
        for p in variants:
            r = s[p]
            print(f"| {name} | {p} | {r['success']:.0%} | {r['converge']:.2f} | {r['lag_mean']:.1f} | "
                  f"{r['lag_p95']:.1f} | {r['reach_p95']:.1f} | {r['reach_max']:.1f} | {r['follow_p95']:.1f} | "
                  f"{r['follow_max']:.1f} | {r['follow_ok']:.0%} | {r['tdoa_err']:.0f} | "
                  f"{r['speed']:.3f} |")  # fmt: skip
        for base in ("paper", "law-off"):
            if "default" in s and base in s:
                ratio = {k: s["default"][k] / s[base][k] if s[base][k] else math.nan for k in s[base]}
                cells = " | ".join(
                    f"{ratio[k]:.2f}"
                    for k in ("success", "converge", "lag_mean", "lag_p95", "reach_p95", "reach_max", "follow_p95",
                              "follow_max", "follow_ok", "tdoa_err", "speed")
                )
                print(f"| {name} | default/{base} | {cells} |")


if __name__ == "__main__":
    main()
