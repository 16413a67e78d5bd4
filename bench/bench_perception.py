"""Perception benchmark of the TDOA front end: per-window accuracy in many rooms, every candidate in one run.

Run:  python -m bench.bench_perception [--split report|tune] [--rooms N] [--variants NAME,...] [--cache DIR]
      python -m bench.bench_perception --generate-only --split report   # fill the room cache only
Prints Markdown tables.

Data (reverberant rooms, where the paper's front end is weak, and two measured sets):
- generated shoebox rooms (pyroomacoustics image sources): random size (4-9 x 3-7 x 2.5-3.5 m),
  target RT60 uniform 0.3-0.9 s (the table reports the RT60 measured on the responses), SNR uniform
  10-25 dB of white sensor noise, random robot position and heading, one source at 1-3 m in any
  direction (behind the pair too), heights 0.4-1.2 m (microphones) and 1.0-1.8 m (source). Each room is
  heard with speech (LibriSpeech 198 and CMU Arctic axb, alternating by seed: two speakers) and with a
  noise-burst source (white bursts of 50-300 ms). Seeds: TUNE = 0-39 (what the defaults were chosen
  on), REPORT = 1000-1099 (never looked at while tuning). Responses cached in the folder RESPONSES of the
  cache root (bench/cache.py; --cache).
- the BRIR room A x speech set (data/brir, truth from the anechoic responses' direct sound) and the
  Multi_SSL recordings (data/multi_ssl, truth from the geometry), as in bench_tdoa.py.

Per window of an active source (dry source energy within 30 dB of its loudest window): best peak within
one sample of the truth ("best"), truth among the p = 5 peaks ("among"), both without any gate. Gate:
the share of the active windows that give peaks ("kept") and the share of ALL windows that give peaks,
silent ones included, whose best peak is within one sample ("precision"), with the stage's own gate
and, in the second table, a confidence gate (a floor on the best peak's score) on top of it.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
import time
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy.signal import fftconvolve

from bench import cache
from bench.options import BenchParser
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

DATA = Path(__file__).resolve().parents[1] / "data"
RESPONSES = "perception-responses-16k"  # cache folder: each room's two impulse responses and measured RT60
FS = 16000
C = 343.0
D = 0.31
ONE_SAMPLE = 1.0 / FS
SPLITS = {"tune": range(0, 40), "report": range(1000, 1100)}
SECONDS = 4.0


# ---------------------------------------------------------------- rooms


def room_geometry(seed: int) -> dict:
    """Random room, robot pose and source of one seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    dims = np.array([rng.uniform(4, 9), rng.uniform(3, 7), rng.uniform(2.5, 3.5)])
    while True:
        mid = np.array([rng.uniform(0.8, dims[0] - 0.8), rng.uniform(0.8, dims[1] - 0.8), rng.uniform(0.4, 1.2)])
        heading = rng.uniform(-np.pi, np.pi)
        dist, bearing = rng.uniform(1.0, 3.0), rng.uniform(-np.pi, np.pi)
        src = mid + dist * np.array([np.cos(heading + bearing), np.sin(heading + bearing), 0.0])
        src[2] = rng.uniform(1.0, 1.8)
        if np.all(src[:2] > 0.5) and np.all(src[:2] < dims[:2] - 0.5):
            break
    left_dir = np.array([-np.sin(heading), np.cos(heading), 0.0])  # robot y axis: left
    mics = np.stack([mid + D / 2 * left_dir, mid - D / 2 * left_dir], axis=1)  # (3, 2): left, right
    t = np.linalg.norm(src[:, None] - mics, axis=0) / C
    return {
        "dims": dims,
        "mics": mics,
        "src": src,
        "rt60": rng.uniform(0.3, 0.9),
        "snr": rng.uniform(10.0, 25.0),
        "tau": float(t[1] - t[0]),
        "delay": float(t.min()),
    }


