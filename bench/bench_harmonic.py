"""Bench: the voiced anchor's evidence (init_cluster/harmonic.py) per frame, against its former form.

The audio: paper-b at its start pose (bench/bench_first_step.paper_b, cached at 16 kHz), scenario seeds
--seeds, --seconds each. Two ways in: "live", 256-sample blocks (each completes one 32 ms frame: the
simulator's and the live path's case, one frame per analysis); "whole", the recording in one block (the
init-cluster command on a WAV-sized block: all its frames in one analysis). The baseline is the former
implementation, kept below (`Baseline`) and run on the same audio in the same process, alternating
with the current one --repeat times (the best run of each counts: the machine is shared).

Each row: the analyses (calls of `_analyse`), the frames, the time per call and per frame of each, the
ratio, and whether the evidence (every frame's harmonicity, best f0, harmonic curve and weight, the
all-bin curve, the final curve) is bit-identical to the baseline's.

Run: python -m bench.bench_harmonic [--seeds 0-1] [--seconds 12] [--repeat 3] [--cache DIR]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench import cache
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.stages.init_cluster import constants as k
from soundservo.stages.init_cluster.harmonic import HarmonicEvidence

LIVE_BLOCK = k.VOICE_HOP  # samples at 16 kHz: one frame completed per block


class Baseline(HarmonicEvidence):
    """The former implementation of `_analyse` and `_onset` (one BLAS product of the whole steering
    matrix per frame, np.pad for the moving average, boolean-indexed onset sums)."""

    def __init__(self, rate: int, a: float) -> None:
        super().__init__(rate, a)
        freq = np.fft.rfftfreq(k.VOICE_FRAME, 1.0 / k.RATE)
        self._usable = freq[self._table] >= k.F_MIN

    def _analyse(self, spec: np.ndarray) -> None:
        left, right = spec[..., 0], spec[..., 1]
        power = np.abs(left) ** 2 + np.abs(right) ** 2
        logp = np.log(power + 1e-20)
        white = logp - _padded_moving_average(logp, k.SMOOTH)
        hs = (white[:, self._table] * self._valid).sum(axis=-1) / self._valid.sum(axis=-1)
        best = np.argmax(hs, axis=1)
        onset = self._onset(power)
        cross = right * np.conj(left)
        phat = cross / np.maximum(np.abs(cross), 1e-20)
        mask = np.zeros(power.shape)
        rows = np.arange(power.shape[0])[:, None]
        use = self._valid[best] & self._usable[best]
        mask[rows, np.where(use, self._table[best], 0)] = use
        weighted = phat * onset
        self._h.append(hs.max(axis=1))
        self._f0.append(k.F0[best])
        self._harmonic.append(np.real((weighted * mask) @ self._steer.T))
        self._harmonic_w.append((onset * mask).sum(axis=1))
        self._all += np.real(weighted.sum(axis=0) @ self._steer.T)
        self._all_w += float(onset.sum())

    def _onset(self, power: np.ndarray) -> np.ndarray:
        history = np.concatenate([self._recent, power])
        t = np.arange(self._recent.shape[0], history.shape[0])
        total, count = np.zeros(power.shape), np.zeros(t.size)
        for j in range(1, k.VOICE_ONSET + 1):
            ok = t - j >= 0
            total[ok] += history[t[ok] - j]
            count += ok
        before = total / np.maximum(count, 1)[:, None]
        self._recent = history[-k.VOICE_ONSET :]
        return np.clip(1.0 - before / np.maximum(power, 1e-30), 0.0, 1.0)


def _padded_moving_average(p: np.ndarray, width: int) -> np.ndarray:
    half = width // 2
    padded = np.pad(p, [(0, 0)] * (p.ndim - 1) + [(half + 1, half)], mode="edge")
    c = np.cumsum(padded, axis=-1)
    return (c[..., width:] - c[..., :-width]) / width


class Timed:
    """Wraps an evidence's `_analyse`: how many calls and frames, and the seconds they took."""

    def __init__(self, evidence: HarmonicEvidence) -> None:
        self.calls, self.frames, self.seconds = 0, 0, 0.0
        analyse = evidence._analyse

        def timed(spec: np.ndarray) -> None:
            start = time.perf_counter()
            analyse(spec)
            self.seconds += time.perf_counter() - start
            self.calls += 1
            self.frames += spec.shape[0]

        evidence._analyse = timed  # type: ignore[method-assign]


