"""Bench: commands per second and window-to-command latency, ROS 2 over DDS against ARCOS over TCP.

    python -m bench.bench_ros2 [--seconds 20] [--commands 1000]

Runs itself inside a private network namespace (`unshare -n`, loopback only) with Cyclone bound to
loopback (tests/robot/cyclonedds-loopback.xml), so no DDS packet leaves the machine. In one run:

- latency: 256-sample `/audio` frames of a two-microphone signal (noise, the right channel 10 samples
  late: the law turns), handed to the TDOA stage at a sound card's pace, the servo stage, then the
  robot: per window, wall time from the frame that completes it being handed over to the next
  command arriving at the robot's side. ARCOS: the VEL/RVEL pair reaching the emulator over TCP
  (robot cycle 100 ms: a window's command may wait for its cycle); ROS 2: the Twist reaching a DDS
  subscriber in another process that plays the robot (rate 20 Hz, a window every 53 ms: none
  waits). The same frames, tracker and law on both paths.
- commands per second: `command()` calls as fast as they go, with the cycle taken off (ARCOS
  command_cycle 1 us, ROS 2 rate 1 MHz), each one a new value, until the robot's side has received
  the last; ROS 2 with its default QoS (reliable, keep last 10).

The DDS peer is another process (`--peer`), so the samples go through loopback UDP as between two
machines' nodes, less the wire (Cyclone delivers within one process without the network); the ARCOS
emulator is a thread of this process behind a real TCP socket.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.options import BenchParser
from soundservo.log.records import TdoaInit
from soundservo.robot.arcos import Command
from soundservo.robot.base import open_robot
from soundservo.robot.drive import send_commands
from soundservo.robot.emulator import ArcosEmulator
from soundservo.stages.capture import CaptureConfig, CaptureStage
from soundservo.stages.servo import ServoConfig, ServoStage
from soundservo.stages.tdoa import TdoaConfig, TdoaStage
from soundservo.stages.track import TrackerConfig

RATE, DELAY, FRAME = 48000, 10, 256  # Hz; samples of right-channel delay (source on the left); frame samples
_INSIDE = "SOUNDSERVO_BENCH_NETNS"
_CONFIG = Path(__file__).resolve().parents[1] / "tests" / "robot" / "cyclonedds-loopback.xml"


def signal(seconds: float, seed: int = 0) -> np.ndarray:
    """(n, 2) float noise, the right channel DELAY samples late, at -20 dBFS."""
    x = np.random.default_rng(seed).normal(0.0, 0.1, round(seconds * RATE) + DELAY)
    return np.stack([x[DELAY:], x[:-DELAY]], axis=1)


class Peer:
    """The robot's side of DDS, in another process (`--peer`): it publishes odom at 20 Hz and reports
    each cmd_vel sample's arrival (perf_counter ns, CLOCK_MONOTONIC: one clock for both processes)."""

    def __init__(self) -> None:
        import subprocess

        self.arrivals: list[int] = []  # perf_counter ns
        self.values: list[float] = []  # angular.z
        self._cv = threading.Condition()
        self._ready = False
        argv = [sys.executable, "-m", "bench.bench_ros2", "--peer"]
        self._proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        with self._cv:  # the peer says "ready" once its participant exists
            self._cv.wait_for(lambda: self._ready, 30)

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            with self._cv:
                if line.startswith("ready"):
                    self._ready = True
                else:
                    t, w = line.split()
                    self.arrivals.append(int(t))
                    self.values.append(float(w))
                self._cv.notify_all()

    def wait_count(self, n: int, timeout: float = 5.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: len(self.arrivals) >= n, timeout)

    def wait_value(self, value: float, timeout: float = 10.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: bool(self.values) and self.values[-1] == value, timeout)

    def close(self) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.close()  # the peer ends when its standard input does
        self._proc.wait(timeout=10)
        self._thread.join(timeout=5)


