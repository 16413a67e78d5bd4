"""Fit the window confidence and the presence (soundservo/stages/confidence.py) on the tune rooms,
report both on the report rooms.

Run:  python -m bench.fit_confidence [--cache DIR] [--presence-only]   # weights and Markdown tables

The rooms are bench_perception.py's (speech and white noise bursts; their responses cached as it caches
them): the model is fitted by maximum likelihood on every window of the TUNE rooms (seeds 0-39, silent
windows included: a gate must reject them too), label = best peak within one sample of the true TDOA.
The gate threshold is chosen on the tune speech rooms (the highest precision that keeps at least 65 %
of their active windows: 5 points of margin over the 60 % asked of the gate), then both are reported
on the REPORT rooms (1000-1099), which the fit never saw, by running the stage itself with
`gate_confidence`.

The presence (P a source is heard; features: dB over the floor and the spectro-temporal modulation) is
fitted on the same tune rooms' active windows (label 1) against noise-only windows (label 0), the two
classes weighted equally:
- sensor noise alone: independent white noise on the two channels (seeds as the rooms);
- generated rooms with no source, only the robot's fan and a ventilation noise, with their
  reverberation and sensor noise (bench/rooms.py `still(seed)` without its speech and bursts; tune
  seeds 0-19, report 1000-1039): steady noises, which count as no source;
- measured: the silent stretches before and after the loudspeaker of every Multi_SSL recording in
  SOUNDSERVO_MULTI_SSL (default /work/shared/data/multi_ssl; 6 pairs each; tune: the first recording of
  each folder, report: the second), the windows before the first one 3 dB over the recording's quiet
  level and those 0.3 s after the last one.
The threshold is the lowest (on a 0.01 grid) that keeps 95 % of every kind of tune noise window below
it; reported: the share of each kind's windows below it and of the active windows whose best peak is
right above it, tune and report.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy.optimize import minimize

from bench import bench_perception as bp
from bench import cache, rooms
from bench.options import BenchParser
from soundservo.stages.confidence import (
    CONFIDENCE_WEIGHTS,
    PRESENCE_THRESHOLD,
    PRESENCE_WEIGHTS,
    confidence_features,
    presence_features,
)
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal, window_modulation_db, window_snr_db

THRESHOLDS = np.round(np.arange(0.30, 0.505, 0.02), 2)
MULTI_SSL = Path(os.environ.get("SOUNDSERVO_MULTI_SSL", "/work/shared/data/multi_ssl"))
AMBIENT_SEEDS = {"tune": range(0, 20), "report": range(1000, 1040)}
PAIRS = [(1, 0), (2, 3), (1, 2), (0, 3), (2, 0), (3, 1)]


def signal_features(x: np.ndarray, d: float, cfg: TdoaConfig, presence: bool = False) -> tuple[list, np.ndarray]:
    """The ungated peaks of a signal (16 kHz, (n, 2)) and their features: the confidence's (W, 4) or,
    with `presence`, the presence's (W, 3)."""
    c = dataclasses.replace(cfg, d=d, gate_dbfs=None)
    peaks = tdoa_of_signal(x, bp.FS, c)
    snr = window_snr_db(np.array([p.energy for p in peaks]), c)
    if presence:
        return peaks, presence_features(snr, window_modulation_db(x, c)[: len(peaks)])
    score = np.full((len(peaks), c.peaks), np.nan)
    for i, p in enumerate(peaks):
        score[i, : p.score.size] = p.score
    return peaks, confidence_features(score, snr)


def windows(cases: list[dict], cfg: TdoaConfig) -> tuple[np.ndarray, np.ndarray]:  # the confidence's
    """Features (W, 4) and labels (W,) of every window of the cases, ungated."""
    return source_windows(cases, cfg)[:2]


