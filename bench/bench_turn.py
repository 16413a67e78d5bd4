"""Bench: the two-source first step with a turn in place (`soundservo.stages.init_cluster.turn`).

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
the servo commanding the turn: bench/bench_sim.py. The audio is cached (folders rooms-sim-16k,
rooms-ism-16k and paper-b-16k of the cache root, see --cache).

Tuning seeds 0-39; report seeds 1000-1039, 2000-2039 (drawn at the straight-ahead release, unseen
before its choice) and 3000-3039 (drawn at the anchor's cluster release, after its rule was written);
say which in the README.

Run: python -m bench.bench_turn [--seeds 0-39] [--condition rooms paper-b ism] [--turn 20] [--cache DIR]
[--set NAME=VALUE ...] (an InitClusterConfig field for every variant: `--set turned_anchor_reach=0`)
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import math

import numpy as np

from bench import cache, rooms
from bench.bench_first_step import PAPER_B, PAPER_B_AUDIO, SAMPLE, tdoa_config
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.errors import BadInput
from soundservo.log.records import Audio, Message, Odometry, TdoaPeaks
from soundservo.log.topics import AUDIO, ODOM, PEAKS
from soundservo.sim.scenario import load_scenario
from soundservo.stages.init_cluster import InitClusterConfig, InitClusterStage
from soundservo.stages.init_cluster.turn import turn_profile
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal


def headings(config: InitClusterConfig, period: float):
    """The robot's heading (rad from the start) at t (s) for the first step `config`, windows `period` s."""
    t0, span = config.still_count * period, config.turn_windows * period

    def at(t: float) -> float:
        return turn_profile((t - t0) / span, math.radians(config.turn), span)[0] if config.turning else 0.0

    return at


def turning_audio(condition: str, seed: int, config: InitClusterConfig, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The first step's audio (n, 2) at 16 kHz, the robot turning as `config` says, and the truth (2,)
    at the start heading. paper-b's is cached in PAPER_B_AUDIO, named by the headings of its blocks."""
    seconds = (config.window_count + 3) * period
    at = headings(config, period)
    if condition in ("rooms", "ism"):
        room = rooms.still(seed, seconds)
        render = rooms.render_turning if condition == "rooms" else rooms.render_ism_turning
        return render(room, config.still_count * period, at).astype(np.float64), rooms.truth(room)[0]
    s = dataclasses.replace(load_scenario(PAPER_B), seed=seed)
    x, y, th = s.start_pose()
    n, step = round(seconds * rooms.RATE), round(rooms.BLOCK * rooms.RATE)
    blocks = [(lo, min(step, n - lo)) for lo in range(0, n, step)]
    turns = [at((lo + m / 2) / rooms.RATE) for lo, m in blocks]

    def render() -> np.ndarray:
        r, out = s.renderer(rate=rooms.RATE), np.zeros((n, 2))
        for (lo, m), turn in zip(blocks, turns, strict=True):
            out[lo : lo + m] = r.render(lo, m, (x, y, th + turn), s.source_positions(0.0))
        return out.astype(np.float32)

    tag = cache.scenario_digest(s, n, step, turns, inspect.getsource(turning_audio))
    path = cache.cache_dir(PAPER_B_AUDIO) / f"turning-{seed}-{seconds:.3f}s-{tag}.npy"
    return cache.cached_array(path, render).astype(np.float64), s.true_tdoa((x, y, th), 0.0)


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
    ap = BenchParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_seeds(ap, "0-39", "tuning 0-39, report 1000-1039, 2000-2039, 3000-3039")
    ap.add_argument("--condition", nargs="*", default=["rooms", "paper-b"], choices=["rooms", "paper-b", "ism"])
    ap.add_argument("--turn", type=float, nargs="*", default=[20.0], help="turn amplitudes (deg) to measure")
    cache.add_option(ap)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="an InitClusterConfig field")
    args = ap.parse_args()
    cache.use(args.cache)
    seeds: list[int] = args.seeds
    tdoa = tdoa_config("default", [])
    period = tdoa.frames * tdoa.frame_length
    base = InitClusterConfig(sources=2, **overrides(args.set))
    n, m = base.still_count, base.turn_windows
    variants = {
        f"still N={n}": dataclasses.replace(base, turn=0.0),
        f"still N={n + m}": dataclasses.replace(base, turn=0.0, multi_windows=n + m),
        **{f"turn {t:g} deg, {n}+{m}": dataclasses.replace(base, turn=t) for t in args.turn},
    }
    print(f"seeds {seeds_text(seeds)}; both sources within 2 samples at the start heading")
    head = " ".join(f"{name:>20}" for name in variants)
    print(f"{'condition':>10} {head}  misses (seed: one digit per variant)")
    for condition in args.condition:
        rows = {seed: [found(condition, seed, c, tdoa, period) for c in variants.values()] for seed in seeds}
        rates = np.mean(list(rows.values()), axis=0)
        misses = " ".join(f"{s}:{''.join(str(int(v)) for v in r)}" for s, r in rows.items() if not all(r))
        print(f"{condition:>10} " + " ".join(f"{r:20.0%}" for r in rates) + f"  {misses}")


if __name__ == "__main__":
    main()