def room_response(seed: int) -> dict:
    """Geometry plus the two impulse responses (left, right) of a seed's room, cached in RESPONSES
    (named by the geometry and the code that computes the responses)."""
    geo = room_geometry(seed)
    tag = cache.digest(geo, FS, inspect.getsource(_responses))
    saved = cache.cached_arrays(cache.cache_dir(RESPONSES) / f"room-{seed}-{tag}.npz", lambda: _responses(geo))
    return {**geo, "h": saved["h"], "rt60_measured": float(saved["rt60_measured"])}


def _responses(geo: dict) -> dict[str, np.ndarray]:
    """pyroomacoustics' responses (2, n) of the room `geo` and their median measured RT60 (s)."""
    import pyroomacoustics as pra

    e_abs, order = pra.inverse_sabine(geo["rt60"], geo["dims"])
    # Order 45 keeps generation under a second per room; the tail it cuts is reported as measured RT60.
    room = pra.ShoeBox(geo["dims"], fs=FS, materials=pra.Material(e_abs), max_order=min(order, 45))
    room.add_source(geo["src"])
    room.add_microphone_array(geo["mics"])
    room.compute_rir()
    n = max(len(room.rir[0][0]), len(room.rir[1][0]))
    h = np.zeros((2, n))
    for m in range(2):
        h[m, : len(room.rir[m][0])] = room.rir[m][0]
    return {"h": h, "rt60_measured": np.float64(np.median(room.measure_rt60()))}


def _speech_sources() -> list[np.ndarray]:
    libri, _ = sf.read(DATA / "speech" / "librispeech_198-209-0000.ogg")
    arctic = np.concatenate([sf.read(DATA / "speech" / f"cmu_arctic_us_axb_{n}.wav")[0] for n in ("a0004", "a0006")])
    return [libri, arctic]


def source_signal(kind: str, seed: int, speech: list[np.ndarray]) -> np.ndarray:
    """SECONDS of dry source: speech (speaker by seed parity) or white noise bursts."""
    rng = np.random.default_rng(seed + 7919)
    n = int(SECONDS * FS)
    if kind == "speech":
        s = speech[seed % 2]
        start = rng.integers(0, max(1, len(s) - n))
        out = np.zeros(n)
        seg = s[start : start + n]
        out[: len(seg)] = seg
        return out / np.abs(out).max()
    out = np.zeros(n)
    t = int(rng.uniform(0.0, 0.2) * FS)
    while t < n:
        length = int(rng.uniform(0.05, 0.3) * FS)
        ramp = np.minimum(1.0, np.minimum(np.arange(length), np.arange(length)[::-1]) / 32)
        out[t : t + length] = (rng.standard_normal(length) * ramp)[: n - t]
        t += length + int(rng.uniform(0.1, 0.5) * FS)
    return out / np.abs(out).max()


def room_case(seed: int, kind: str, speech: list[np.ndarray]) -> dict:
    """Microphone signals (n, 2), truth and the per-sample dry direct-sound power of one room and source."""
    room = room_response(seed)
    s = source_signal(kind, seed, speech)
    x = np.stack([fftconvolve(s, room["h"][0])[: len(s)], fftconvolve(s, room["h"][1])[: len(s)]], axis=1)
    rng = np.random.default_rng(seed + 104729)
    p = np.mean(x**2)
    x += np.sqrt(p * 10 ** (-room["snr"] / 10)) * rng.standard_normal(x.shape)
    x *= 0.5 / np.abs(x).max()
    shift = round(room["delay"] * FS)
    direct = np.zeros(len(s))
    direct[shift:] = s[: len(s) - shift] ** 2
    return {"x": x, "tau": room["tau"], "d": D, "direct": direct, "rt60": room["rt60"], "seed": seed}


def generate(seeds: range) -> None:
    """Fill the response cache (slow part) with a progress line."""
    t0 = time.time()
    for i, seed in enumerate(seeds):
        room_response(seed)
        print(f"\rroom {i + 1}/{len(seeds)} ({time.time() - t0:.0f} s)", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)


# ---------------------------------------------------------------- measured sets


