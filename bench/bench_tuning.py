"""The costs behind three tuned constants, each against its alternative, on 10 min of 48 kHz stereo.

- the zstd level of a log's chunks (soundservo.log.writer.ZSTD_LEVEL, 1) against zstd's default 3:
  CPU to compress the audio in 1 MiB chunks, and the size kept (share of the raw bytes);
- the rows per GEMM of the 48 -> 16 kHz resampler (soundservo.stages.tdoa._GEMM_ROWS, 64) against
  512: CPU to resample the whole file in 1 s blocks, and per live call of 256 samples;
- the start of a command (soundservo.cli.main): `soundservo tdoa` on a 10 min log in a fresh process,
  as the console script runs it (malloc tuned, the collector off while loading then frozen), without
  the malloc tuning, and without either: CPU (user + sys), system CPU and minor page faults.

    python -m bench.bench_tuning [--minutes 10] [--repeat 3]

CPU times are the best of --repeat runs (process time, one thread).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.bench_log import audio_block
from bench.options import BenchParser

ROOT = Path(__file__).resolve().parents[1]
RATE = 48000
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return min(times)


def zstd_levels(audio: np.ndarray, repeat: int) -> list[tuple[int, float, float]]:
    """(level, CPU s, size kept as a share of raw) of the audio compressed in 1 MiB chunks."""
    import zstandard

    raw = audio.tobytes()
    chunks = [raw[i : i + (1 << 20)] for i in range(0, len(raw), 1 << 20)]
    out = []
    for level in (1, 3):
        compress = zstandard.ZstdCompressor(level=level).compress
        size = sum(len(compress(c)) for c in chunks)
        out.append((level, _best(lambda c=compress: [c(x) for x in chunks], repeat), size / len(raw)))
    return out


def gemm_rows(audio: np.ndarray, repeat: int) -> list[tuple[int, float, float]]:
    """(rows, CPU s for the file in 1 s blocks, median us per live call of 256 samples)."""
    from soundservo.stages import tdoa

    out = []
    saved = tdoa._GEMM_ROWS
    try:
        for rows in (64, 512):
            tdoa._GEMM_ROWS = rows  # the resampler reads it at every call

            def whole() -> None:
                r = tdoa.StreamingResampler(RATE, 16000)
                for i in range(0, len(audio), RATE):
                    r.process(audio[i : i + RATE], 1 / 32768)

            r = tdoa.StreamingResampler(RATE, 16000)
            calls = []
            for i in range(0, min(len(audio), 60 * RATE), 256):
                t = time.perf_counter()
                r.process(audio[i : i + 256], 1 / 32768)
                calls.append(time.perf_counter() - t)
            out.append((rows, _best(whole, repeat), float(np.median(calls)) * 1e6))
    finally:
        tdoa._GEMM_ROWS = saved
    return out


START = """
import sys
import soundservo.cli.main as m
variant = sys.argv.pop(1)
sys.argv[0] = "soundservo"
if variant == "as installed":
    m.main()
elif variant == "no malloc tuning":
    m._tune_malloc = lambda: None
    m.main()
else:  # neither: the group alone, the collector on all along
    m.cli(prog_name="soundservo")
"""


def start_up(log: Path, out: Path, repeat: int) -> list[tuple[str, float, float, int]]:
    """(variant, CPU s, system CPU s, minor page faults) of `soundservo tdoa LOG` in a fresh process."""
    rows = []
    for variant in ("as installed", "no malloc tuning", "neither"):
        best = (np.inf, np.inf, 0)
        for _ in range(repeat):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            cmd = [sys.executable, "-c", START, variant, "tdoa", str(log), "-o", str(out), "--overwrite"]
            subprocess.run(cmd, env=ENV, check=True, cwd=ROOT)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            sys_s = after.ru_stime - before.ru_stime
            cpu = after.ru_utime - before.ru_utime + sys_s
            if cpu < best[0]:
                best = (cpu, sys_s, after.ru_minflt - before.ru_minflt)
        rows.append((variant, *best))
    return rows


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    audio = np.resize(audio_block(60.0), (int(args.minutes * 60 * RATE), 2))
    print(f"| zstd level, {args.minutes:g} min of 48 kHz stereo in 1 MiB chunks | CPU (s) | size / raw |")
    print("|---|---:|---:|")
    for level, cpu, share in zstd_levels(audio, args.repeat):
        print(f"| {level} | {cpu:.2f} | {share:.1%} |")
    print(f"\n| resampler rows per GEMM | CPU (s), {args.minutes:g} min in 1 s blocks | live 256-sample call (us) |")
    print("|---:|---:|---:|")
    for rows, cpu, us in gemm_rows(audio, args.repeat):
        print(f"| {rows} | {cpu:.3f} | {us:.0f} |")
    import soundfile as sf

    with tempfile.TemporaryDirectory() as tmp:
        wav, log, out = Path(tmp) / "a.wav", Path(tmp) / "a.mcap", Path(tmp) / "p.mcap"
        sf.write(wav, audio, RATE, subtype="PCM_16")
        subprocess.run([sys.executable, "-m", "soundservo", "capture", "--wav", str(wav), "-o", str(log)],
                       env=ENV, check=True, cwd=ROOT)  # fmt: skip
        print(f"\n| `soundservo tdoa`, {args.minutes:g} min log | CPU (s) | system CPU (s) | minor page faults |")
        print("|---|---:|---:|---:|")
        for variant, cpu, sys_s, faults in start_up(log, out, args.repeat):
            print(f"| {variant} | {cpu:.2f} | {sys_s:.2f} | {faults:,} |")


if __name__ == "__main__":
    main()
