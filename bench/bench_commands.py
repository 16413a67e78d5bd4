"""Benchmark of the commands end to end: `capture --wav` then `tdoa` on long 48 kHz stereo, vs a plain script.

Every row is a fresh process, timed from outside (start-up and imports included), one thread
(OMP/BLAS/numexpr threads 1; scipy.fft workers 1): wall time, and the CPU time of the process
(user + sys), which is what one core spends on it whatever else runs on a shared machine.

- `soundservo capture --wav long.wav -o a.mcap`, then `soundservo tdoa a.mcap -o p.mcap` (with and
  without --passthrough), and `tdoa` on a log of 256-sample messages (what a live capture writes);
- the kernel: `tdoa_of_signal` on the same samples, in a process that has already read them (its
  CPU time around the call only): what `tdoa` could cost without reading and writing logs;
- the import of the TDOA stage alone;
- the floor of the default front end, in-process: the resampler alone, and its FFTs alone (a float32
  rfft of every analysis frame of both channels, one zero-padded irfft per window);
(soundservo's modules are compiled to bytecode first, as in an installed package: see `_bytecode`);
- the baseline: a plain script that reads the file, resamples it to 16 kHz (scipy.signal.resample_poly)
  and runs the widely copied per-window gcc_phat (bench/bench_tdoa.py) on every 53 ms window.

    python -m bench.bench_commands [--minutes 10] [--cache DIR] [--skip-baseline] [--before OLD_TREE]

The generated sound file is cached (folder commands-noise-48k of the cache root, see --cache).
"""

from __future__ import annotations

import inspect
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

from bench import cache
from bench.bench_tdoa import gcc_phat
from bench.options import BenchParser

RATE = 48000
SOUND = "commands-noise-48k"  # cache folder: the generated sound files (noise bursts, 48 kHz int16 WAV)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
SS = [sys.executable, "-m", "soundservo"]

KERNEL = """
import sys, time, numpy as np, soundfile as sf
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal
x, rate = sf.read(sys.argv[1], dtype="int16")
x = x / 32768.0
best = min(
    (lambda t: (tdoa_of_signal(x, rate, TdoaConfig()), time.process_time() - t)[1])(time.process_time())
    for _ in range(int(sys.argv[2]))
)
print(best)
"""

# The floor of the default front end (10x the baseline's subject): what any implementation of it must
# compute per second of audio, here with the stage's own compiled pieces, in-process (CPU around each):
# the 48 -> 16 kHz resampler on the int16 samples in 1 s blocks, and the transforms: a float32 rfft of
# every analysis frame of both channels (each frame once: frames overlap, windows share them) and one
# zero-padded irfft per window.
FLOOR = """
import sys, time, numpy as np, soundfile as sf
from soundservo.stages import _fft
from soundservo.stages.tdoa import StreamingResampler, TdoaConfig
x, rate = sf.read(sys.argv[1], dtype="int16")
plan = TdoaConfig().plan()
def resample():
    r = StreamingResampler(rate, plan.rate)
    return [r.process(x[i : i + rate], 1 / 32768) for i in range(0, len(x), rate)] + [r.flush()]
def best(fn, n):
    times = []
    for _ in range(n):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return min(times)
y = np.concatenate(resample())
n_frames = (len(y) - plan.frame) // plan.step + 1
frames = np.lib.stride_tricks.sliding_window_view(y.T, plan.frame, axis=-1)[:, :: plan.step][:, :n_frames]
padded = np.zeros((2, n_frames, plan.nfft), np.float32)
padded[..., : plan.frame] = frames
windows = len(y) // plan.hop
spec = np.ones((windows, plan.nfft // 2 + 1), np.complex64)
blocks = [slice(i, i + 640) for i in range(0, n_frames, 640)]  # as the stage calls it: 128 windows a call
forward = best(lambda: [_fft.rfft(padded[:, b], 1) for b in blocks], int(sys.argv[2]))
inverse = best(lambda: [_fft.irfft(spec[i : i + 128], plan.nfft * plan.padding, 1) for i in range(0, windows, 128)],
               int(sys.argv[2]))  # fmt: skip
print(best(resample, int(sys.argv[2])), forward + inverse)
"""