def brir_cases(speech: list[np.ndarray]) -> list[dict]:
    """Room A (RT60 0.32 s) x both speakers at every 3rd azimuth; truth from the anechoic responses."""
    import h5py
    from scipy.signal import resample

    def load(name: str) -> np.ndarray:
        with h5py.File(DATA / "brir" / name, "r") as f:
            return f["Data.IR"][:]

    def ir_tdoa(h: np.ndarray) -> tuple[float, int]:
        """t_right - t_left (s) of the direct sound (32x brute-force correlation) and its onset sample."""
        up = 32
        left = resample(np.r_[h[1], np.zeros(256)], (h.shape[1] + 256) * up)
        right = resample(np.r_[h[0], np.zeros(256)], (h.shape[1] + 256) * up)
        lag = np.argmax(np.correlate(right, left, "full")) - (len(left) - 1)
        return lag / (up * FS), int(np.argmax(np.abs(h[1]) > 0.3 * np.abs(h[1]).max()))

    room, anechoic = load("UniS_Room_A_BRIR_16k.sofa"), load("UniS_Anechoic_BRIR_16k.sofa")
    out = []
    n = int(SECONDS * FS)
    for i in range(0, len(room), 3):
        tau, onset = ir_tdoa(anechoic[i])
        for k, sp in enumerate(speech):
            s = np.zeros(n)
            seg = sp[int(1.5 * FS) * k : int(1.5 * FS) * k + n]
            s[: len(seg)] = seg
            h = room[i]
            x = np.stack([fftconvolve(s, h[1])[:n], fftconvolve(s, h[0])[:n]], axis=1)
            direct = np.zeros(n)
            direct[onset:] = s[: n - onset] ** 2
            out.append({"x": x, "tau": tau, "d": D, "direct": direct, "rt60": 0.32, "seed": i})
    return out


MICS = np.array(
    [[0.02285, 0.02285, 0.005], [-0.02285, 0.02285, 0.005], [-0.02285, -0.02285, 0.005], [0.02285, -0.02285, 0.005]]
)


def multi_ssl_cases() -> list[dict]:
    """Every pair of the two one-source Multi_SSL recordings; truth from the geometry. The loudspeaker
    plays all along, so every window counts as active."""
    out = []
    for name, dist in [("a180e20_50cm.wav", 0.5), ("a180e20_250cm.wav", 2.5)]:
        x, _ = sf.read(DATA / "multi_ssl" / name)
        az, el = np.radians(180), np.radians(20)
        src = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]) + [0, 0, 0.005]
        t = np.linalg.norm(src - MICS, axis=1) / C
        for left, right in [(1, 0), (2, 3), (1, 2), (0, 3), (2, 0), (3, 1)]:
            d = float(np.linalg.norm(MICS[left] - MICS[right]))
            out.append({"x": x[:, [left, right]], "tau": t[right] - t[left], "d": d, "direct": None, "rt60": 0.0})
    return out


# ---------------------------------------------------------------- scoring


@dataclasses.dataclass
class Tally:
    """Per-window counts over a set of cases (active windows only)."""

    active: int = 0
    best: int = 0
    among: int = 0
    kept: int = 0
    kept_best: int = 0
    kept_all: int = 0  # windows with peaks, silent ones included, and those right
    kept_all_best: int = 0
    # (best score, hit, active, passed the stage's gate) of every window, silent ones included
    scores: list = dataclasses.field(default_factory=list)

    def row(self) -> str:
        a = max(self.active, 1)
        precision = self.kept_all_best / max(self.kept_all, 1)
        return f"{self.best / a:.3f} / {self.among / a:.3f} / {self.kept / a:.2f} / {precision:.2f}"


