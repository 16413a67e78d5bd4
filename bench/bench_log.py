"""Benchmark of the MCAP log layer: one hour of 48 kHz stereo int16 audio as 256-sample /audio messages.

Writes and reads it in file mode (chunked, zstd) and in stream mode (through a real OS pipe), and
reports seconds, times real time and bytes per second of audio on disk; then the per-message latency
through a pipe (median, p99). The baseline, in the same run, is mcap-ros2-support's own ROS 2 writer
and decoder on the same messages (its Python CDR codec), measured on a shorter stretch. Then the CDR
codec alone per message, soundservo's fast path against rosbags' generic (de)serialiser (which
soundservo used before), and a file of 1 s messages (what `capture --wav` writes).

    python -m bench.bench_log [--minutes 60]
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.options import BenchParser
from soundservo.log.reader import LogReader
from soundservo.log.records import Audio, Message
from soundservo.log.writer import LogWriter

RATE, FRAME = 48000, 256
ROOT = Path(__file__).resolve().parents[1]


def audio_block(seconds: float) -> np.ndarray:
    """Speech-like test audio: a looped speech file if bundled, else shaped noise, at 48 kHz."""
    import soundfile as sf
    from scipy.signal import resample_poly

    path = ROOT / "data" / "speech" / "cmu_arctic_us_axb_a0004.wav"
    rng = np.random.default_rng(0)
    if os.path.exists(path):
        x, fs = sf.read(path)
        x = resample_poly(x, RATE, fs)
    else:
        x = rng.standard_normal(RATE * 3) * 0.05
    n = int(seconds * RATE)
    mono = np.resize(x, n)
    stereo = np.stack([mono, np.roll(mono, 7)], axis=1) + 0.003 * rng.standard_normal((n, 2))
    return np.clip(stereo * 32768, -32768, 32767).astype(np.int16)


def messages(block: np.ndarray, repeat: int):
    n = len(block) // FRAME
    k = 0
    for _ in range(repeat):
        for i in range(n):
            t = (k * FRAME * 1_000_000_000) // RATE
            yield Message("/audio", t, Audio(t, RATE, block[i * FRAME : (i + 1) * FRAME]))
            k += 1


def bench_file(block, repeat, path):
    t0 = time.perf_counter()
    with LogWriter(path, overwrite=True) as w:
        for m in messages(block, repeat):
            w.write(m)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    n = sum(1 for m in LogReader(path) if m.record.samples.shape[0] == FRAME)
    t_read = time.perf_counter() - t0
    return t_write, t_read, os.path.getsize(path), n


WRITE_STREAM = """
import sys, numpy as np
from bench.bench_log import audio_block, messages
from soundservo.log.writer import LogWriter
block = audio_block(60.0)
with LogWriter('-') as w:
    for m in messages(block, int(sys.argv[1])):
        w.write(m)
"""


def bench_stream(repeat):
    """Writer process -> pipe -> reader (this process); writer time measured alone into /dev/null."""
    t0 = time.perf_counter()
    with open(os.devnull, "wb") as null:
        subprocess.run([sys.executable, "-c", WRITE_STREAM, str(repeat)], stdout=null, check=True, cwd=ROOT)
    t_write = time.perf_counter() - t0
    proc = subprocess.Popen([sys.executable, "-c", WRITE_STREAM, str(repeat)], stdout=subprocess.PIPE, cwd=ROOT)
    t0 = time.perf_counter()
    n = sum(1 for m in LogReader(proc.stdout) if m.record.samples.shape[0] == FRAME)
    t_pipe = time.perf_counter() - t0
    proc.wait()
    return t_write, t_pipe, n


LATENCY_WRITER = """
import sys, time
from soundservo.log.records import CmdVel, Message
from soundservo.log.writer import LogWriter
with LogWriter('-') as w:
    for i in range(int(sys.argv[1])):
        w.write(Message('/cmd_vel', time.monotonic_ns(), CmdVel(0.0, 0.0)))
        time.sleep(0.002)