def source_windows(cases: list[dict], cfg: TdoaConfig, presence: bool = False) -> tuple[np.ndarray, ...]:
    """Features (the confidence's or the presence's), best peak right (W,), source active (W,) and index
    in its case (W,) of every window of the cases."""
    feats, labels, active, index = [], [], [], []
    window = cfg.plan().window
    for case in cases:
        peaks, f = signal_features(case["x"], case["d"], cfg, presence)
        feats.append(f)
        labels.append([bool(p.tdoa.size and abs(p.tdoa[0] - case["tau"]) <= bp.ONE_SAMPLE) for p in peaks])
        ends = np.array([round(p.stamp * bp.FS / 1e9) for p in peaks])
        cum = np.r_[0.0, np.cumsum(case["direct"])]
        e = cum[np.minimum(ends, len(cum) - 1)] - cum[np.maximum(ends - window, 0)]
        active.append(e > 1e-3 * e.max())  # as bench_perception.evaluate: within 30 dB of the loudest
        index.append(np.arange(len(peaks)))
    return (np.concatenate(feats), np.concatenate(labels).astype(np.float64), np.concatenate(active),
            np.concatenate(index))  # fmt: skip


def noise_windows(split: str, cfg: TdoaConfig, presence: bool = True) -> dict[str, np.ndarray]:
    """Features (the presence's or the confidence's) of the noise-only windows of each kind (see the
    module docstring)."""
    white = []
    for seed in bp.SPLITS[split]:
        rng = np.random.default_rng([seed, 17])
        x = 0.01 * rng.standard_normal((int(bp.SECONDS * bp.FS), 2))
        white.append(signal_features(x, bp.D, cfg, presence)[1])
    ambient = []
    for seed in AMBIENT_SEEDS[split]:
        room = dataclasses.replace(rooms.still(seed), speaks=False, bursts_xy=None, bursts_db=None)
        ambient.append(signal_features(rooms.render(room).astype(np.float64), rooms.D, cfg, presence)[1])
    return {
        "sensor noise": np.concatenate(white),
        "fan and ventilation": np.concatenate(ambient),
        "Multi_SSL silences": np.concatenate(multi_ssl_silences(split, cfg, presence)),
    }


def multi_ssl_silences(split: str, cfg: TdoaConfig, presence: bool = True) -> list[np.ndarray]:
    """Features of the windows before and after the loudspeaker in the Multi_SSL recordings of a split."""
    out = []
    for folder in sorted({f.parent for f in MULTI_SSL.glob("*/*/*.wav")}):
        files = sorted(folder.glob("*.wav"))
        for path in files[:1] if split == "tune" else files[1:]:
            x, rate = sf.read(path)
            assert rate == bp.FS, path
            for left, right in PAIRS:
                d = float(np.linalg.norm(bp.MICS[left] - bp.MICS[right]))
                peaks, f = signal_features(x[:, [left, right]], d, cfg, presence)
                level = 10 * np.log10(np.array([p.energy for p in peaks]))
                quiet = np.median(np.r_[level[:5], level[-10:]])
                loud = np.flatnonzero(level > quiet + 3.0)
                i = np.arange(len(peaks))
                out.append(f[(i < loud[0] - 1) | (i > loud[-1] + 6)])
    return out