def evaluate(cases: list[dict], cfg: TdoaConfig) -> Tally:
    """Run the stage on every case; count the active windows' hits (see the module docstring)."""
    t = Tally()
    plan = cfg.plan()
    for case in cases:
        c = dataclasses.replace(cfg, d=case["d"])
        peaks = tdoa_of_signal(case["x"], FS, c)
        if case["direct"] is not None:
            ends = np.array([round(p.stamp * FS / 1e9) for p in peaks])
            cum = np.r_[0.0, np.cumsum(case["direct"])]
            e = cum[np.minimum(ends, len(cum) - 1)] - cum[np.maximum(ends - plan.window, 0)]
            active = e > 1e-3 * e.max()
        else:
            active = np.ones(len(peaks), bool)
        ungated = tdoa_of_signal(
            case["x"], FS, dataclasses.replace(c, gate_dbfs=None, gate_floor_db=None, gate_score=None)
        )
        for p, q, on in zip(peaks, ungated, active, strict=True):
            hit = bool(abs(q.tdoa[0] - case["tau"]) <= ONE_SAMPLE) if q.tdoa.size else False
            t.scores.append((float(q.score[0]) if q.score.size else 0.0, hit, bool(on), bool(p.tdoa.size)))
            if p.tdoa.size:
                t.kept_all += 1
                t.kept_all_best += bool(abs(p.tdoa[0] - case["tau"]) <= ONE_SAMPLE)
            if not on:
                continue
            t.active += 1
            t.best += hit
            t.among += bool(np.any(np.abs(q.tdoa - case["tau"]) <= ONE_SAMPLE))
            if p.tdoa.size:
                t.kept += 1
                t.kept_best += bool(abs(p.tdoa[0] - case["tau"]) <= ONE_SAMPLE)
    return t


def score_gate(t: Tally, floor: float) -> tuple[float, float]:
    """A confidence gate at `floor` on top of the stage's gate: (share of the active windows kept,
    share of ALL kept windows, silent ones included, whose best peak is within one sample)."""
    s = np.array(t.scores, dtype=np.float64)
    keep = (s[:, 0] >= floor) & (s[:, 3] > 0)
    active = s[:, 2] > 0
    kept_active = float(keep[active].mean()) if active.any() else 0.0
    return kept_active, float(s[keep, 1].mean()) if keep.any() else 0.0


# Every field that differs from the defaults, spelled out (the defaults are this bench's winner).
PAPER = dict(
    taper="rect",
    pooling="max",
    analysis_frame=None,
    frame_overlap=0.0,
    context=1,
    weighting="phat",
    gate_score=None,
    onset_frames=0,
    context_decay=1.0,
)
PLAIN = {**PAPER, "frames": 1, "frame_length": 850 / 16000, "pooling": "sum"}  # one 850-sample frame
VARIANTS: dict[str, dict] = {
    "paper (85-sample rect frames, max)": PAPER,
    "plain 53 ms GCC-PHAT window": PLAIN,
    "robust (paper frames, hann, sum)": {**PAPER, "taper": "hann", "pooling": "sum"},
    "defaults": {},
}


def candidate(name: str) -> dict:
    """Variants by name: 'D' (the defaults) or 'F<samples>o<overlap%>c<context>[w<weighting>][p<power>]
    [cur][max][rect]' (decay 1 and no onsets unless given), then optionally 'd<decay>' (context_decay),
    'n<frames>' (onset_frames), 'g<score floor>'
    (gate_score), 'q<confidence>' (gate_confidence), 'f<dB>' (gate_floor_db) and 'b<Hz>' (band: only
    frequencies from that one up to Nyquist)."""
    import re

    m = re.fullmatch(
        r"(?:D|F(\d+)o(\d+)c(\d+)(?:w(msc|cdr|phat))?(?:p([\d.]+))?(cur)?(max)?(rect)?)(?:d([\d.]+))?(?:n(\d+))?(?:g([\d.]+))?(?:q([\d.]+))?(?:f([\d.]+))?(?:b(\d+))?",
        name,
    )
    if not m:
        raise SystemExit(f"Error: variant {name!r} not understood")
    frame, overlap, context, weighting, power, cur, mx, rect = m.groups()[:8]
    decay, onset, gate_score, confidence, floor_db, low = m.groups()[8:]
    out: dict = {}
    if frame:
        out = dict(
            analysis_frame=int(frame) / FS,
            frame_overlap=int(overlap) / 100,
            context=int(context),
            weighting=weighting or "phat",
            coherence_power=float(power or 1.0),
            pool_context=cur is None,
            pooling="max" if mx else "sum",
            taper="rect" if rect else "hann",
            context_decay=1.0,  # an F-name spells out its front end: no decay, no onsets unless d / n say so
            onset_frames=0,
        )
    if decay:
        out["context_decay"] = float(decay)
    if onset:
        out["onset_frames"] = int(onset)
    if gate_score:
        out["gate_score"] = float(gate_score)
    if confidence:
        out["gate_confidence"] = float(confidence)
    if floor_db:
        out["gate_floor_db"] = float(floor_db)
    if low:
        out["band"] = (float(low), FS / 2)
    return out


