"""Bench: the two-source first step with a turn in place (issue 11; `soundservo.stages.init_cluster.turn`).

The robot listens still for N windows, then turns in place (+turn, -turn and back, at a constant rate)
for M more windows; the init-cluster stage pools every window at the heading it started at, each
window's heading from /odom (here the rendered heading, as stale as the servo's: the odometry of the
window before). The same rooms as bench/bench_first_step.py: `rooms` (generated rooms, speech and the
paper's bursts, still sources 1-3 m away) and `paper-b` (its start pose, 3 m from the sources), both
rendered block by block with the robot's heading (bench/rooms.render_turning; the scenario's renderer
for paper-b). Against the still first step over N windows (the default before the turn) and over N + M
windows (as long a listen, the robot still), in the same run; within 2 samples of both truths at the
start heading = found. `ism`: the generated rooms through pyroomacoustics' image sources
(bench/rooms.render_ism_turning: the responses recomputed every 0.5 deg of heading). Closed loop with
the servo commanding the turn: bench/bench_sim.py.

Tuning seeds 0-39; report seeds 1000-1039, 2000-2039 (drawn at the straight-ahead release, unseen
before its choice) and 3000-3039 (drawn at the anchor's cluster release, after its rule was written);
say which in the README.

Run: python bench/bench_turn.py [--seeds 0:40] [--condition rooms paper-b ism] [--turn 20] [--cache DIR]
[--set NAME=VALUE ...] (an InitClusterConfig field for every variant: `--set turned_anchor_reach=0`)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import rooms  # noqa: E402
from bench.bench_first_step import SAMPLE, tdoa_config  # noqa: E402
from soundservo.errors import BadInput  # noqa: E402
from soundservo.log.records import Audio, Message, Odometry, TdoaPeaks  # noqa: E402
from soundservo.log.topics import AUDIO, ODOM, PEAKS  # noqa: E402
from soundservo.sim.scenario import load_scenario  # noqa: E402
from soundservo.stages.init_cluster import InitClusterConfig, InitClusterStage  # noqa: E402
from soundservo.stages.init_cluster.turn import turn_profile  # noqa: E402
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal  # noqa: E402


def headings(config: InitClusterConfig, period: float):
    """The robot's heading (rad from the start) at t (s) for the first step `config`, windows `period` s."""
    t0, span = config.still_count * period, config.turn_windows * period

    def at(t: float) -> float:
        return turn_profile((t - t0) / span, math.radians(config.turn), span)[0] if config.turning else 0.0

    return at