def run_peer() -> None:
    """`--peer`: subscribe rt/cmd_vel, publish rt/odom at 20 Hz, print "t_ns omega" per sample."""
    from soundservo.robot import ros2_types as rt
    from soundservo.robot.ros2_dds import Endpoints

    dds = Endpoints(0)
    cmd, odom = dds.reader("rt/cmd_vel", rt.Twist), dds.writer("rt/odom", rt.Odometry)
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.05):
            odom.write(rt.Odometry())

    def listen() -> None:
        while not stop.is_set():
            samples = dds.wait(cmd, 0.02)
            now = time.perf_counter_ns()
            if samples:
                sys.stdout.write("".join(f"{now} {s.angular.z!r}\n" for s in samples))
                sys.stdout.flush()

    threads = [threading.Thread(target=f, daemon=True) for f in (publish, listen)]
    for t in threads:
        t.start()
    print("ready", flush=True)
    sys.stdin.read()  # until the bench closes it
    stop.set()
    for t in threads:
        t.join(timeout=5)
    dds.close()


def _stages(frames: list) -> tuple[TdoaStage, ServoStage]:
    first = TdoaStage(TdoaConfig(pooling="sum"))
    tau0 = float(np.median([p.record.tdoa[0] for f in frames[:200] for p in first.process(f)]))  # the init
    tracker = TrackerConfig(filter="kalman", gate=2.5, min_score=0.35, reacquire_windows=10, reacquire_count=4,
                            reacquire_score=0.35)  # fmt: skip
    servo = ServoStage(ServoConfig(desired=(0.0,)), tracker, init=TdoaInit(0, [tau0], [1.0], [0.0], 40))
    return TdoaStage(TdoaConfig(pooling="sum")), servo


def _paced(frames: list, robot: object) -> tuple[np.ndarray, np.ndarray]:
    """Hand the frames over at a sound card's pace; per window (perf_counter ns): the completing
    frame handed over, and its command handed to the robot (after TDOA, tracker and law)."""
    tdoa, servo = _stages(frames)
    handed, commanded = [], []
    t_start = time.perf_counter()
    for k, frame in enumerate(frames):
        time.sleep(max(0.0, t_start + (k + 1) * FRAME / RATE - time.perf_counter()))
        t0 = time.perf_counter_ns()
        for peaks in tdoa.process(frame):
            outputs = servo.process(peaks)
            handed.append(t0)
            commanded.append(time.perf_counter_ns())
            send_commands(outputs, robot)  # type: ignore[arg-type]
    return np.array(handed), np.array(commanded)


def _window_latency(handed: np.ndarray, commanded: np.ndarray, arrivals: list[int]) -> dict[str, np.ndarray]:
    """ms per window: compute (frame -> command), and frame -> the first arrival after its command.

    A command held for the robot's cycle replaces any held before it (the latest wins), so the first
    arrival after a window's command is that command (or a newer one, when it was replaced in turn)."""
    arr = np.sort(np.array(arrivals))
    idx = np.searchsorted(arr, commanded)
    ok = idx < arr.size
    return {"compute": (commanded - handed)[ok] / 1e6, "total": (arr[idx[ok]] - handed[ok]) / 1e6}


def latency(seconds: float) -> dict[str, dict[str, np.ndarray]]:
    """Window-to-command ms on both paths, the same frames."""
    frames = CaptureStage(RATE, 2, CaptureConfig()).push(signal(seconds))
    result = {}
    with ArcosEmulator(transport="tcp") as emu, open_robot(emu.url, sync_timeout=0.5) as robot:
        handed, commanded = _paced(frames, robot)
        emu.wait_for(lambda r: r and r[-1].t_ns > commanded[-1], timeout=1.0)  # the last held one goes
        arrivals = [r.t_ns for r in emu.wire() if r.cmd == Command.RVEL]  # the second of the pair
        result["ARCOS over TCP (emulator, 100 ms cycle)"] = _window_latency(handed, commanded, arrivals)
    peer = Peer()
    try:
        with open_robot("ros2") as robot:
            handed, commanded = _paced(frames, robot)
            peer.wait_count(len(peer.arrivals) + 1, 0.2)  # the last held one, if any
            arrivals = list(peer.arrivals)
        result["ROS 2 over DDS (loopback, 20 Hz)"] = _window_latency(handed, commanded, arrivals)
    finally:
        peer.close()
    return result