def main() -> None:
    parser = BenchParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=sorted(SPLITS), default="report")
    parser.add_argument("--generate-only", action="store_true")
    parser.add_argument("--rooms", type=int, help="first N rooms of the split only")
    parser.add_argument("--variants", default="", help="extra candidates, comma-separated (see candidate())")
    parser.add_argument("--sets", default="speech,burst,brir,multi_ssl")
    parser.add_argument("--floors", default="0.1,0.15,0.2,0.25,0.3,0.35,0.4")
    cache.add_option(parser)
    args = parser.parse_args()
    cache.use(args.cache)
    seeds = SPLITS[args.split][: args.rooms]
    if args.generate_only:
        generate(seeds)
        return
    speech = _speech_sources()
    sets: dict[str, list[dict]] = {}
    for name in args.sets.split(","):
        if name in ("speech", "burst"):
            cases = [room_case(seed, name, speech) for seed in seeds]
            sets[f"{name}, {args.split} rooms"] = cases
            if args.split == "report":  # the two halves of the RT60 range, about 40 rooms each
                sets[f"{name}, RT60 < 0.6 s"] = [c for c in cases if c["rt60"] < 0.6]
                sets[f"{name}, RT60 >= 0.6 s"] = [c for c in cases if c["rt60"] >= 0.6]
        elif name == "brir":
            sets["BRIR room A x speech"] = brir_cases(speech)
        elif name == "multi_ssl":
            sets["Multi_SSL"] = multi_ssl_cases()
    variants = dict(VARIANTS)
    for name in filter(None, args.variants.split(",")):
        variants[name] = candidate(name)
    floors = [float(f) for f in args.floors.split(",")]
    print(f"\n### Best within one sample / truth among 5 / kept by the gate / precision kept ({args.split} seeds)\n")
    print("| variant | " + " | ".join(sets) + " |")
    print("|---|" + "---:|" * len(sets))
    tallies = {}
    for vname, kw in variants.items():
        cfg = TdoaConfig(**kw)
        tallied: dict[int, Tally] = {}  # a case shared by several sets (the RT60 halves) runs once

        def tally(cases: list[dict], cfg: TdoaConfig = cfg, tallied: dict[int, Tally] = tallied) -> Tally:
            parts = [tallied.setdefault(id(c), evaluate([c], cfg)) for c in cases]
            return Tally(
                *(sum(getattr(t, f) for t in parts) for f in ("active", "best", "among", "kept", "kept_best")),
                sum(t.kept_all for t in parts),
                sum(t.kept_all_best for t in parts),
                [x for t in parts for x in t.scores],
            )

        tallies[vname] = {sname: tally(cases) for sname, cases in sets.items()}
        print(f"| {vname} | " + " | ".join(t.row() for t in tallies[vname].values()) + " |", flush=True)
    print("\n### Score gate (best peak's score >= floor): active windows kept / precision of every kept window\n")
    print("| variant | set | " + " | ".join(f">= {f:g}" for f in floors) + " |")
    print("|---|---|" + "---:|" * len(floors))
    for vname, per_set in tallies.items():
        for sname, t in per_set.items():
            cells = [score_gate(t, f) for f in floors]
            print(f"| {vname} | {sname} | " + " | ".join(f"{k:.2f} / {p:.2f}" for k, p in cells) + " |")


if __name__ == "__main__":
    main()