def turning_audio(condition: str, seed: int, config: InitClusterConfig, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The first step's audio (n, 2) at 16 kHz, the robot turning as `config` says, and the truth (2,)
    at the start heading."""
    seconds = (config.window_count + 3) * period
    at = headings(config, period)
    if condition in ("rooms", "ism"):
        room = rooms.still(seed, seconds)
        render = rooms.render_turning if condition == "rooms" else rooms.render_ism_turning
        return render(room, config.still_count * period, at).astype(np.float64), rooms.truth(room)[0]
    s = dataclasses.replace(load_scenario(ROOT / "data" / "scenarios" / "paper-b.toml"), seed=seed)
    x, y, th = s.start_pose()
    tag = f"{config.still_count}-{config.turn_windows}-{config.turn:g}" if config.turning else "still"
    path = rooms.CACHE / f"paper-b-turning-{seed}-{seconds:.3f}-{tag}.npy"
    if not path.exists():
        r, n, step = s.renderer(rate=rooms.RATE), round(seconds * rooms.RATE), round(rooms.BLOCK * rooms.RATE)
        out = np.zeros((n, 2))
        for lo in range(0, n, step):
            m = min(step, n - lo)
            out[lo : lo + m] = r.render(lo, m, (x, y, th + at((lo + m / 2) / rooms.RATE)), s.source_positions(0.0))
        rooms.CACHE.mkdir(parents=True, exist_ok=True)
        np.save(path, out.astype(np.float32))
    return np.load(path).astype(np.float64), s.true_tdoa((x, y, th), 0.0)


def first_step(audio: np.ndarray, config: InitClusterConfig, tdoa: TdoaConfig, period: float) -> np.ndarray:
    """The init-cluster stage on the run's messages in time order (each window: the odometry of the
    window before, the audio up to the window's end, its peaks); the TDOAs it emits (s)."""
    pcm = np.round(np.clip(audio, -1, 1) * 32767)
    peaks: list[TdoaPeaks] = tdoa_of_signal(pcm / 32768, rooms.RATE, tdoa)
    at = headings(config, period)
    stage = InitClusterStage(config)
    done = 0
    for p in peaks:
        t = p.stamp * 1e-9
        stage.process(Message(ODOM, p.stamp, Odometry(p.stamp, 0.0, 0.0, at(t - period))))
        end = round(t * rooms.RATE)
        stage.process(Message(AUDIO, p.stamp, Audio(p.stamp, rooms.RATE, pcm[done:end].astype(np.int16))))
        done = end
        for out in stage.process(Message(PEAKS, p.stamp, p)):
            return np.sort(out.record.tdoa)
    return np.sort(stage.finish()[0].record.tdoa)


def found(condition: str, seed: int, config: InitClusterConfig, tdoa: TdoaConfig, period: float) -> bool:
    audio, truth = turning_audio(condition, seed, config, period)
    try:
        taus = first_step(audio, config, tdoa, period)
    except BadInput:
        return False
    return bool(np.all(np.abs(taus - np.sort(truth)) <= 2 * SAMPLE))


def overrides(pairs: list[str]) -> dict[str, object]:
    """`--set NAME=VALUE` pairs as InitClusterConfig fields (VALUE read as JSON: 0, 0.5, null, "x")
    for an ablation of the defaults, e.g. `--set turned_anchor_reach=0` (the rule before it)."""
    fields = {f.name for f in dataclasses.fields(InitClusterConfig)}
    out: dict[str, object] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"--set {pair!r}: not NAME=VALUE with NAME a field of InitClusterConfig")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    seeds = "START:STOP seeds (tuning 0:40, report 1000:1040, 2000:2040, 3000:3040)"
    ap.add_argument("--seeds", default="0:40", help=seeds)
    ap.add_argument("--condition", nargs="*", default=["rooms", "paper-b"], choices=["rooms", "paper-b", "ism"])
    ap.add_argument("--turn", type=float, nargs="*", default=[20.0], help="turn amplitudes (deg) to measure")
    ap.add_argument("--cache", type=Path, default=rooms.CACHE, help="audio cache directory (rendered if absent)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="an InitClusterConfig field")
    args = ap.parse_args()
    rooms.CACHE = args.cache
    lo, hi = (int(v) for v in args.seeds.split(":"))
    tdoa = tdoa_config("default", [])
    period = tdoa.frames * tdoa.frame_length
    base = InitClusterConfig(sources=2, **overrides(args.set))
    n, m = base.still_count, base.turn_windows
    variants = {
        f"still N={n}": dataclasses.replace(base, turn=0.0),
        f"still N={n + m}": dataclasses.replace(base, turn=0.0, multi_windows=n + m),
        **{f"turn {t:g} deg, {n}+{m}": dataclasses.replace(base, turn=t) for t in args.turn},
    }
    print(f"seeds {lo}-{hi - 1}; both sources within 2 samples at the start heading")
    head = " ".join(f"{name:>20}" for name in variants)
    print(f"{'condition':>10} {head}  misses (seed: one digit per variant)")
    for condition in args.condition:
        rows = {seed: [found(condition, seed, c, tdoa, period) for c in variants.values()] for seed in range(lo, hi)}
        rates = np.mean(list(rows.values()), axis=0)
        misses = " ".join(f"{s}:{''.join(str(int(v)) for v in r)}" for s, r in rows.items() if not all(r))
        print(f"{condition:>10} " + " ".join(f"{r:20.0%}" for r in rates) + f"  {misses}")


if __name__ == "__main__":
    main()