"""


def bench_latency(n=2000):
    proc = subprocess.Popen([sys.executable, "-c", LATENCY_WRITER, str(n)], stdout=subprocess.PIPE)
    lat = [time.monotonic_ns() - m.log_time for m in LogReader(proc.stdout)]
    proc.wait()
    return np.array(lat) / 1e3


def bench_codec(block, n=20000):
    """Microseconds per /audio message: encode and decode, fast path and generic rosbags path."""
    from soundservo.log import codec

    msgs = [m.record for _, m in zip(range(n), messages(block, 1), strict=False)]
    data = [codec.encode(r) for r in msgs]
    name = "foxglove_msgs/msg/RawAudio"
    out = {}
    for label, fn, args in [
        ("encode, fast", codec.encode, msgs),
        ("encode, rosbags", codec.encode_generic, msgs),
        ("decode, fast", lambda d: codec.decode(name, d), data),
        ("decode, rosbags", lambda d: codec.decode_generic(name, d), data),
    ]:
        t0 = time.perf_counter()
        for a in args:
            fn(a)
        out[label] = (time.perf_counter() - t0) / len(args) * 1e6
    return out


def bench_big_messages(block, repeat, path):
    """Write and read the same audio as 1 s messages (capture --wav's default)."""
    t0 = time.perf_counter()
    with LogWriter(path, overwrite=True) as w:
        k = 0
        for _ in range(repeat):
            for i in range(0, len(block), RATE):
                t = k * 1_000_000_000
                w.write(Message("/audio", t, Audio(t, RATE, block[i : i + RATE])))
                k += 1
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames = sum(m.record.samples.shape[0] for m in LogReader(path))
    assert frames == repeat * len(block)
    return t_write, time.perf_counter() - t0


def bench_baseline(block, repeat, path):
    """mcap-ros2-support's writer and decoder on the same messages (the obvious alternative)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer as Ros2Writer

    from soundservo.log.schemas import schema_text

    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("foxglove_msgs/RawAudio", schema_text("foxglove_msgs/msg/RawAudio").decode())
        for m in messages(block, repeat):
            a = m.record
            w.write_message(
                "/audio",
                schema,
                {
                    "timestamp": {"sec": a.stamp // 10**9, "nanosec": a.stamp % 10**9},
                    "data": a.samples.tobytes(),
                    "format": "pcm-s16",
                    "sample_rate": RATE,
                    "number_of_channels": 2,
                },
                log_time=m.log_time,
                publish_time=m.log_time,
            )
        w.finish()
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    return t_write, time.perf_counter() - t0, n


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=int, default=60)
    ap.add_argument("--baseline-minutes", type=int, default=5)
    args = ap.parse_args()
    block = audio_block(60.0)
    audio_s = 60.0 * args.minutes
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tw, tr, size, n = bench_file(block, args.minutes, os.path.join(tmp, "a.mcap"))
        assert n == args.minutes * len(block) // FRAME
        rows.append(("soundservo file write", tw, audio_s / tw, size / audio_s))
        rows.append(("soundservo file read+decode", tr, audio_s / tr, size / audio_s))
        sw, sp, n2 = bench_stream(args.minutes)
        assert n2 == n
        rows.append(("soundservo stream write", sw, audio_s / sw, float("nan")))
        rows.append(("soundservo stream pipe write->read+decode", sp, audio_s / sp, float("nan")))
        bigw, bigr = bench_big_messages(block, args.minutes, os.path.join(tmp, "big.mcap"))
        rows.append(("soundservo file write, 1 s messages", bigw, audio_s / bigw, float("nan")))
        rows.append(("soundservo file read+decode, 1 s messages", bigr, audio_s / bigr, float("nan")))
        bw, br, _ = bench_baseline(block, args.baseline_minutes, os.path.join(tmp, "b.mcap"))
        base_s = 60.0 * args.baseline_minutes
        rows.append((f"baseline mcap-ros2 write ({args.baseline_minutes} min)", bw, base_s / bw, float("nan")))
        rows.append((f"baseline mcap-ros2 read+decode ({args.baseline_minutes} min)", br, base_s / br, float("nan")))
    lat = bench_latency()
    print(f"| {args.minutes} min of 48 kHz stereo, {n} messages | seconds | x real time | bytes/s of audio |")
    print("|---|---:|---:|---:|")
    for name, s, x, b in rows:
        print(f"| {name} | {s:.1f} | {x:.0f} | {'' if math.isnan(b) else f'{b:,.0f}'} |")
    raw = 48000 * 2 * 2
    print(
        f"\nraw pcm-s16 is {raw:,} bytes/s. Against the baseline: write {rows[0][2] / rows[-2][2]:.2f}x, "
        f"read+decode {rows[1][2] / rows[-1][2]:.2f}x its speed"
    )
    codec_us = bench_codec(block)
    print("\n| CDR codec, one 256-sample /audio message | us |\n|---|---:|")
    for label, us in codec_us.items():
        print(f"| {label} | {us:.2f} |")
    print(
        f"pipe latency per message (us): median {np.median(lat):.0f}, p99 {np.percentile(lat, 99):.0f} (n={len(lat)})"
    )


if __name__ == "__main__":
    main()
