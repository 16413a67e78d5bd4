"""Bench: the first step (init-cluster) on still two-source rooms with exact truth.

Conditions (the robot still; see bench/rooms.py):
    rooms:   generated rooms, speech and the paper's 25 ms noise bursts (3 to 9 dB below the speech),
             sources 1-3 m away, RT60 0.3-0.9 s, SNR 10-25 dB (seed s = room s);
    paper-b: data/scenarios/paper-b.toml at its start pose (3 m from the sources), scenario seed s
             (signals, tail and sensor noise change with the seed, the geometry does not);
    speech:  the same generated rooms without the burst source: ONE source (K = 1; the robot's fan and
             the ventilation are still there), the first step of paper-a and hard-behind.
    ism:     the generated rooms through pyroomacoustics' image sources (bench/rooms.render_ism: every
             emitter its own response, no shared late tail);
    talkers: the same with a second talker in place of the bursts, 0-6 dB below the first voice;
    bursts:  the generated rooms with the speech silent: the burst source ALONE (K = 1, the same levels,
             fan and ventilation); paper-b-speech, paper-b-bursts: paper-b's start pose with one of its
             sources alone. --alone adds to rooms and paper-b the row "each source alone": the voiced
             anchor on the voice alone and one source's first step on the bursts alone, both over the
             two-source first step's N windows, both right: the level these detectors reach without the
             other source (not a strict bound: a voice's anchor can be right only with the bursts on).
Each room's audio (12 s by default: N = 150 and 200 need 8.1 and 10.7 s) is rendered once at 16 kHz
(about 0.5 s per room) and cached (bench/cache.py: under --cache, else $SOUNDSERVO_BENCH_CACHE, else
~/.cache/soundservo-bench; folders rooms-sim-16k, rooms-ism-16k and paper-b-16k); the TDOA stage runs
with the settings given by --tdoa (so a new front end is measured by passing its settings).

Per init-cluster variant: all found = each true TDOA (the one of "speech") has a chosen TDOA within 2
samples (125 us at 16 kHz; the K chosen ascending against the truth ascending); also the share of rooms
where init-cluster refused (fewer than K consistent clusters), and per source how often its truth is
within one sample of some peak (what any clustering can work with).

Run: python -m bench.bench_first_step [--seeds 0-39] [--tdoa-preset default|paper] [--tdoa KEY=VALUE ...]
[--condition rooms paper-b ism talkers speech bursts paper-b-speech paper-b-bursts] [--alone] [--seconds 12]
[--cache DIR]
"default" = the dataclass defaults (for two sources: the voiced anchor from the audio, then selection
"coactivity" for the other, N = multi_windows = 150); "coact N=150" = the same without the anchor (the
default before it);
"coact" = selection "coactivity" with that N (soundservo/stages/init_cluster/selection.py); "paper"/"score" =
selection "best" (the K best-scored clusters: "paper N=40" is the default before the co-activity).
Tuning seeds: 0-39; report seeds: 1000-1039 (say which in the README).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect

import numpy as np

from bench import cache, rooms
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.errors import BadInput
from soundservo.log.records import Audio, TdoaInit, TdoaPeaks
from soundservo.presets import PRESETS
from soundservo.sim.scenario import load_scenario
from soundservo.stages.init_cluster import InitClusterConfig, VoiceListener
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

ROOT = rooms.ROOT
PAPER_B = ROOT / "data" / "scenarios" / "paper-b.toml"
PAPER_B_AUDIO = "paper-b-16k"  # cache folder: paper-b at its start pose, still or turning, at 16 kHz
SAMPLE = rooms.SAMPLE
COACT = {"selection": "coactivity"}  # the peaks alone (every rule before the voiced anchor)
BEST = {"selection": "best"}  # the K best-scored clusters (the paper; the default before the co-activity)
VARIANTS = {  # name: InitClusterConfig fields on top of sources=2 (all given but "default")
    "default": {},
    "paper N=40": {**BEST},
    "paper N=100": {**BEST, "windows": 100},
    "score N=40": {**BEST, "weighting": "score"},
    "score N=100": {**BEST, "weighting": "score", "windows": 100},
    "coact N=40": {**COACT, "multi_windows": 40},
    "coact N=100": {**COACT, "multi_windows": 100},
    "coact N=150": {**COACT, "multi_windows": 150},  # the default before the anchor
    "coact N=200": {**COACT, "multi_windows": 200},
    "coact score N=100": {**COACT, "weighting": "score", "multi_windows": 100},
    "coact N=150 E=1": {**COACT, "multi_windows": 150, "energy_contrast": 1.0},
    "anchor N=100": {"multi_windows": 100},  # the voiced anchor with fewer / more windows
    "anchor N=200": {"multi_windows": 200},
    "anchor E=0": {"anchored_energy_contrast": 0.0},  # the energy cue's weight with the anchor
    "anchor E=0.5": {"anchored_energy_contrast": 0.5},
    "anchor E=2": {"anchored_energy_contrast": 2.0},
    "anchor onset=0": {"anchored_onset_weight": 0.0},  # the onset cue's power (0: the rule before it)
    "anchor onset=0.5": {"anchored_onset_weight": 0.5},
    "anchor minf=0.3": {"min_frequency": 0.3},  # more candidates for the second source
    "anchor minf=0.25": {"min_frequency": 0.25},
    "anchor cand=12": {"candidates": 12},
}
ONE_SOURCE = {  # K = 1: no selection; the onset cue's power (0: the best-scored cluster, the rule before it)
    "default": {},
    "onset=0": {"onset_weight": 0.0},
    "onset=0.5": {"onset_weight": 0.5},
    "onset=1": {"onset_weight": 1.0},
    "onset=3": {"onset_weight": 3.0},
    "N=100": {"windows": 100},
    "N=150": {"windows": 150},
}


def parse_settings(items: list[str]) -> dict[str, object]:
    """KEY=VALUE pairs (numbers, true/false, none, LOW:HIGH pairs, or strings) as TdoaConfig fields."""
    out: dict[str, object] = {}
    for item in items:
        key, _, raw = item.partition("=")
        value: object = raw
        if ":" in raw:  # a pair such as band=300:8000
            value = tuple(float(v) for v in raw.split(":"))
        elif raw.lower() in ("none", "null"):
            value = None
        elif raw.lower() in ("true", "false"):
            value = raw.lower() == "true"
        else:
            for cast in (int, float):
                try:
                    value = cast(raw)
                    break
                except ValueError:
                    pass
        out[key.replace("-", "_")] = value
    return out


def tdoa_config(preset: str, items: list[str]) -> TdoaConfig:
    """The TDOA stage's config: a preset's values ("default" = the code's), then KEY=VALUE settings."""
    base = dict(PRESETS[preset].get("tdoa", {}))
    if preset == "paper":
        base |= {k: v for k, v in PRESETS[preset]["model"].items() if k in ("d", "c")}
    return TdoaConfig(**{**base, **parse_settings(items)})  # type: ignore[arg-type]


ONE = ("speech", "bursts", "paper-b-speech", "paper-b-bursts")  # the conditions with one source (K = 1)
ALONE = {"rooms": ("speech", "bursts"), "paper-b": ("paper-b-speech", "paper-b-bursts")}  # voice, bursts alone


def paper_b(seed: int, seconds: float, alone: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Audio (n, 2) at 16 kHz (float32) of paper-b at its start pose with scenario seed `seed`, and the
    truth (2,), or with `alone` ("speech" or "bursts") that source alone (the other silent) and its
    truth (1,). Cached in PAPER_B_AUDIO."""
    s = dataclasses.replace(load_scenario(PAPER_B), seed=seed)
    pose = s.start_pose()
    truth = s.true_tdoa(pose, 0.0)
    if alone is not None:
        i = [src.name for src in s.sources].index(alone)
        s, truth = dataclasses.replace(s, sources=s.sources[i : i + 1]), truth[i : i + 1]

    def render() -> np.ndarray:
        n = round(seconds * rooms.RATE)
        return s.renderer(rate=rooms.RATE).render(0, n, pose, s.source_positions(0.0)).astype(np.float32)

    tag = cache.scenario_digest(s, seconds, inspect.getsource(paper_b))
    name = f"still{'-' + alone if alone else ''}-{seed}-{seconds:g}s-{tag}.npy"
    return cache.cached_array(cache.cache_dir(PAPER_B_AUDIO) / name, render), truth


def scene(condition: str, seed: int, tdoa: TdoaConfig, seconds: float) -> tuple[list[TdoaPeaks], np.ndarray, Audio]:
    """Peaks of one still room, its true TDOAs in scenario order (speech, bursts; one of them for the
    conditions of one source), and its audio as captured (16 kHz int16: what `init-cluster` reads from
    /audio for the voiced anchor and the onset cue)."""
    if condition in ("rooms", "speech", "ism", "talkers", "bursts"):
        room = rooms.still(seed, seconds)
        truth = rooms.truth(room)[0]
        if condition == "speech":
            room = dataclasses.replace(room, bursts_xy=None)
            truth = rooms.truth(room)[0][:1]
        if condition == "bursts":
            room, truth = dataclasses.replace(room, speaks=False), truth[1:]
        if condition == "ism":
            audio = rooms.render_ism(room).astype(np.float64)
        elif condition == "talkers":
            audio = rooms.render_ism(room, talker=True).astype(np.float64)
        else:
            audio = rooms.render(room).astype(np.float64)
    else:
        audio, truth = paper_b(seed, seconds, condition.removeprefix("paper-b-") if condition != "paper-b" else None)
    pcm = np.round(np.clip(audio.astype(np.float64), -1, 1) * 32767)
    return tdoa_of_signal(pcm / 32768, rooms.RATE, tdoa), truth, Audio(0, rooms.RATE, pcm.astype(np.int16))


def first_step(peaks: list[TdoaPeaks], config: InitClusterConfig, audio: Audio | None = None) -> TdoaInit:
    """The first step as the init-cluster stage takes it: its N windows, and the audio heard until the
    last of them ends (for the voiced anchor)."""
    peaks = peaks[: config.window_count]
    listener = VoiceListener(config)
    if audio is not None and peaks:
        end = round(peaks[-1].stamp * audio.rate / 1e9)
        listener.listen(Audio(audio.stamp, audio.rate, audio.samples[:end]))
    return listener.result(peaks)


def both_found(
    peaks: list[TdoaPeaks], truth: np.ndarray, config: InitClusterConfig, audio: Audio | None = None
) -> tuple[bool, bool]:
    """(both within 2 samples, refused)."""
    try:
        init = first_step(peaks, config, audio)
    except BadInput:
        return False, True
    return bool(np.all(np.abs(np.sort(init.tdoa) - np.sort(truth)) <= 2 * SAMPLE)), False


def alone_found(condition: str, seed: int, tdoa: TdoaConfig, seconds: float) -> tuple[bool, bool]:
    """Each source of a two-source `condition` heard ALONE (the other silent) over the same N windows as
    the two-source first step: (the voiced anchor finds the voice, the one-source first step finds the
    bursts), each within 2 samples. Both true is the level the detectors reach without interference (the
    README's "ceiling"; not a strict bound on the two-source step)."""
    n = InitClusterConfig(sources=2).window_count
    voice_cond, bursts_cond = ALONE[condition]
    peaks, truth, audio = scene(voice_cond, seed, tdoa, seconds)
    listener = VoiceListener(InitClusterConfig(sources=2))
    listener.listen(Audio(audio.stamp, audio.rate, audio.samples[: round(peaks[n - 1].stamp * audio.rate / 1e9)]))
    with contextlib.suppress(BadInput):  # the anchor is found before the clusters are asked for a second source
        listener.result(peaks[:n])
    anchor = listener.anchor
    voice = anchor is not None and bool(abs(anchor.tdoa - truth[0]) <= 2 * SAMPLE)
    peaks, truth, audio = scene(bursts_cond, seed, tdoa, seconds)
    bursts, _ = both_found(peaks, truth, InitClusterConfig(sources=1, windows=n), audio)
    return voice, bursts


def main() -> None:
    ap = BenchParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_seeds(ap, "0-39", "tuning 0-39, report 1000-1039")
    ap.add_argument("--tdoa-preset", default="default", choices=["default", "paper"], help="TDOA settings base")
    ap.add_argument("--tdoa", nargs="*", default=[], metavar="KEY=VALUE", help="TdoaConfig settings on top")
    conditions = ["rooms", "paper-b", "ism", "talkers", *ONE]
    ap.add_argument("--condition", nargs="*", default=["rooms", "paper-b"], choices=conditions)
    ap.add_argument(
        "--alone",
        action="store_true",
        help="rooms, paper-b: also each source alone (the anchor on the voice, one source's first step on the bursts)",
    )
    ap.add_argument("--seconds", type=float, default=12.0, help="audio per room (s); N=150 needs 8.1 s, 200 11 s")
    cache.add_option(ap)
    args = ap.parse_args()
    cache.use(args.cache)
    seeds: list[int] = args.seeds
    tdoa = tdoa_config(args.tdoa_preset, args.tdoa)
    print(f"tdoa: preset {args.tdoa_preset}, then {parse_settings(args.tdoa) or 'nothing'}; seeds {seeds_text(seeds)}")
    for condition in args.condition:
        k = 1 if condition in ONE else 2
        variants = ONE_SOURCE if k == 1 else VARIANTS
        results: dict[str, list] = {name: [] for name in variants}
        present, alone = [], []
        for seed in seeds:
            if args.alone and condition in ALONE:
                alone.append(alone_found(condition, seed, tdoa, args.seconds))
            peaks, truth, audio = scene(condition, seed, tdoa, args.seconds)
            present.append([np.mean([np.any(np.abs(p.tdoa - t) <= SAMPLE) for p in peaks[:100]]) for t in truth])
            for name, over in variants.items():
                config = InitClusterConfig(sources=k, **over)  # type: ignore[arg-type]
                if len(peaks) >= config.window_count:  # else the audio is too short for this N: not measured
                    results[name].append(both_found(peaks, truth, config, audio))
        pres = np.mean(present, axis=0)
        names = ["bursts"] if condition in ("bursts", "paper-b-bursts") else ["speech", "bursts"][:k]
        shares = ", ".join(f"{n} {p:.0%}" for n, p in zip(names, pres, strict=True))
        heard = f"truth within 1 sample of a peak: {shares} of windows"
        print(f"\n{condition}: {len(seeds)} rooms; {heard}")
        print(f"{'init-cluster':>20} {'all found':>10} {'refused':>8}")
        for name, r in results.items():
            if len(r) < len(seeds):
                print(f"{name:>20} {'-':>10} {'-':>8}  (needs longer --seconds)")
                continue
            arr = np.array(r)
            print(f"{name:>20} {arr[:, 0].mean():10.0%} {arr[:, 1].mean():8.0%}")
        if alone:
            a = np.array(alone)
            each = f"voice {a[:, 0].mean():.0%}, bursts {a[:, 1].mean():.0%}"
            print(f"{'each source alone':>20} {np.all(a, axis=1).mean():10.0%} {'':>8}  ({each}; the detectors' level)")


if __name__ == "__main__":
    main()
