"""Speed of the simulator's acoustics: wall time per simulated second, for each shipped scenario.

The robot is driven open loop (turning at 20 deg/s, 0.1 m/s forward, bouncing off a circle around its
start) so that the geometry changes every block, as in a closed-loop run; the sources follow their
scenario motion. Blocks of 2560 samples (10 frames of 256 at 48 kHz, one control step of 53 ms).

    python -m bench.sim_acoustics_speed [--seconds 20] [--rate 48000]
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from bench.options import BenchParser
from soundservo.sim.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "data" / "scenarios"


def run(path: Path, seconds: float, rate: int, block: int) -> tuple[float, float, float]:
    """(setup s, wall s per simulated s, RMS of the output) for one scenario."""
    s = load_scenario(path)
    t0 = time.perf_counter()
    r = s.renderer(rate=rate)
    setup = time.perf_counter() - t0
    x, y, th = s.start_pose()
    n_blocks = int(seconds * rate / block)
    dt = block / rate
    out = np.empty((n_blocks * block, 2))
    t0 = time.perf_counter()
    for k in range(n_blocks):
        t = k * dt
        pose = (x + 0.3 * math.sin(0.3 * t), y + 0.3 * math.sin(0.2 * t), th + math.radians(20.0) * t)
        out[k * block : (k + 1) * block] = r.render(k * block, block, pose, s.source_positions(t))
    wall = time.perf_counter() - t0
    return setup, wall / (n_blocks * dt), float(np.sqrt(np.mean(out**2)))


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=int, default=48000)
    ap.add_argument("--block", type=int, default=2560)
    args = ap.parse_args()
    print(f"rate {args.rate} Hz, blocks of {args.block} samples, {args.seconds:.0f} s simulated")
    head = ("scenario", "emitters", "setup s", "wall/sim s", "x real time", "RMS dBFS")
    print(f"{head[0]:<14} {head[1]:>8} {head[2]:>8} {head[3]:>11} {head[4]:>12} {head[5]:>9}")
    for path in sorted(SCENARIOS.glob("*.toml")):
        s = load_scenario(path)
        setup, per_s, rms = run(path, args.seconds, args.rate, args.block)
        n = len(s.sources) + len(s.noises)
        db = 20 * math.log10(rms)
        print(f"{path.stem:<14} {n:>8} {setup:>8.2f} {per_s:>11.3f} {1 / per_s:>12.1f} {db:>9.1f}")


if __name__ == "__main__":
    main()
