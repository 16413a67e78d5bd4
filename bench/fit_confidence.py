"""Fit the window confidence (soundservo/stages/confidence.py) on the tune rooms, report the gate on the
report rooms.

Run:  python -m bench.fit_confidence [--cache DIR]    # prints the weights and Markdown tables

The rooms are bench_perception.py's (speech and white noise bursts; their responses cached as it caches
them): the model is fitted by maximum likelihood on every window of the TUNE rooms (seeds 0-39, silent
windows included: a gate must reject them too), label = best peak within one sample of the true TDOA.
The gate threshold is chosen on the tune speech rooms (the highest precision that keeps at least 65 %
of their active windows: 5 points of margin over the 60 % asked of the gate), then both are reported
on the REPORT rooms (1000-1099), which the fit never saw, by running the stage itself with
`gate_confidence`.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from scipy.optimize import minimize

from bench import bench_perception as bp
from bench import cache
from bench.options import BenchParser
from soundservo.stages.confidence import CONFIDENCE_WEIGHTS, confidence_features
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal, window_snr_db

THRESHOLDS = np.round(np.arange(0.30, 0.505, 0.02), 2)


def windows(cases: list[dict], cfg: TdoaConfig) -> tuple[np.ndarray, np.ndarray]:
    """Features (W, 4) and labels (W,) of every window of the cases, ungated."""
    feats, labels = [], []
    for case in cases:
        c = dataclasses.replace(cfg, d=case["d"], gate_dbfs=None)
        peaks = tdoa_of_signal(case["x"], bp.FS, c)
        score = np.full((len(peaks), c.peaks), np.nan)
        for i, p in enumerate(peaks):
            score[i, : p.score.size] = p.score
        feats.append(confidence_features(score, window_snr_db(np.array([p.energy for p in peaks]), c)))
        labels.append([bool(p.tdoa.size and abs(p.tdoa[0] - case["tau"]) <= bp.ONE_SAMPLE) for p in peaks])
    return np.concatenate(feats), np.concatenate(labels).astype(np.float64)


def fit(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Logistic regression weights by maximum likelihood (a tiny ridge keeps it finite)."""

    def nll(w: np.ndarray) -> float:
        z = x @ w
        return float(np.sum(np.logaddexp(0.0, z) - y * z) + 1e-3 * w @ w)

    return minimize(nll, np.zeros(x.shape[1]), method="BFGS").x


def gate(cases: list[dict], cfg: TdoaConfig, threshold: float | None) -> tuple[float, float]:
    """(share of the active windows kept, precision of all kept windows) with the stage's own gates."""
    t = bp.evaluate(cases, dataclasses.replace(cfg, gate_confidence=threshold))
    return t.kept / max(t.active, 1), t.kept_all_best / max(t.kept_all, 1)


def main() -> None:
    ap = BenchParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cache.add_option(ap)
    cache.use(ap.parse_args().cache)
    speech = bp._speech_sources()
    cfg = TdoaConfig()
    sets = {
        (split, kind): [bp.room_case(s, kind, speech) for s in bp.SPLITS[split]]
        for split in ("tune", "report")
        for kind in ("speech", "burst")
    }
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
