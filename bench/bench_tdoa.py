"""Benchmark of the TDOA stage: throughput, latency, accuracy on real and simulated rooms.

Run:  python -m bench.bench_tdoa [--quick]
Prints Markdown tables. Throughput is measured on one core (scipy.fft workers=1), best of 3.

Baseline: the widely copied per-window `gcc_phat` (numpy FFT over a 53 ms window, PHAT, x16 zero
padding, argmax of |cc|), written below. FFT floor: the transforms alone that any implementation of
the paper's front end needs (forward rfft of every frame of both channels; and with the padded inverse).
"""

from __future__ import annotations

import time
from pathlib import Path

import h5py
import numpy as np
import pyroomacoustics as pra
import scipy.fft
import soundfile as sf
from scipy.signal import fftconvolve, resample

from bench.options import BenchParser
from soundservo.log.records import Audio, Message
from soundservo.stages.base import run_stage
from soundservo.stages.tdoa import TdoaConfig, TdoaStage, tdoa_of_signal

DATA = Path(__file__).resolve().parents[1] / "data"
FS = 16000
ONE_SAMPLE = 1.0 / FS
# The paper's front end (85-sample contiguous frames, one window, max pooling, PHAT; the `paper` preset).
PAPER = dict(
    taper="rect", pooling="max", analysis_frame=None, frame_overlap=0.0, context=1, weighting="phat", gate_score=None,
    onset_frames=0, context_decay=1.0
)  # fmt: skip


def gcc_phat(sig: np.ndarray, refsig: np.ndarray, fs: int = 1, max_tau: float | None = None, interp: int = 16):
    """The widely copied GCC-PHAT (numpy FFT, zero padding x interp, argmax); tau = t_sig - t_refsig."""
    n = sig.shape[0] + refsig.shape[0]
    r = np.fft.rfft(sig, n=n) * np.conj(np.fft.rfft(refsig, n=n))
    cc = np.fft.irfft(r / np.abs(r), n=interp * n)
    max_shift = int(interp * n / 2)
    if max_tau:
        max_shift = min(int(interp * fs * max_tau), max_shift)
    cc = np.concatenate((cc[-max_shift:], cc[: max_shift + 1]))
    shift = np.argmax(np.abs(cc)) - max_shift
    return shift / float(interp * fs), cc


def baseline_tdoa(x: np.ndarray, a: float, window: int = 850) -> np.ndarray:
    """Best TDOA (s) of each window by the baseline, right relative to left."""
    return np.array(
        [gcc_phat(x[i : i + window, 1], x[i : i + window, 0], FS, a)[0] for i in range(0, len(x) - window + 1, window)]
    )


