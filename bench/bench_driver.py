"""Bench: ARCOS driver latency and command rate against the emulator (TCP and pty).

    python bench/bench_driver.py [--seconds 2]

Latency = time from calling `command()` to the emulator having read the whole RVEL packet (the
second of the pair), both clocks `time.perf_counter_ns` in one process, so it includes the emulator
thread's wake-up. The sustained rate is how many command() calls per second complete, with every
pair arriving whole at the emulator. A pty has no baud-rate pacing: a real 9600-baud line carries
18 bytes per command in about 19 ms, i.e. at most ~53 commands/s (~213/s at 38400).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from soundservo.log.records import Message, TdoaInit, TdoaPeaks
from soundservo.robot.base import open_robot
from soundservo.robot.drive import send_commands
from soundservo.robot.emulator import ArcosEmulator
from soundservo.stages.servo import ServoConfig, ServoStage

A = 0.31 / 343


def latency(transport: str, n: int = 300, period: float = 0.02) -> tuple[list[float], list[float]]:
    """Latencies (ms) on the wire and durations (ms) of the command() call, n commands at `period` s."""
    out, calls = [], []
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url, sync_timeout=0.5) as robot:
        for k in range(n):
            before = len(emu.received())
            t0 = time.perf_counter_ns()
            robot.command(0.1 + 0.001 * (k % 50), 0.1, k)
            calls.append((time.perf_counter_ns() - t0) / 1e6)
            emu.wait_for(lambda r, b=before: len(r) >= b + 2 and r[-1].name == "RVEL", timeout=1.0)
            out.append((emu.received()[-1].t_ns - t0) / 1e6)
            time.sleep(period)
    return out, calls


def rate(transport: str, seconds: float) -> tuple[float, float, int]:
    """(commands/s sent, commands/s received whole, bad checksums at the emulator)."""
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url, sync_timeout=0.5) as robot:
        before = sum(1 for r in emu.received() if r.name == "RVEL")
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < seconds:
            robot.command(0.2, 0.1 * (k % 3), k)
            k += 1
        elapsed = time.perf_counter() - t0
        time.sleep(0.2)
        got = sum(1 for r in emu.received() if r.name == "RVEL") - before
        return k / elapsed, got / elapsed, emu.rx.bad_checksums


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


def servo_latency(transport: str, n: int = 300, period: float = 0.02) -> list[float]:
    """ms from a window's peaks entering the servo stage to its RVEL read by the emulator."""
    stage, msgs = _servo_and_peaks(n)
    out = []
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url, sync_timeout=0.5) as robot:
        for msg in msgs:
            before = len(emu.received())
            t0 = time.perf_counter_ns()
            send_commands(stage.process(msg), robot)
            emu.wait_for(lambda r, b=before: len(r) >= b + 2 and r[-1].name == "RVEL", timeout=1.0)
            out.append((emu.received()[-1].t_ns - t0) / 1e6)
            time.sleep(period)
    return out


def servo_rate(transport: str, seconds: float) -> float:
    """Windows per second the servo stage plus the driver sustain, back to back."""
    stage, msgs = _servo_and_peaks(20000)
    with ArcosEmulator(transport=transport) as emu, open_robot(emu.url, sync_timeout=0.5) as robot:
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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--n", type=int, default=300)
    args = parser.parse_args()
    header = ("transport", "median ms", "p99 ms", "max ms", "call p99", "sent/s", "recv/s", "bad")
    print("{:<10} {:>10} {:>8} {:>8} {:>9} {:>9} {:>9} {:>4}".format(*header))
    for transport in ("tcp", "pty"):
        lat, calls = latency(transport, args.n)
        sent, got, bad = rate(transport, args.seconds)
        print(
            f"{transport:<10} {statistics.median(lat):>10.3f} {p99(lat):>8.3f} {max(lat):>8.3f} "
            f"{p99(calls):>9.3f} {sent:>9.0f} {got:>9.0f} {bad:>4}"
        )
    print("\n| servo: peaks in -> RVEL on the wire | median ms | p99 ms | sustained control rate | x paper's 12 Hz |")
    print("|---|---:|---:|---:|---:|")
    for transport in ("tcp", "pty"):
        lat = servo_latency(transport, args.n)
        hz = servo_rate(transport, args.seconds)
        print(f"| {transport} | {statistics.median(lat):.3f} | {p99(lat):.3f} | {hz:,.0f} Hz | {hz / 12:,.0f} |")


if __name__ == "__main__":
    main()