# The plain script: the per-window gcc_phat is bench_tdoa's (the widely copied one), pasted in as source
# so that the script stays standalone (no soundservo import in the baseline's process).
BASELINE = f"""
import sys, numpy as np, soundfile as sf
from scipy.signal import resample_poly

{inspect.getsource(gcc_phat)}
x, rate = sf.read(sys.argv[1])
y = resample_poly(x, 1, rate // 16000, axis=0)
w = 850
tau = [gcc_phat(y[i : i + w, 1], y[i : i + w, 0], 16000, 0.31 / 343)[0] for i in range(0, len(y) - w + 1, w)]
np.save(sys.argv[2], np.array(tau))
"""


def sound_file(minutes: float) -> Path:
    """The generated sound file of `minutes` (made when absent), named by its length and its code."""
    path = cache.cache_dir(SOUND) / f"bursts-{minutes:g}min-{cache.digest(minutes, inspect.getsource(_wav))}.wav"
    if not path.exists():
        part = path.with_name(f".{path.stem}.{os.getpid()}.part.wav")
        _wav(part, minutes)
        part.replace(path)
    return path


def _wav(path: Path, minutes: float) -> None:
    """Noise bursts from one source on the left (the right channel 8 samples late), 48 kHz int16."""
    rng = np.random.default_rng(1)
    n = int(minutes * 60 * RATE)
    s = rng.standard_normal(n + 8) * 0.1
    env = (np.sin(np.arange(n) / RATE * 2 * np.pi * 1.7) > -0.2).astype(float)
    x = np.stack([s[8:] * env, s[:n] * env], 1) + rng.standard_normal((n, 2)) * 0.003
    sf.write(path, x, RATE, subtype="PCM_16")


