"""Bench: the tracker on simulated reverberant runs (issue 4), for the paper's tracker and the filters.

Scene (robot still, d = 0.31 m, D_x = 0.1 m, room 7 x 5.5 x 3 m, SNR 20 dB, pyroomacoustics image
sources with a shared late tail, see tests/stages/test_track.py:render):
    source 1: real read speech (LibriSpeech, data/speech), 1.5 m away, still for 1 s at -50 deg, then
              on an arc to +10 deg at 6 deg/s; silent from 6 s to 7 s (the 1 s loss);
    source 2 (second table only): the paper's noise bursts (25 ms on, 25 ms off), 10 dB below the
              speech, still at +50 deg, 2 m away.
Init: init-cluster on the first second (18 windows), or the true TDOAs (--init truth, to measure the
tracker alone). Then for each tracker mode, per RT60:
    within 1: fraction of windows whose tracked TDOA is within one sample (62.5 us) of the truth;
    swaps: times the labels took each other's source (each within one sample of the other truth);
    reacq: time from the end of the loss until source 1 is tracked within one sample for 3 windows
           (inf: never; nan: the tracker was not on the source in the 0.5 s before the loss);
    cost: mean time of one Tracker.step (us).

Run: python bench/bench_track.py [--seconds 12] [--seeds 2] [--init cluster|truth] (about 1 min for 4 seeds)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soundservo.log.records import TdoaInit, TdoaTrack  # noqa: E402
from soundservo.stages.init_cluster import InitClusterConfig, init_cluster  # noqa: E402
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal  # noqa: E402
from soundservo.stages.track import Tracker, TrackerConfig, window_dt  # noqa: E402
from tests.stages.test_track import SAMPLE, arc, bursts, render, truth_of, window_truth  # noqa: E402

RATE = 16000
BLOCK = 0.1
LOSS = (6.0, 7.0)
NOISE_DB = -10.0  # power of the noise-burst source re the speech (the speech is the one to follow)
MODES = {
    "paper": TrackerConfig(d_x=0.1, l_hat=1.5),
    "alpha-beta": TrackerConfig(d_x=0.1, l_hat=1.5, filter="alpha-beta"),
    "kalman": TrackerConfig(d_x=0.1, l_hat=1.5, filter="kalman"),
}


def scene(rt60: float, seconds: float, seed: int, sources: int) -> tuple[list, np.ndarray]:
    """Peaks of the scene and the truth per block (blocks x sources, s)."""
    speech, rate = sf.read(ROOT / "data" / "speech" / "librispeech_198-209-0000.ogg", dtype="float64")
    assert rate == RATE
    n = round(seconds * RATE)
    start = (seed * 3 * RATE) % max(1, speech.size - n)
    voice = np.resize(speech[start:], n) * 0.1 / np.max(np.abs(speech))
    voice[round(LOSS[0] * RATE) : round(LOSS[1] * RATE)] = 0.0
    blocks = round(seconds / BLOCK)
    still = round(1.0 / BLOCK)
    sweep = np.linspace(-50, -50 + 6 * (seconds - 1), blocks - still)  # 6 deg/s after the first second
    paths = [arc(np.r_[np.full(still, -50.0), sweep], 1.5)]
    signals = [voice]
    if sources == 2:
        noise = bursts(seconds, RATE, seed)
        noise *= np.sqrt(np.mean(voice**2) / np.mean(noise**2)) * 10 ** (NOISE_DB / 20)  # re the speech
        paths.append(arc(np.full(blocks, 50.0), 2.0))
        signals.append(noise)
    x = render(paths, signals, rt60=rt60, snr_db=20.0, seed=seed)
    truth = np.column_stack([truth_of(p) for p in paths])
    return tdoa_of_signal(x, RATE, TdoaConfig()), truth


def run(peaks: list, init, config: TrackerConfig) -> tuple[list, float]:
    tracker, previous, out = Tracker(init, config), None, []
    t0 = time.perf_counter()
    for p in peaks:
        out.append(tracker.step(p, None, window_dt(previous, p.stamp)))
        previous = p.stamp
    return out, (time.perf_counter() - t0) / len(peaks)


def metrics(tracks: list, truth_blocks: np.ndarray) -> dict[str, float]:
    k = truth_blocks.shape[1]
    tdoa = np.array([t.tdoa for t in tracks])
    truth = np.column_stack([window_truth(tracks, truth_blocks[:, i], BLOCK) for i in range(k)])
    ok = np.abs(tdoa - truth) <= SAMPLE
    swaps = 0
    if k == 2:
        swapped = (np.abs(tdoa[:, 0] - truth[:, 1]) <= SAMPLE) & (np.abs(tdoa[:, 1] - truth[:, 0]) <= SAMPLE)
        swaps = int(np.sum(swapped[1:] & ~swapped[:-1]) + swapped[0])
    ends = np.array([t.stamp for t in tracks]) * 1e-9
    before = (ends > LOSS[0] - 0.5) & (ends <= LOSS[0])
    after = np.flatnonzero(ends > LOSS[1] + 0.0266)  # windows whose centre is after the loss
    good = ok[after, 0]
    run3 = np.flatnonzero(good[:-2] & good[1:-1] & good[2:])
    reacq = ends[after[run3[0]]] - LOSS[1] if run3.size else np.inf
    if ok[before, 0].mean() < 0.5:  # not on the source before the loss: nothing to re-acquire
        reacq = np.nan
    return {"within1": ok.mean(axis=0), "swaps": swaps, "reacq": reacq}


def front_end_quality(peaks: list, truth_blocks: np.ndarray) -> str:
    """How good the peaks themselves are: best peak within one sample / truth among the 5 best."""
    tracks = [TdoaTrack(p.stamp, [0.0], [True], [0.0]) for p in peaks]
    out = []
    for i in range(truth_blocks.shape[1]):
        truth = window_truth(tracks, truth_blocks[:, i], BLOCK)
        pairs = list(zip(peaks, truth, strict=True))
        best = np.mean([p.tdoa.size > 0 and abs(p.tdoa[0] - t) <= SAMPLE for p, t in pairs])
        any5 = np.mean([np.any(np.abs(p.tdoa - t) <= SAMPLE) for p, t in pairs])
        out.append(f"{best:.0%}/{any5:.0%}")
    return " ".join(out)


def table(rt60s: list[float], seconds: float, seeds: int, sources: int, init_from: str) -> None:
    print(f"\n{sources} source(s): within 1 = fraction of windows within one sample of the truth, per source")
    head = (
        f"{'RT60':>5} {'seed':>4} {'tracker':>10} {'within 1':>15} {'swaps':>5} {'reacq s':>7} {'us/win':>6}"
    )
    print(head + "  front end (best/in 5 best)")
    rows: dict[str, list] = {m: [] for m in MODES}
    for rt60 in rt60s:
        for seed in range(seeds):
            peaks, truth = scene(rt60, seconds, seed, sources)
            init = init_cluster(peaks[:18], InitClusterConfig(sources=sources, windows=18))
            if init_from == "truth":  # isolate the tracker from init-cluster's mistakes
                init = TdoaInit(init.stamp, np.sort(truth[0]), init.frequency, init.mean_rank, init.windows)
            fe = front_end_quality(peaks, truth)
            fe += f"  init off by {np.max(np.abs(init.tdoa - np.sort(truth[0]))) / SAMPLE:.2f} samples"
            for mode, config in MODES.items():
                tracks, cost = run(peaks, init, config)
                m = metrics(tracks, truth)
                rows[mode].append((rt60, m, cost))
                within = " ".join(f"{w:6.1%}" for w in m["within1"])
                print(
                    f"{rt60:5.2f} {seed:4d} {mode:>10} {within:>15} {m['swaps']:5d} {m['reacq']:7.2f} "
                    f"{cost * 1e6:6.0f}  {fe}"
                )
    print("mean over runs:")
    for mode, r in rows.items():
        for rt60 in rt60s:
            sel = [x for x in r if x[0] == rt60]
            w = np.mean([x[1]["within1"] for x in sel], axis=0)
            times = np.array([x[1]["reacq"] for x in sel])
            reacq = np.median(times[~np.isnan(times)]) if (~np.isnan(times)).any() else np.nan
            swaps, cost = sum(x[1]["swaps"] for x in sel), np.mean([x[2] for x in sel]) * 1e6
            within = " ".join(f"{v:6.1%}" for v in w)
            print(f"{rt60:5.2f} {'':4} {mode:>10} {within:>15} {swaps:5d} {reacq:7.2f} {cost:6.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--rt60", type=float, nargs="*", default=[0.3, 0.58, 0.9])
    ap.add_argument(
        "--init", choices=["cluster", "truth"], default="cluster", help="where the init comes from"
    )
    args = ap.parse_args()
    print(f"init from {args.init}; {args.seconds:g} s per run, {args.seeds} runs per RT60")
    for sources in (1, 2):
        table(args.rt60, args.seconds, args.seeds, sources, args.init)


if __name__ == "__main__":
    main()