def _best_of(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def _speech() -> np.ndarray:
    s, rate = sf.read(DATA / "speech" / "librispeech_198-209-0000.ogg")
    assert rate == FS
    return s


def throughput(minutes: float) -> None:
    n = int(minutes * 60 * FS)
    rng = np.random.default_rng(0)
    s = rng.standard_normal(n + 7) * 0.1
    x = np.stack([s[7:], s[:-7]], axis=1)  # right delayed by 7 samples
    cfg = TdoaConfig(**PAPER)
    plan = cfg.plan()
    ours = _best_of(lambda: tdoa_of_signal(x, FS, cfg))
    default = _best_of(lambda: tdoa_of_signal(x, FS, TdoaConfig()))
    base_n = n // 20  # the baseline is slow: time 1/20 of the audio and scale
    base = _best_of(lambda: baseline_tdoa(x[:base_n], cfg.a), repeat=1) * 20
    w = n // plan.window
    frames = x[: w * plan.window].T.reshape(2, w * plan.frames, plan.frame)
    spec = scipy.fft.rfft(frames, n=plan.nfft, axis=-1)
    fwd = _best_of(lambda: scipy.fft.rfft(frames, n=plan.nfft, axis=-1))
    inv = _best_of(lambda: scipy.fft.irfft(spec[0, :w], n=plan.nfft * plan.padding, axis=-1))
    audio_s = n / FS
    print(f"\n### Throughput, {minutes:g} min of 16 kHz stereo, one core\n")
    print("| path | time (s) | x real time | paper's form vs it |")
    print("|---|---:|---:|---:|")
    for name, t in [
        ("soundservo tdoa_of_signal, paper's form (file path)", ours),
        ("soundservo tdoa_of_signal, defaults (file path)", default),
        ("baseline per-window gcc_phat (x16 interp, argmax)", base),
        ("FFT floor: forward rfft of all frames", fwd),
        ("FFT floor: forward + padded inverse per window", fwd + inv),
    ]:
        print(f"| {name} | {t:.3f} | {audio_s / t:,.0f} | {t / ours:.2f} |")
    stage_throughput(cfg, "paper's form")
    stage_throughput(TdoaConfig(), "defaults")
    exact_delay_accuracy(cfg)


def exact_delay_accuracy(cfg: TdoaConfig) -> None:
    """RMS error (samples) on exact fractional delays at 20 dB SNR over 37 directions."""
    rng = np.random.default_rng(5)
    errs: dict[str, list[float]] = {
        "ours, paper's form, max pooling": [],
        "ours, paper's form, sum pooling": [],
        "ours, defaults": [],
        "baseline gcc_phat": [],
    }
    for beta in np.radians(np.linspace(-90, 90, 37)):
        tau = cfg.a * np.sin(beta)
        s = rng.standard_normal(2 * FS)
        f = np.fft.rfftfreq(s.size, 1 / FS)
        x = 0.1 * np.stack([s, np.fft.irfft(np.fft.rfft(s) * np.exp(-2j * np.pi * f * tau), s.size)], 1)
        x += 0.01 * rng.standard_normal(x.shape)
        for pooling in ("max", "sum"):
            peaks = tdoa_of_signal(x, FS, TdoaConfig(**{**PAPER, "taper": "hann", "pooling": pooling}))
            errs[f"ours, paper's form, {pooling} pooling"] += [(p.tdoa[0] - tau) * FS for p in peaks]
        peaks = tdoa_of_signal(x, FS, TdoaConfig())[TdoaConfig().context :]  # once the context is full
        errs["ours, defaults"] += [(p.tdoa[0] - tau) * FS for p in peaks]
        errs["baseline gcc_phat"] += list((baseline_tdoa(x, cfg.a) - tau) * FS)
    print("\n### Exact fractional delays, 20 dB SNR, 37 directions: TDOA error RMS (samples at 16 kHz)\n")
    print("| estimator | RMS | max |")
    print("|---|---:|---:|")
    for name, e in errs.items():
        print(f"| {name} | {np.sqrt(np.mean(np.square(e))):.4f} | {np.max(np.abs(e)):.3f} |")


def _messages(x: np.ndarray, rate: int, frame: int = 256) -> list[Message]:
    xi = np.round(x * 32767).astype(np.int16)
    return [
        Message("/audio", round(i * 1e9 / rate), Audio(round(i * 1e9 / rate), rate, xi[i : i + frame]))
        for i in range(0, len(xi) - frame + 1, frame)
    ]


def stage_throughput(cfg: TdoaConfig, name: str) -> None:
    rate = 48000
    rng = np.random.default_rng(1)
    x = rng.standard_normal((60 * rate, 2)) * 0.1
    msgs = _messages(x, rate)
    stage = TdoaStage(cfg)
    lat = []
    t_all = time.perf_counter()
    for m in msgs:
        t = time.perf_counter()
        out = stage.process(m)
        dt = time.perf_counter() - t
        if out:
            lat.append(dt)
    t_all = time.perf_counter() - t_all
    lat_ms = np.array(lat) * 1e3
    # The file path of the CLI can merge messages into big blocks: same peaks, less overhead per call.
    big = _messages(x, rate, frame=rate)
    t_big = _best_of(lambda: list(run_stage(TdoaStage(cfg), big)), repeat=3)
    print(f"\n### Stage, live-like, {name}: 48 kHz int16 in 256-sample messages (resampling included)\n")
    print("| measure | value |")
    print("|---|---:|")
    print(f"| stream throughput, 256-sample messages (x real time) | {60 / t_all:,.0f} |")
    print(f"| stream throughput, 1 s blocks (x real time) | {60 / t_big:,.0f} |")
    print(f"| latency last sample of window -> peaks out, median (ms) | {np.median(lat_ms):.3f} |")
    print(f"| latency, p99 (ms) | {np.percentile(lat_ms, 99):.3f} |")
    print(f"| latency, max (ms) | {lat_ms.max():.3f} |")


# ---------------------------------------------------------------- accuracy

MICS = np.array(
    [
        [0.02285, 0.02285, 0.005],
        [-0.02285, 0.02285, 0.005],
        [-0.02285, -0.02285, 0.005],
        [0.02285, -0.02285, 0.005],
    ]
)


def multi_ssl_sets() -> list[tuple[np.ndarray, float, float]]:
    """(x (n, 2), truth tau, d) for every pair of every local one-source Multi_SSL file."""
    out = []
    for name, dist in [("a180e20_50cm.wav", 0.5), ("a180e20_250cm.wav", 2.5)]:
        x, _ = sf.read(DATA / "multi_ssl" / name)
        az, el = np.radians(180), np.radians(20)
        src = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]) + [0, 0, 0.005]
        t = np.linalg.norm(src - MICS, axis=1) / 343.0
        for left, right in [(1, 0), (2, 3), (1, 2), (0, 3), (2, 0), (3, 1)]:
            out.append((x[:, [left, right]], t[right] - t[left], float(np.linalg.norm(MICS[left] - MICS[right]))))
    return out