def _run(args: list[str], env: dict[str, str] | None = None) -> tuple[float, float, str]:
    """Run a command; its wall time, its CPU time (user + sys, s) and its standard output.

    It runs in a neutral folder: `python -m` puts the working folder first on the path, which must not
    be a source tree (the --before rows would run this one)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    out = subprocess.run(args, env=env or ENV, check=True, capture_output=True, text=True, cwd=tempfile.gettempdir())
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return wall, cpu, out.stdout


def _bytecode(tree: Path) -> None:
    """Compile a tree's soundservo modules to bytecode first, as an installed package has them (pip
    compiles them at install, and Python caches them at a first run). Machines that set
    PYTHONDONTWRITEBYTECODE (this one and CI do) would otherwise compile all of soundservo at every
    start, ~0.07 s per command that no user pays."""
    command = [sys.executable, "-m", "compileall", "-q", str(tree / "soundservo")]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)


def _peak_count(path: Path) -> int:
    from soundservo.log.reader import LogReader

    with LogReader(path, topics={"/tdoa/peaks"}) as r:
        return sum(1 for _ in r.entries())


def main() -> None:
    ap = BenchParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    cache.add_option(ap)
    ap.add_argument("--repeat", type=int, default=2, help="runs of each command; the best is kept")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--before", help="a source tree of an older soundservo (its `soundservo/` inside): time it too")
    args = ap.parse_args()
    cache.use(args.cache)
    wav = sound_file(args.minutes)
    with tempfile.TemporaryDirectory() as tmp:
        a, a256, p = Path(tmp) / "a.mcap", Path(tmp) / "a256.mcap", Path(tmp) / "p.mcap"
        runs = {
            "capture --wav (1 s messages)": [*SS, "capture", "--wav", str(wav), "-o", str(a), "--overwrite"],
            "tdoa": [*SS, "tdoa", str(a), "-o", str(p), "--overwrite"],
            "tdoa --no-passthrough": [*SS, "tdoa", str(a), "--no-passthrough", "-o", str(p), "--overwrite"],
            "capture --wav --file-frame 256": [*SS, "capture", "--wav", str(wav), "--file-frame", "256", "-o",
                                               str(a256), "--overwrite"],
            "tdoa on 256-sample messages": [*SS, "tdoa", str(a256), "-o", str(p), "--overwrite"],
            "import soundservo.stages.tdoa": [sys.executable, "-c", "import soundservo.stages.tdoa"],
        }  # fmt: skip
        old_env = {**ENV, "PYTHONPATH": str(Path(args.before).resolve())} if args.before else None
        old = Path(tmp) / "old.mcap"
        if args.before:
            runs["before: capture --wav"] = [*SS, "capture", "--wav", str(wav), "-o", str(old), "--overwrite"]
            runs["before: tdoa"] = [*SS, "tdoa", str(old), "-o", str(p) + ".old", "--overwrite"]
        _bytecode(Path(__file__).resolve().parents[1])
        if args.before:
            _bytecode(Path(args.before).resolve())
        best: dict[str, tuple[float, float]] = {}
        for _ in range(args.repeat):
            for name, cmd in runs.items():
                if "-o" in cmd:  # a fresh output: deleting the last run's 115 MB is not the command's work
                    Path(cmd[cmd.index("-o") + 1]).unlink(missing_ok=True)
                wall, cpu, _ = _run(cmd, old_env if name.startswith("before") else None)
                old = best.get(name, (np.inf, np.inf))
                best[name] = (min(old[0], wall), min(old[1], cpu))
        windows = _peak_count(p)
        kernel_cpu = float(_run([sys.executable, "-c", KERNEL, str(wav), str(args.repeat)])[2])
        resample_cpu, fft_cpu = map(float, _run([sys.executable, "-c", FLOOR, str(wav), str(args.repeat)])[2].split())
        base = None
        if not args.skip_baseline:
            wall, cpu, _ = _run([sys.executable, "-c", BASELINE, str(wav), str(Path(tmp) / "tau.npy")])
            base = (wall, cpu)
            assert abs(len(np.load(Path(tmp) / "tau.npy")) - windows) <= 1
    audio_s = args.minutes * 60
    pair = tuple(best["capture --wav (1 s messages)"][i] + best["tdoa"][i] for i in range(2))
    rows = [*best.items(), ("capture --wav then tdoa", pair)]
    if args.before:
        rows.append(("before: capture --wav then tdoa",
                     tuple(best["before: capture --wav"][i] + best["before: tdoa"][i] for i in range(2))))  # fmt: skip
    print(f"\n### Commands end to end, {args.minutes:g} min of 48 kHz stereo, one thread each, best of {args.repeat}\n")
    print("| run | wall (s) | CPU (s) | x real time (CPU) | baseline CPU / this CPU |")
    print("|---|---:|---:|---:|---:|")
    for name, (wall, cpu) in rows:
        ratio = f"{base[1] / cpu:.1f}" if base else "-"
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {audio_s / cpu:,.0f} | {ratio} |")
    print(f"| kernel: tdoa_of_signal (in-process, CPU around the call) | - | {kernel_cpu:.2f} "
          f"| {audio_s / kernel_cpu:,.0f} | {base[1] / kernel_cpu:.1f} |" if base else "")  # fmt: skip
    for name, cpu in [("floor: the 48 -> 16 kHz resampler alone (in-process)", resample_cpu),
                      ("floor: the default front end's FFTs alone (rfft per frame, padded irfft per window)", fft_cpu),
                      ("floor: resampler + FFTs", resample_cpu + fft_cpu)]:  # fmt: skip
        ratio = f"{base[1] / cpu:.1f}" if base else "-"
        print(f"| {name} | - | {cpu:.2f} | {audio_s / cpu:,.0f} | {ratio} |")
    if base:
        print(f"| baseline script: resample_poly + per-window gcc_phat | {base[0]:.2f} | {base[1]:.2f} "
              f"| {audio_s / base[1]:,.0f} | 1.0 |")  # fmt: skip
    print(f"\n{windows} windows. tdoa / kernel (CPU): {best['tdoa'][1] / kernel_cpu:.2f}; "
          f"tdoa --no-passthrough / kernel: {best['tdoa --no-passthrough'][1] / kernel_cpu:.2f}")  # fmt: skip
    print(f"cores available: {len(os.sched_getaffinity(0))}; load average {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
