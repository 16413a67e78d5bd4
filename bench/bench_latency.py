"""Bench: the live delay from a window's last sample to its command on the wire.

    python -m bench.bench_latency [--seconds 20]

The live chain in one process, without the pipes between `capture | tdoa | servo`: 256-sample
`/audio` frames of a two-microphone signal (noise with a 10-sample delay between the channels, so
the law turns), the TDOA stage as live (no batching), the servo stage (robust tracker, the default
law) and the ARCOS driver over TCP to the emulator. Per window it measures

    wait:    sample clock, the window's last sample -> the end of the frame that completes it
             (the resampler's look-ahead and the frame's remainder; the sound card cannot deliver sooner),
    compute: wall clock, that frame handed to the TDOA stage -> the RVEL packet read by the emulator
             (resampling, GCC-PHAT, tracker, law, ARCOS encoding, TCP, emulator wake-up).

Their sum is the delay this software adds; the README budgets it with the pipes (bench_log), the
serial line and the robot's own latency, which this bench cannot see.
"""

from __future__ import annotations

import time

import numpy as np

from bench.options import BenchParser
from soundservo.log.records import TdoaInit
from soundservo.robot.base import open_robot
from soundservo.robot.drive import send_commands
from soundservo.robot.emulator import ArcosEmulator
from soundservo.stages.capture import CaptureConfig, CaptureStage
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.stages.tdoa import TdoaConfig, TdoaStage
from soundservo.stages.track import TrackerConfig
from soundservo.stages.trackers import NearestConfig

RATE, DELAY = 48000, 10  # Hz; samples of right-channel delay: the source on the left


def signal(seconds: float, seed: int = 0) -> np.ndarray:
    """(n, 2) float noise, the right channel DELAY samples late, at -20 dBFS."""
    x = np.random.default_rng(seed).normal(0.0, 0.1, round(seconds * RATE) + DELAY)
    return np.stack([x[DELAY:], x[:-DELAY]], axis=1)


def measure(seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Per window: (wait ms on the sample clock, compute ms on the wall clock)."""
    frames = CaptureStage(RATE, 2, CaptureConfig()).push(signal(seconds))
    first = TdoaStage(TdoaConfig(pooling="sum"))
    tau0 = float(np.median([p.record.tdoa[0] for f in frames[:200] for p in first.process(f)]))  # the init
    tdoa = TdoaStage(TdoaConfig(pooling="sum"))
    test = NearestConfig(reacquire_windows=10, reacquire_count=4, reacquire_score=0.35)  # motion-consistency
    tracker = TrackerConfig(filter="kalman", gate=2.5, min_score=0.35, nearest=test)
    servo = ServoStage(ServoConfig(desired=(0.0,)), tracker, init=TdoaInit(0, [tau0], [1.0], [0.0], 40))
    waits, computes = [], []
    with ArcosEmulator(transport="tcp") as emu, open_robot(emu.url, sync_timeout=0.5) as robot:
        for frame in frames:
            before = len(emu.received())
            t0 = time.perf_counter_ns()
            for peaks in tdoa.process(frame):
                send_commands(servo.process(peaks), robot)
                emu.wait_for(lambda r, b=before: len(r) >= b + 2 and r[-1].name == "RVEL", timeout=1.0)
                computes.append((emu.received()[-1].t_ns - t0) / 1e6)
                waits.append((frame.record.end - peaks.record.stamp) / 1e6)
            time.sleep(0.001)  # let the emulator's thread idle, as between live frames
    return np.array(waits), np.array(computes)


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    wait, compute = measure(args.seconds)
    total = wait + compute
    print(f"{wait.size} windows of {args.seconds:.0f} s of 48 kHz audio\n")
    print("| window's last sample -> RVEL on the wire | median ms | p99 ms | max ms |")
    print("|---|---:|---:|---:|")
    for name, v in (("wait for the completing frame (sample clock)", wait), ("compute + driver + TCP (wall)", compute),
                    ("total", total)):  # fmt: skip
        print(f"| {name} | {np.median(v):.2f} | {np.percentile(v, 99):.2f} | {np.max(v):.2f} |")


if __name__ == "__main__":
    main()