def brir_sets(speech: np.ndarray) -> list[tuple[np.ndarray, float, float]]:
    """Room A responses x real speech; truth = brute-force IR cross-correlation delay."""
    with h5py.File(DATA / "brir" / "UniS_Room_A_BRIR_16k.sofa", "r") as f:
        ir = f["Data.IR"][:]
    out = []
    for h in ir[::3]:
        up = 32
        left = resample(np.r_[h[1], np.zeros(256)], (h.shape[1] + 256) * up)
        right = resample(np.r_[h[0], np.zeros(256)], (h.shape[1] + 256) * up)
        # direct sound: the first 2.5 ms around the onset decide the truth, not the room
        onset = int(np.argmax(np.abs(left) > 0.3 * np.abs(left).max()))
        seg = slice(max(0, onset - 40 * up), onset + 40 * up)
        lag = np.argmax(np.correlate(right[seg], left[seg], "full")) - (seg.stop - seg.start - 1)
        x = np.stack([fftconvolve(speech, h[1]), fftconvolve(speech, h[0])], axis=1)
        out.append((x, lag / (up * FS), 0.31))
    return out


def room_sets(speech: np.ndarray, rt60: float, snr_db: float = 20.0) -> list[tuple[np.ndarray, float, float]]:
    """pyroomacoustics shoebox 6 x 5 x 3 m, image sources; pair d = 0.31 m, source 1.5 m away."""
    rng = np.random.default_rng(int(rt60 * 100))
    e_abs, order = pra.inverse_sabine(rt60, [6.0, 5.0, 3.0])
    out = []
    for bearing in np.radians([-70, -35, 0, 20, 55, 80]):
        mid = np.array([2.6, 2.2, 1.2])
        mics = mid[:, None] + np.array([[0, 0], [0.155, -0.155], [0, 0]])  # left at +y
        src = mid + 1.5 * np.array([np.cos(bearing), np.sin(bearing), 0.0])
        room = pra.ShoeBox([6.0, 5.0, 3.0], fs=FS, materials=pra.Material(e_abs), max_order=order)
        room.add_source(src, signal=speech)
        room.add_microphone_array(mics)
        room.simulate()
        x = room.mic_array.signals.T.copy()
        x /= np.abs(x).max() * 2
        p = np.mean(x**2)
        x += np.sqrt(p * 10 ** (-snr_db / 10)) * rng.standard_normal(x.shape)
        t = np.linalg.norm(src[:, None] - mics, axis=0) / pra.constants.get("c")
        out.append((x, t[1] - t[0], 0.31))
    return out


HANN = {**PAPER, "taper": "hann"}
VARIANTS = {
    "paper form (rect frames, max)": PAPER,
    "paper frames, hann, max": HANN,
    "paper frames, sum pooling (eq. 18)": {**HANN, "pooling": "sum"},
    "paper frames, PHAT-beta 0.7": {**HANN, "phat_beta": 0.7},
    "paper frames, speech band 300-4000 Hz": {**HANN, "band": (300.0, 4000.0)},
    "paper frames, onset weights, 3 frames (max)": {**HANN, "onset_frames": 3},
    "defaults (340-sample frames, 50 % overlap, 3 windows, MSC)": {},
}
GATES = {"no gate": dict(gate_dbfs=None), "gate -60 dBFS": {}, "gate floor +6 dB": dict(gate_floor_db=6.0)}


def _score(sets, **kw) -> tuple[float, float, float]:
    best = among = kept = total = 0
    for x, truth, d in sets:
        peaks = tdoa_of_signal(x, FS, TdoaConfig(d=d, **kw))
        total += len(peaks)
        for p in peaks:
            if p.tdoa.size:
                kept += 1
                best += abs(p.tdoa[0] - truth) <= ONE_SAMPLE
                among += np.any(np.abs(p.tdoa - truth) <= ONE_SAMPLE)
    return best / max(kept, 1), among / max(kept, 1), kept / max(total, 1)


def accuracy(quick: bool) -> None:
    speech = _speech()[: (4 if quick else 12) * FS]
    datasets = {"Multi_SSL (real)": multi_ssl_sets(), "BRIR room A x speech": brir_sets(speech)}
    for rt in [0.3] if quick else [0.3, 0.58, 0.9]:
        datasets[f"sim RT60 {rt} s"] = room_sets(speech, rt)
    print("\n### Accuracy: best peak within one sample / truth among the 5 peaks / windows kept\n")
    print("| variant | gate | " + " | ".join(datasets) + " |")
    print("|---|---|" + "---:|" * len(datasets))
    for vname, vkw in VARIANTS.items():
        for gname, gkw in GATES.items():
            cells = []
            for sets in datasets.values():
                b, a, k = _score(sets, **vkw, **gkw)
                cells.append(f"{b:.2f} / {a:.2f} / {k:.2f}")
            print(f"| {vname} | {gname} | " + " | ".join(cells) + " |")
    cells = []
    for sets in datasets.values():
        hits = np.concatenate([np.abs(baseline_tdoa(x, d / 343.0) - t) <= ONE_SAMPLE for x, t, d in sets])
        cells.append(f"{hits.mean():.2f} / - / 1.00")
    print("| baseline gcc_phat, one 53 ms window | no gate | " + " | ".join(cells) + " |")


def main() -> None:
    parser = BenchParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 min of audio, one room")
    args = parser.parse_args()
    throughput(1.0 if args.quick else 10.0)
    accuracy(args.quick)


if __name__ == "__main__":
    main()