def fit_presence(active: np.ndarray, noise: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """Presence weights (active windows against noise windows, equal class weights) and the threshold:
    the lowest on a 0.01 grid that keeps 95 % of every kind of noise window below it."""
    xn = np.concatenate(list(noise.values()))
    x = np.r_[active, xn]
    y = np.r_[np.ones(len(active)), np.zeros(len(xn))]
    w = fit(x, y, np.r_[np.full(len(active), len(xn) / len(active)), np.ones(len(xn))])
    worst = max(float(np.quantile(_p(f, w), 0.95)) for f in noise.values())
    return w, float(np.ceil(worst * 100.0) / 100.0)


def presence_table(sets: dict, cfg: TdoaConfig, weights: tuple, threshold: float) -> None:
    """Shares of the noise windows below the threshold and of the active, right windows at or above it
    (speech also from the 1st and 2nd second on: a room's talker speaks from its first sample, so
    before then the running floor is the speech itself; the modulation needs no floor)."""
    heads = "active, best peak right: speech | from 1 s | from 2 s | bursts"
    print(f"\n| split | model, threshold | {' | '.join(KINDS)} | {heads} |")
    print("|---|---|" + "---:|" * (len(KINDS) + 4))
    for split in ("tune", "report"):
        for name, w, t in (("presence", weights, threshold), ("confidence", CONFIDENCE_WEIGHTS, 0.44)):
            presence = name == "presence"  # the two models read different features
            noise = noise_windows(split, cfg, presence)
            below = [float(np.mean(_p(noise[k], w) < t)) for k in KINDS]
            above = []
            for kind in ("speech", "burst"):
                f, right, active, index = source_windows(sets[split, kind], cfg, presence)
                for first in (0, WINDOWS_1S, 2 * WINDOWS_1S) if kind == "speech" else (0,):
                    sel = active & (right > 0) & (index >= first)
                    above.append(float(np.mean(_p(f[sel], w) >= t)))
            cells = " | ".join(f"{v:.3f}" for v in [*below, *above])
            print(f"| {split} | {name}, {t:g} | {cells} |", flush=True)


KINDS = ("sensor noise", "fan and ventilation", "Multi_SSL silences")
WINDOWS_1S = 19  # windows of 53 ms in the first second


def _p(features: np.ndarray, weights: tuple | np.ndarray) -> np.ndarray:
    """The logistic model of features (W, k) (every window has peaks: ungated)."""
    z = features @ np.asarray(weights, dtype=np.float64)
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def fit(x: np.ndarray, y: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """Logistic regression weights by maximum likelihood (a tiny ridge keeps it finite); `weight` per sample."""
    wt = np.ones(len(y)) if weight is None else weight

    def nll(w: np.ndarray) -> float:
        z = x @ w
        return float(np.sum(wt * (np.logaddexp(0.0, z) - y * z)) + 1e-3 * w @ w)

    return minimize(nll, np.zeros(x.shape[1]), method="BFGS").x


def gate(cases: list[dict], cfg: TdoaConfig, threshold: float | None) -> tuple[float, float]:
    """(share of the active windows kept, precision of all kept windows) with the stage's own gates."""
    t = bp.evaluate(cases, dataclasses.replace(cfg, gate_confidence=threshold))
    return t.kept / max(t.active, 1), t.kept_all_best / max(t.kept_all, 1)


def main() -> None:
    ap = BenchParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presence-only", action="store_true", help="skip the confidence's fit and gate table")
    cache.add_option(ap)
    args = ap.parse_args()
    cache.use(args.cache)
    speech = bp._speech_sources()
    cfg = TdoaConfig()
    sets = {
        (split, kind): [bp.room_case(s, kind, speech) for s in bp.SPLITS[split]]
        for split in ("tune", "report")
        for kind in ("speech", "burst")
    }
    tune = [source_windows(sets["tune", k], cfg, presence=True) for k in ("speech", "burst")]
    active = np.concatenate([f[a] for f, _, a, _ in tune])
    w, threshold = fit_presence(active, noise_windows("tune", cfg))
    print(f"presence fitted on {len(active)} active tune windows: weights {tuple(np.round(w, 3).tolist())}, "
          f"threshold {threshold}")  # fmt: skip
    print(f"in the code: {PRESENCE_WEIGHTS}, threshold {PRESENCE_THRESHOLD}")
    presence_table(sets, cfg, PRESENCE_WEIGHTS, PRESENCE_THRESHOLD)
    if args.presence_only:
        return
    x, y = map(np.concatenate, zip(*(windows(sets["tune", k], cfg) for k in ("speech", "burst")), strict=True))
    w = fit(x, y)
    print(f"fitted on {len(y)} tune windows: weights (bias, s1, s1 - s2, snr/10) = {tuple(np.round(w, 3).tolist())}")
    print(f"in the code (stages/confidence.py): {CONFIDENCE_WEIGHTS}\n")
    print("| threshold | " + " | ".join(f"{k}, {s} rooms" for s, k in sets) + " |")
    print("|---:|" + "---:|" * len(sets))
    best = None
    for t in [None, *THRESHOLDS.tolist()]:
        cells = {key: gate(cases, cfg, t) for key, cases in sets.items()}
        print(
            f"| {t if t is not None else 'off'} | " + " | ".join(f"{k:.2f} / {p:.3f}" for k, p in cells.values()) + " |"
        )
        kept, precision = cells["tune", "speech"]
        if t is not None and kept >= 0.65 and (best is None or precision > best[1]):
            best = (t, precision)
    print(f"\nchosen on the tune speech rooms (highest precision keeping >= 65 %): {best}")


if __name__ == "__main__":
    main()
