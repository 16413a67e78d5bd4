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
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "robot"))

from emulator import ArcosEmulator

from soundservo.robot.base import open_robot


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
        print(f"{transport:<10} {statistics.median(lat):>10.3f} {p99(lat):>8.3f} {max(lat):>8.3f} "
              f"{p99(calls):>9.3f} {sent:>9.0f} {got:>9.0f} {bad:>4}")


if __name__ == "__main__":
    main()