def one_by_one(n: int) -> dict[str, np.ndarray]:
    """ms from command() to its arrival, each command waited for before the next (cycle taken off)."""
    result = {}
    values = [0.001 * (k % 500 + 1) for k in range(n)]  # rad/s: each differs from the one before
    with ArcosEmulator(transport="tcp") as emu, open_robot(emu.url, sync_timeout=0.5, command_cycle=1e-6) as robot:
        out = []
        for w in values:
            before = len(emu.wire())
            t0 = time.perf_counter_ns()
            robot.command(0.0, w, 0)
            deadline = time.monotonic() + 1.0
            while not any(r.cmd == Command.RVEL for r in emu.wire()[before:]) and time.monotonic() < deadline:
                time.sleep(0.00005)
            rvel = [r for r in emu.wire()[before:] if r.cmd == Command.RVEL]
            if rvel:
                out.append((rvel[0].t_ns - t0) / 1e6)
        result["ARCOS over TCP (emulator)"] = np.array(out)
    peer = Peer()
    try:
        with open_robot("ros2", rate=1e6) as robot:
            out = []
            for w in values:
                before = len(peer.arrivals)
                t0 = time.perf_counter_ns()
                robot.command(0.0, w, 0)
                if peer.wait_count(before + 1, 1.0):
                    out.append((peer.arrivals[before] - t0) / 1e6)
            result["ROS 2 over DDS (loopback)"] = np.array(out)
    finally:
        peer.close()
    return result


def burst(n: int) -> dict[str, tuple[float, int]]:
    """`command()` calls per second with no waiting (cycle taken off), and how many arrived."""
    result = {}
    values = [0.001 * (k % 500 + 1) for k in range(n)]
    with ArcosEmulator(transport="tcp") as emu, open_robot(emu.url, sync_timeout=0.5, command_cycle=1e-6) as robot:
        before = sum(r.cmd == Command.RVEL for r in emu.wire())
        t0 = time.perf_counter()
        for w in values:
            robot.command(0.0, w, 0)
        dt = time.perf_counter() - t0
        last = round(np.degrees(values[-1]))
        emu.wait_for(lambda r: any(x.name == "RVEL" and x.arg == last for x in r[-4:]), timeout=30)
        result["ARCOS over TCP (emulator)"] = (n / dt, sum(r.cmd == Command.RVEL for r in emu.wire()) - before)
    peer = Peer()
    try:
        with open_robot("ros2", rate=1e6) as robot:
            t0 = time.perf_counter()
            for w in values:
                robot.command(0.0, w, 0)
            dt = time.perf_counter() - t0
            peer.wait_value(values[-1])
            result["ROS 2 over DDS (loopback)"] = (n / dt, len(peer.values))
    finally:
        peer.close()
    return result


def _reexec_in_netns() -> None:
    """Run this module again inside a private network namespace with loopback up (never returns)."""
    flags = "-n" if os.geteuid() == 0 else "-rn"
    env = dict(os.environ, **{_INSIDE: "1", "CYCLONEDDS_URI": _CONFIG.as_uri()})
    env.pop("ROS_DOMAIN_ID", None)
    argv = ["unshare", flags, "bash", "-c", 'ip link set lo up && exec "$@"', "netns", sys.executable, "-m",
            "bench.bench_ros2", *sys.argv[1:]]  # fmt: skip
    os.chdir(Path(__file__).resolve().parents[1])
    os.execvpe("unshare", argv, env)


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="audio for the latency runs (s)")
    ap.add_argument("--commands", type=int, default=1000, help="commands for the throughput runs")
    ap.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if os.environ.get(_INSIDE) != "1":
        _reexec_in_netns()
    if args.peer:
        run_peer()
        return
    lat = latency(args.seconds)
    print(f"{args.seconds:.0f} s of 48 kHz audio, frames at a sound card's pace; DDS peer in another process\n")
    print(
        "| window's completing frame -> command at the robot | windows | compute median ms | median ms "
        "| p99 ms | max ms |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, v in lat.items():
        t = v["total"]
        print(
            f"| {name} | {t.size} | {np.median(v['compute']):.2f} | {np.median(t):.2f} | "
            f"{np.percentile(t, 99):.2f} | {np.max(t):.2f} |"
        )
    print(f"\n| {args.commands} commands one by one, no cycle | commands/s | median ms | p99 ms |")
    print("|---|---:|---:|---:|")
    for name, v in one_by_one(args.commands).items():
        print(f"| {name} | {1000 / np.mean(v):.0f} | {np.median(v):.3f} | {np.percentile(v, 99):.3f} |")
    print(f"\n| {args.commands} commands in a burst, no cycle | command() calls/s | arrived |")
    print("|---|---:|---:|")
    for name, (rate, arrived) in burst(args.commands).items():
        print(f"| {name} | {rate:.0f} | {arrived} |")


if __name__ == "__main__":
    main()
