"""Bench: does serving a live view delay servo? Peaks-in -> RVEL-on-the-wire latency with and without --view.

    python -m bench.bench_view [--n 1000] [--block 50] [--period 0.02]

Each window goes the way `servo` takes it (cli/runner.py and servo's hook): its input is written to the
log (passed through: the window's ten /audio messages of a live chain, then its /tdoa/peaks), the
servo stage runs, the command goes to the ARCOS emulator over TCP through the real driver, and
/track, /cmd_vel, /odom and /tf are written. Latency = the peaks entering -> the emulator having read
the RVEL packet (both `perf_counter_ns`, one process). Four conditions, each with its own log, view and
servo stage, take turns in short blocks of windows (in a rotating order) so that machine load falls on
all alike, while a view's background work (its publishing thread, its server, its client) falls only
on its own block:

- log only: a plain LogWriter (servo without --view), the baseline;
- view, no client: the ViewTee and its server, nobody connected;
- view + client: a Foxglove WebSocket client in another process subscribed to every topic, reading;
- view + stalled client: a client that subscribed to every topic and then reads nothing.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.options import BenchParser
from soundservo.log.codec import encode
from soundservo.log.records import Audio, Message, Raw, TdoaInit, TdoaPeaks
from soundservo.log.writer import LogWriter
from soundservo.robot.base import open_robot
from soundservo.robot.drive import odometry_messages, send_commands
from soundservo.robot.emulator import ArcosEmulator
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.view import LiveView, ViewAddress, ViewTee

A = 0.31 / 343
WINDOW_NS = 53_333_333
AUDIO_PER_WINDOW = 10  # 48 kHz in 256-sample messages: 187.5 per second, 10 per 53 ms window
CONDITIONS = ("log only", "view, no client", "view + client", "view + stalled client")

# A Foxglove WebSocket client (websockets, not soundservo's code): subscribe to every advertised topic,
# then read (or, stalled, read nothing) until the server goes; prints the message frames it got.
CLIENT = r"""
import json, sys, time
from websockets.sync.client import connect
url, stall = sys.argv[1], sys.argv[2] == "stall"
with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None, ping_interval=None) as ws:
    n = 0
    while True:
        frame = ws.recv()
        if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
            chans = json.loads(frame)["channels"]
            subs = [{"id": c["id"], "channelId": c["id"]} for c in chans]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            print("subscribed", flush=True)
            if stall:
                time.sleep(3600)
        elif isinstance(frame, bytes):
            n += 1
