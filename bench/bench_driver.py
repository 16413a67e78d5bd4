"""Bench: the ARCOS driver's pacing against the emulator (TCP and pty): rate on the wire, latency.

    python -m bench.bench_driver [--seconds 2] [--n 60]

The driver coalesces commands to the robot's cycle (at most one VEL/RVEL pair per `command_cycle`,
the latest command wins; stops are never held back). For each transport and cycle this prints:

- pairs/s: motion pairs that reached the emulator per second while the caller commands as fast as it
  can (`--seconds`), against the configured rate (1 / cycle, or the SIPs/s for "sip");
- latency: from a `command()` call to its RVEL bytes read by the emulator, for n commands issued at
  random moments (uniform over 0 to 1.5 cycles apart) with distinct values; a command replaced by a
  newer one before its cycle never goes out (counted as replaced). It must stay under the cycle;
- stop: from a `command(0, 0)` after motion to its RVEL on the wire (never held back).

Both clocks are `time.perf_counter_ns` in one process, so latency includes the emulator thread's
wake-up. A pty has no baud-rate pacing: a real 9600-baud line carries 18 bytes per pair in ~19 ms.
"""

from __future__ import annotations

import random
import statistics
import time
from typing import Literal

import numpy as np

from bench.options import BenchParser
from soundservo.log.records import Message, TdoaInit, TdoaPeaks
from soundservo.robot.base import open_robot
from soundservo.robot.drive import send_commands
from soundservo.robot.emulator import ArcosEmulator, Received
from soundservo.stages.servo import ServoConfig, ServoStage

A = 0.31 / 343
Cycle = float | Literal["sip"]


def _pairs(emu: ArcosEmulator) -> list[Received]:
    """Motion VEL packets on the wire (VEL is command 11), in arrival order."""
    return [r for r in emu.wire() if r.cmd == 11 and r.arg != 0]


def rate(transport: str, cycle: Cycle, seconds: float) -> tuple[float, float]:
    """(motion pairs/s on the wire under a flood of commands, the configured rate in pairs/s)."""
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url, command_cycle=cycle) as robot:
        before, sips0 = len(_pairs(emu)), emu.sips_sent
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < seconds:
            robot.command(0.1 + 0.001 * (k % 100), 0.1, k)
            k += 1
        elapsed = time.perf_counter() - t0
        got = len(_pairs(emu)) - before
        target = (emu.sips_sent - sips0) / elapsed if cycle == "sip" else 1.0 / cycle
        return got / elapsed, target


def latency(transport: str, cycle: Cycle, n: int) -> tuple[list[float], int, list[float]]:
    """(ms from command() to its VEL on the wire for those sent, how many were replaced, stop ms)."""
    period = 0.1 if cycle == "sip" else cycle
    rng = random.Random(1)
    out, stops, replaced = [], [], 0
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url, command_cycle=cycle) as robot:
        calls: dict[int, int] = {}
        for k in range(n):
            vel = 100 + k  # distinct, so each packet on the wire names its command
            calls[vel] = time.perf_counter_ns()
            robot.command(vel / 1000.0, 0.1, k)
            time.sleep(rng.uniform(0.0, 1.5 * period))
        time.sleep(2 * period)
        arrived = {r.arg: r.t_ns for r in emu.wire() if r.cmd == 11}
        for vel, t_call in calls.items():
            if vel in arrived:
                out.append((arrived[vel] - t_call) / 1e6)
            else:
                replaced += 1
        for _ in range(10):  # stops, each after motion
            robot.command(0.2, 0.0, 0)
            time.sleep(period)
            since = len(emu.wire())
            t0 = time.perf_counter_ns()
            robot.command(0.0, 0.0, 0)
            emu_wait = time.monotonic() + 1.0
            while time.monotonic() < emu_wait:
                zero = [r for r in emu.wire()[since:] if r.cmd == 11 and r.arg == 0]
                if zero:
                    stops.append((zero[0].t_ns - t0) / 1e6)
                    break
                time.sleep(0.0005)
    return out, replaced, stops


def _servo_and_peaks(n: int) -> tuple[ServoStage, list[Message]]:
    """A servo stage (initialised, tau* = 0) and n windows of peaks of a source drifting on the left."""
    stage = ServoStage(ServoConfig(desired=(0.0,)), init=TdoaInit(0, [3e-4], [1.0], [0.0], 40))
    rng = np.random.default_rng(0)
    msgs = []
    for k in range(1, n + 1):
        t = k * 53_333_333
        taus = [3e-4 + 1e-6 * np.sin(k / 20), *rng.uniform(-A, A, 4)]
        msgs.append(Message("/tdoa/peaks", t, TdoaPeaks(t, taus, [0.9, 0.3, 0.2, 0.1, 0.05], A)))
    return stage, msgs


def servo_rate(transport: str, seconds: float) -> float:
    """Windows per second the servo stage plus the driver sustain, back to back."""
    stage, msgs = _servo_and_peaks(20000)
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url) as robot:
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < seconds and k < len(msgs):
            send_commands(stage.process(msgs[k]), robot)
            k += 1
        return k / (time.perf_counter() - t0)


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def main() -> None:
    parser = BenchParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--n", type=int, default=60)
    args = parser.parse_args()
    print("| transport | cycle | pairs/s on the wire | configured | ratio | latency median ms | p99 ms | max ms "
          "| max / cycle | replaced | stop median ms | stop max ms |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for transport in ("tcp", "pty"):
        for cycle in (0.1, 0.05, "sip"):
            got, target = rate(transport, cycle, args.seconds)
            lat, replaced, stops = latency(transport, cycle, args.n)
            period_ms = 100.0 if cycle == "sip" else cycle * 1000
            label = "sip" if cycle == "sip" else f"{cycle * 1000:g} ms"
            print(
                f"| {transport} | {label} | {got:.2f} | {target:.2f} | {got / target:.3f} | "
                f"{statistics.median(lat):.1f} | {p99(lat):.1f} | {max(lat):.1f} | {max(lat) / period_ms:.2f} | "
                f"{replaced}/{args.n} | {statistics.median(stops):.3f} | {max(stops):.3f} |"
            )
    print("\n| servo + driver, back to back | sustained control rate | x paper's 12 Hz |")
    print("|---|---:|---:|")
    for transport in ("tcp", "pty"):
        hz = servo_rate(transport, args.seconds)
        print(f"| {transport} | {hz:,.0f} Hz | {hz / 12:,.0f} |")


if __name__ == "__main__":
    main()