def listen(cls: type[HarmonicEvidence], audio: np.ndarray, a: float, block: int) -> tuple[Timed, HarmonicEvidence]:
    """`audio` (n, 2) at 16 kHz pushed in blocks of `block` samples into a `cls` evidence."""
    evidence = cls(k.RATE, a)
    timed = Timed(evidence)
    for start in range(0, audio.shape[0], block):
        evidence.push(audio[start : start + block])
    return timed, evidence


def state(evidence: HarmonicEvidence) -> list[np.ndarray]:
    """Everything the evidence holds and gives, to compare bit by bit."""
    return [
        np.concatenate(evidence._h), np.concatenate(evidence._f0), np.concatenate(evidence._harmonic),
        np.concatenate(evidence._harmonic_w), evidence._all, np.array(evidence._all_w),
        *map(np.asarray, evidence.curve()[1:]),
    ]  # fmt: skip


def identical(a: HarmonicEvidence, b: HarmonicEvidence) -> bool:
    return all(x.tobytes() == y.tobytes() for x, y in zip(state(a), state(b), strict=True))


def measure(audios: list[np.ndarray], a: float, block: int | None, repeat: int) -> tuple[Timed, Timed, bool]:
    """Baseline and current on every recording, alternating `repeat` times: the best total of each
    (calls, frames, seconds) and whether every recording's evidence was bit-identical each time."""
    best: dict[type, Timed] = {}
    same = True
    for _ in range(repeat):
        evidences = {}
        for cls in (Baseline, HarmonicEvidence):
            runs = [listen(cls, x, a, block or x.shape[0]) for x in audios]
            total = Timed(cls(k.RATE, a))
            total.calls, total.frames = sum(t.calls for t, _ in runs), sum(t.frames for t, _ in runs)
            total.seconds = sum(t.seconds for t, _ in runs)
            if cls not in best or total.seconds < best[cls].seconds:
                best[cls] = total
            evidences[cls] = [e for _, e in runs]
        same &= all(map(identical, evidences[Baseline], evidences[HarmonicEvidence]))
    return best[Baseline], best[HarmonicEvidence], same


def main() -> None:
    ap = BenchParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    add_seeds(ap, "0-1", "paper-b scenario seeds; a timing bench, nothing is tuned on them")
    ap.add_argument("--seconds", type=float, default=12.0, help="seconds of audio per seed [12]")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each implementation, the best counts [3]")
    cache.add_option(ap)
    args = ap.parse_args()
    cache.use(args.cache)
    from bench.bench_first_step import PAPER_B, paper_b  # the simulator's rooms: for a run, not for --help
    from soundservo.sim.scenario import load_scenario

    scenario = load_scenario(PAPER_B)
    a = scenario.robot.d / scenario.room.c  # s: the A the simulator's first step listens with
    audios = [paper_b(seed, args.seconds)[0] for seed in args.seeds]
    print(f"paper-b start pose, seeds {seeds_text(args.seeds)}, {args.seconds:g} s each, best of {args.repeat}\n")
    print("| way in | analyses | frames | baseline ms/call | ms/call | baseline us/frame | us/frame | speed-up "
          "| bit-identical |\n|---|---:|---:|---:|---:|---:|---:|---:|---|")  # fmt: skip
    for name, block in [("live, 256-sample blocks", LIVE_BLOCK), ("whole, one block", None)]:
        old, new, same = measure(audios, a, block, args.repeat)
        print(
            f"| {name} | {new.calls} | {new.frames} | {old.seconds / old.calls * 1e3:.3f} | "
            f"{new.seconds / new.calls * 1e3:.3f} | {old.seconds / old.frames * 1e6:.1f} | "
            f"{new.seconds / new.frames * 1e6:.1f} | {old.seconds / new.seconds:.1f}x | {'yes' if same else 'NO'} |"
        )


if __name__ == "__main__":
    main()