"""


def _workload(n: int) -> tuple[ServoStage, list[tuple[list[Message], Message]]]:
    """A servo stage (initialised, tau* = 0) and n windows: (the passed-through /audio, the peaks)."""
    stage = ServoStage(ServoConfig(desired=(0.0,)), init=TdoaInit(0, [3e-4], [1.0], [0.0], 40))
    rng = np.random.default_rng(0)
    windows = []
    for k in range(1, n + 1):
        t = k * WINDOW_NS
        audio = []
        for j in range(AUDIO_PER_WINDOW):
            ta = t - WINDOW_NS + j * WINDOW_NS // AUDIO_PER_WINDOW
            samples = rng.integers(-2000, 2000, size=(256, 2), dtype=np.int16)
            audio.append(Message("/audio", ta, Raw("foxglove_msgs/msg/RawAudio", encode(Audio(ta, 48000, samples)))))
        taus = [3e-4 + 1e-6 * np.sin(k / 20), *rng.uniform(-A, A, 4)]
        peaks = TdoaPeaks(t, taus, [0.9, 0.3, 0.2, 0.1, 0.05], A)
        windows.append((audio, Message("/tdoa/peaks", t, peaks)))
    return stage, windows


def _window(writer: object, window: tuple, stage: ServoStage, emu: ArcosEmulator, robot: object) -> float:
    """One window the way servo takes it; ms from its peaks entering to its RVEL read by the emulator."""
    audio, peaks = window
    for m in audio:
        writer.write(m)  # type: ignore[attr-defined]
    before = len(emu.received())
    t0 = time.perf_counter_ns()
    raw = Raw("soundservo_msgs/msg/TdoaPeaks", encode(peaks.record))  # passed through as stored
    writer.write(Message(peaks.topic, peaks.log_time, raw))  # type: ignore[attr-defined]
    sent = send_commands(stage.process(peaks), robot)  # type: ignore[arg-type]
    emu.wait_for(lambda r, b=before: len(r) >= b + 2 and r[-1].name == "RVEL", timeout=1.0)
    latency = (emu.received()[-1].t_ns - t0) / 1e6
    for m in [*sent, *odometry_messages(robot.odometry(), peaks.log_time)]:  # type: ignore[attr-defined]
        writer.write(m)  # type: ignore[attr-defined]
    return latency


def _client(url: str, stall: bool) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", CLIENT, url, "stall" if stall else "read"],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "subscribed"
    return proc


def _writer(name: str, folder: Path) -> tuple[object, subprocess.Popen | None]:
    """The log writer of one condition (a ViewTee with a view), and its client process if any."""
    writer = LogWriter(folder / f"{name.replace(' ', '_')}.mcap", overwrite=True)
    if name == "log only":
        return writer, None
    topics = ("/audio", "/tdoa/peaks", "/track", "/cmd_vel", "/odom", "/tf")
    view = LiveView(ViewAddress("127.0.0.1", 0), name="bench", topics=topics)
    client = None if name == "view, no client" else _client(view.url, stall="stalled" in name)
    return ViewTee(writer, view), client


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def ratio_interval(a: list[float], base: list[float], block: int, draws: int = 2000) -> tuple[float, float]:
    """95 % interval of p99(a) / p99(base), resampling whole blocks (windows within a block are correlated)."""
    rng = np.random.default_rng(0)
    blocks_a = [a[i : i + block] for i in range(0, len(a), block)]
    blocks_b = [base[i : i + block] for i in range(0, len(base), block)]
    ratios = []
    for _ in range(draws):
        ra = [v for j in rng.integers(0, len(blocks_a), len(blocks_a)) for v in blocks_a[j]]
        rb = [v for j in rng.integers(0, len(blocks_b), len(blocks_b)) for v in blocks_b[j]]
        ratios.append(p99(ra) / p99(rb))
    lo, hi = np.percentile(ratios, [2.5, 97.5])
    return float(lo), float(hi)


def main() -> None:
    parser = BenchParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="windows per condition")
    parser.add_argument("--period", type=float, default=0.02, help="s between two windows")
    parser.add_argument("--block", type=int, default=50, help="windows in a row under one condition")
    args = parser.parse_args()
    lat: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    with tempfile.TemporaryDirectory() as tmp, ArcosEmulator(transport="tcp") as emu:
        setups = {c: _writer(c, Path(tmp)) for c in CONDITIONS}
        work = {c: _workload(args.n) for c in CONDITIONS}  # each condition its own servo stage, same windows
        try:
            with open_robot(emu.url, sync_timeout=0.5) as robot:
                for b, start in enumerate(range(0, args.n, args.block)):  # blocks of windows, rotating order
                    for c in CONDITIONS[b % 4 :] + CONDITIONS[: b % 4]:
                        stage, windows = work[c]
                        for k in range(start, min(start + args.block, args.n)):
                            value = _window(setups[c][0], windows[k], stage, emu, robot)
                            if k - start >= 2:  # the block's first windows: the robot's watchdog pause, caches
                                lat[c].append(value)
                            time.sleep(args.period)
        finally:
            dropped = {c: getattr(getattr(w, "view", None), "dropped", 0) for c, (w, _) in setups.items()}
            for writer, client in setups.values():
                writer.close()  # type: ignore[attr-defined]
                if client is not None:
                    client.kill()
                    client.wait()
    base = p99(lat["log only"])
    n = len(lat["log only"])
    print(f"\n{n} windows per condition, in blocks of {args.block} taking turns, {args.period * 1e3:.0f} ms apart,")
    print(f"{AUDIO_PER_WINDOW} /audio + 1 /tdoa/peaks passed through per window")
    print(
        "\n| servo: peaks in -> RVEL on the wire (tcp) | median ms | p99 ms | max ms | p99 vs log only (95 % CI) "
        "| view dropped |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for c in CONDITIONS:
        v = lat[c]
        lo, hi = ratio_interval(v, lat["log only"], args.block - 2)
        ratio = f"{p99(v) / base:.2f} ({lo:.2f}-{hi:.2f})"
        print(f"| {c} | {statistics.median(v):.3f} | {p99(v):.3f} | {max(v):.3f} | {ratio} | {dropped[c]} |")


if __name__ == "__main__":
    main()
