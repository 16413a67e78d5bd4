"""Bench: can two microphones hear the direct path at all? An oracle that knows the true TDOA.

For each scenario and seed the closed loop runs as `soundservo sim` does (default preset unless
`--variant`), and every window's GCC correlation is recomputed from the run's own `/audio` with the
front end's kernel (`_gcc.gcc_windows`; checked: its peaks are the logged `/tdoa/peaks`). With the
true TDOA of each window (the simulator's exact geometry) it counts, over the windows after the
first step (the talker heard, the robot free to move):

    best:    the front end's best peak within one sample (62.5 us) of the truth;
    among:   the truth within one sample of one of the p peaks;
    visible: the correlation has a local maximum within one sample of the truth (however weak);
    margin:  median over windows of R(truth) - max R elsewhere (beyond one sample; R's peak score
             scale, 1 for a pure delay): below 0 the direct path is not the strongest lag;
    pooled M, truth-aligned: the correlations of the last M windows summed after shifting each by the
             true TDOA change since it (perfect motion compensation, of the robot and the talker): is
             the best lag within one sample? An upper bound for any longer integration;
    pooled M, odometry-aligned: shifted only by the change the robot's own motion made (what
             odometry and the track could give), the talker's motion left in;
    pooled M, plain: summed unshifted (what a longer context does);
    tracked: the servo's track within one sample of the truth;
    still pooled: the correlations of the first step's windows (robot and talker still) summed: is the
             best lag outside the tau = 0 zone within 2 samples of the truth? (share of runs);
    init ok: the first step's TDOA within 2 samples of the truth at its end (share of runs); with
             other first steps (`--first-steps`, [init_cluster] options, `tdoa.KEY=V` for the peaks it
             is given) on the same run's first seconds (the robot is still until the first step ends);
    best / among with other front ends (`--front-ends`): the same run's audio through the TDOA stage
             with other [tdoa] settings (open loop: the robot moved as the default made it).

Run: python -m bench.bench_edge [--scenarios far-reverberant,far-walking,paper-a] [--seeds 0-9]
[--jobs 2] [--pool 1,5,10,20] [--variant 'tdoa.context=4'] (a variant as bench_sim's: options on
the default) [--front-ends 'context=5,weighting=cdr;coherence_power=2'] ([tdoa] options, ';' within
one, ',' between them; a tuple as 300/4000). Seeds: tune 0-19, report 1000-1039 (as bench_sim).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bench.bench_sim import SCENARIOS, _parsed, _variant
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.analysis.batch import map_logs
from soundservo.log.records import Audio, Message, TdoaInit, TdoaPeaks, TdoaTrack
from soundservo.log.topics import AUDIO, INIT, PEAKS, TRACK, TRUTH_ROBOT, TRUTH_TDOA
from soundservo.pipeline import resolve_config
from soundservo.sim.loop import SimRun
from soundservo.sim.scenario import load_scenario
from soundservo.stages._gcc import gcc_windows, pick_peaks
from soundservo.stages.init_cluster import InitClusterStage
from soundservo.stages.init_cluster.constants import ZERO_WIDTH
from soundservo.stages.tdoa import StreamingResampler, TdoaConfig, tdoa_of_signal

ONE_SAMPLE = 1.0 / 16000  # s


@dataclass(frozen=True)
class Job:
    scenario: str
    seed: int
    variant: str
    pool: tuple[int, ...]
    front_ends: tuple[str, ...] = ()
    first_steps: tuple[str, ...] = ()


@dataclass
class _Run:
    """What one closed-loop run gives the oracle, window by window."""

    audio: np.ndarray  # (n, 2) int16 at the capture rate
    rate: int
    peaks: list[TdoaPeaks]
    truth: np.ndarray  # (W,) true TDOA of the target (s) at each window's step
    poses: np.ndarray  # (W, 3) robot pose at each window's step
    times: np.ndarray  # (W,) the step's time (s)
    track: np.ndarray  # (W,) the track's TDOA (s), NaN before the first step is done
    config: Any
    init_error: float  # |first step's TDOA - truth| (s) when it was found
    init_truth: float  # the truth (s) when it was found


def _run(job: Job) -> tuple[_Run, Any]:
    scenario = replace(load_scenario(SCENARIOS / f"{job.scenario}.toml"), seed=job.seed)
    preset, options = _variant(job.variant)
    layers = ((f"variant {job.variant}", options(job.scenario)),)
    sim = SimRun(scenario, layers=layers, preset=preset)
    audio, peaks, truth, poses, times, track = [], [], [], [], [], []
    tau, pose, t, tracked, init_error, init_truth = math.nan, (math.nan,) * 3, math.nan, math.nan, math.nan, math.nan
    for m in sim.messages():
        r = m.record
        if m.topic == AUDIO and isinstance(r, Audio):
            audio.append(r.samples)
            rate = r.rate
        elif m.topic == TRUTH_TDOA and isinstance(r, TdoaTrack):
            tau, t = float(r.tdoa[0]), m.log_time / 1e9
        elif m.topic == TRUTH_ROBOT:
            pose = (r.x, r.y, r.theta)  # type: ignore[union-attr]
        elif m.topic == INIT and isinstance(r, TdoaInit) and r.tdoa.size:
            init_error, init_truth = abs(float(r.tdoa[0]) - tau), tau
        elif m.topic == TRACK and isinstance(r, TdoaTrack):
            tracked = float(r.tdoa[0])
            track[-1] = tracked  # the track of the window just logged
        elif m.topic == PEAKS and isinstance(r, TdoaPeaks):
            peaks.append(r)
            truth.append(tau)
            poses.append(pose)
            times.append(t)
            track.append(math.nan)
    run = _Run(np.concatenate(audio), rate, peaks, np.asarray(truth), np.asarray(poses), np.asarray(times),
               np.asarray(track), sim.config, init_error, init_truth)  # fmt: skip
    return run, scenario


def _correlations(run: _Run) -> tuple[np.ndarray, Any]:
    """Every window's correlation as the front end computes it, from the run's audio."""
    cfg = run.config.tdoa
    plan = cfg.plan()
    y = StreamingResampler(run.rate, cfg.rate).process(run.audio, 1.0 / 32768)
    x = np.concatenate([np.zeros((plan.lead, 2)), y.astype(np.float64)])
    _, corr = gcc_windows(x, plan, 0)
    corr = corr[: len(run.peaks)]
    tdoa, _ = pick_peaks(corr, plan)
    logged = np.array([p.tdoa[0] if p.tdoa.size else np.nan for p in run.peaks])
    same = np.isnan(logged) | (np.abs(tdoa[:, 0] - logged) < 1e-9)
    if not np.all(same):
        raise RuntimeError(f"recomputed peaks differ from the log in {np.sum(~same)} windows")
    return corr, plan


def _shifted(row: np.ndarray, lags: np.ndarray, shift: float) -> np.ndarray:
    """row(lag - shift) on the same grid (linear interpolation; outside: the row's minimum)."""
    return np.interp(lags - shift, lags, row, left=row.min(), right=row.min())


def _pooled_hits(corr: np.ndarray, lags: np.ndarray, truth: np.ndarray, shifts: Callable[[int, int], float],
                 sel: np.ndarray, m: int) -> float:  # fmt: skip
    """Share of the selected windows w whose sum of the last m rows, row k shifted by shifts(w, k) (s),
    peaks within one sample of truth[w] (s)."""
    hits = []
    for w in np.flatnonzero(sel):
        ks = range(max(0, w - m + 1), w + 1)
        total = sum(_shifted(corr[k], lags, shifts(w, k)) for k in ks)
        hits.append(abs(lags[int(np.argmax(total))] - truth[w]) <= ONE_SAMPLE)
    return float(np.mean(hits)) if hits else math.nan


def _front_end(text: str) -> TdoaConfig:
    """[tdoa] options on the default preset: "context=5;band=300/4000"."""
    table: dict[str, Any] = {}
    for part in filter(None, text.split(";")):
        key, value = part.split("=", 1)
        table[key] = tuple(float(v) for v in value.split("/")) if "/" in value else _parsed(value)
    return resolve_config((f"front end {text}", {"tdoa": table})).tdoa


def _still_pooled(corr: np.ndarray, lags: np.ndarray, run: _Run) -> float:
    """1.0 when the summed correlation of the windows before the first track peaks, outside the tau = 0
    zone, within 2 samples of the truth then; else 0.0."""
    first = int(np.argmax(np.isfinite(run.track)))
    total = corr[:first].sum(axis=0)
    total[np.abs(lags) <= ZERO_WIDTH / 16000] = -np.inf
    return float(abs(lags[int(np.argmax(total))] - run.init_truth) <= 2 * ONE_SAMPLE)


def _first_step(run: _Run, text: str) -> float:
    """|TDOA - truth| (s) of the first step with `text`'s options, on the run's audio and peaks
    (recomputed when `tdoa.KEY=V` options are given), fed as the stage reads a log."""
    tables: dict[str, dict[str, Any]] = {"init_cluster": {}, "tdoa": {}}
    for part in filter(None, text.split(";")):
        key, value = part.split("=", 1)
        table, _, name = key.rpartition(".")
        tables[table or "init_cluster"][name] = _parsed(value)
    cfg = resolve_config((f"first step {text}", tables))
    peaks = run.peaks if not tables["tdoa"] else tdoa_of_signal(run.audio / 32768.0, run.rate, cfg.tdoa)
    stage = InitClusterStage(cfg.init_cluster)
    frame = run.audio.shape[0] // max(1, len(run.peaks))  # the audio of one window (its blocks)
    out: list[Message] = []
    for i, p in enumerate(peaks):
        block = run.audio[i * frame : (i + 1) * frame]
        if AUDIO in stage.topics:
            out += stage.process(Message(AUDIO, p.stamp, Audio(p.stamp, run.rate, block)))
        out += stage.process(Message(PEAKS, p.stamp, p))
        if out:
            break
    init = next((m.record for m in out if isinstance(m.record, TdoaInit)), None)
    return abs(float(init.tdoa[0]) - run.init_truth) if init is not None and init.tdoa.size else math.inf


def _hits(peaks: list[TdoaPeaks], truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per window: the best peak within one sample of the truth; the truth within one sample of a peak."""
    pairs = list(zip(peaks, truth, strict=False))
    best = np.array([p.tdoa.size > 0 and abs(p.tdoa[0] - tau) <= ONE_SAMPLE for p, tau in pairs])
    among = np.array([p.tdoa.size > 0 and np.min(np.abs(p.tdoa - tau)) <= ONE_SAMPLE for p, tau in pairs])
    return best, among


def measure(job: Job) -> dict[str, Any]:
    """One run: the oracle's shares over the windows after the first step."""
    run, scenario = _run(job)
    corr, plan = _correlations(run)
    lags = (np.arange(corr.shape[1]) - plan.max_lag) * plan.grid_step
    truth = run.truth
    sel = np.isfinite(run.track) & np.isfinite(truth)  # after the first step
    near = np.abs(lags[None, :] - truth[:, None]) <= ONE_SAMPLE
    inside = np.abs(lags) <= plan.a
    r_true = np.where(near, corr, -np.inf).max(axis=1)
    r_else = np.where(~near & inside[None, :], corr, -np.inf).max(axis=1)
    local = np.zeros_like(corr, dtype=bool)
    local[:, 1:-1] = (corr[:, 1:-1] > corr[:, :-2]) & (corr[:, 1:-1] >= corr[:, 2:])
    visible = np.any(local & near, axis=1)
    best, among = _hits(run.peaks, truth)

    def exact(w: int, k: int) -> float:
        return truth[w] - truth[k]

    def odometry(w: int, k: int) -> float:  # the source as it was at k, heard from the pose at w
        return float(scenario.true_tdoa(tuple(run.poses[w]), run.times[k])[0]) - truth[k]

    out: dict[str, Any] = {
        "windows": int(sel.sum()),
        "best": float(best[sel].mean()), "among": float(among[sel].mean()), "visible": float(visible[sel].mean()),
        "margin": float(np.median((r_true - r_else)[sel])),
        "tracked": float(np.mean(np.abs(run.track - truth)[sel] <= ONE_SAMPLE)),
        "init ok": float(run.init_error <= 2 * ONE_SAMPLE),
        "still pooled": _still_pooled(corr, lags, run),
    }  # fmt: skip
    for m in job.pool:
        out[f"exact{m}"] = _pooled_hits(corr, lags, truth, exact, sel, m)
        out[f"odom{m}"] = _pooled_hits(corr, lags, truth, odometry, sel, m) if m > 1 else out[f"exact{m}"]
        out[f"plain{m}"] = _pooled_hits(corr, lags, truth, lambda w, k: 0.0, sel, m) if m > 1 else out[f"exact{m}"]
    for text in job.first_steps:
        out[f"fs {text}"] = float(_first_step(run, text) <= 2 * ONE_SAMPLE)
    for text in job.front_ends:
        peaks = tdoa_of_signal(run.audio / 32768.0, run.rate, _front_end(text))[: len(run.peaks)]
        b, a = _hits(peaks, truth[: len(peaks)])
        out[f"fe {text}"] = (float(b[sel].mean()), float(a[sel].mean()))
    return out


def main() -> None:
    ap = BenchParser(description=__doc__.split("\n")[0])
    add_seeds(ap, "0-9", "tune 0-19, report 1000-1039")
    ap.add_argument("--scenarios", default="far-reverberant,far-walking,paper-a")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--pool", default="1,5,10,20", help="windows pooled by the oracle, comma-separated")
    ap.add_argument("--variant", default="default", help="options on the default, as bench_sim's variants")
    ap.add_argument("--front-ends", default="", help="[tdoa] options, ';' within one, ',' between them")
    ap.add_argument("--first-steps", default="", help="[init_cluster] options (tdoa.KEY=V: its peaks), as --front-ends")
    args = ap.parse_args()
    pool = tuple(int(v) for v in args.pool.split(","))
    names = args.scenarios.split(",")
    front_ends = ("", *filter(None, args.front_ends.split(",")))  # "": the default, as a check
    first_steps = ("", *filter(None, args.first_steps.split(",")))
    jobs = [Job(n, s, args.variant, pool, front_ends, first_steps) for n in names for s in args.seeds]
    t0 = time.monotonic()
    outcomes = map_logs(measure, jobs, jobs=args.jobs, label="bench_edge")
    print(f"{len(args.seeds)} seeds per scenario (seeds {seeds_text(args.seeds)}), variant {args.variant}, "
          f"{len(jobs)} runs in {time.monotonic() - t0:.0f} s\n")  # fmt: skip
    cols = ["best", "among", "visible", "margin", "tracked", "init ok", "still pooled"]
    pooled = [f"{k}{m}" for m in pool if m > 1 for k in ("exact", "odom", "plain")]
    print("| scenario | windows | " + " | ".join(cols + pooled) + " |")
    print("|---|" + "---:|" * (1 + len(cols) + len(pooled)))
    for name in names:
        rows = []
        for job, o in zip(jobs, outcomes, strict=True):
            if job.scenario != name:
                continue
            if not o.ok:
                print(f"failed {name} seed {job.seed}: {o.error}", file=sys.stderr)
                continue
            rows.append(o.value)
        if not rows:
            continue
        cells = [f"{np.mean([r[c] for r in rows]):.3f}" for c in cols + pooled]
        print(f"| {name} | {sum(r['windows'] for r in rows)} | " + " | ".join(cells) + " |")
    print("\n| scenario | front end ([tdoa] on the default) | best | among |\n|---|---|---:|---:|")
    for name in names:
        rows = [o.value for job, o in zip(jobs, outcomes, strict=True) if job.scenario == name and o.ok]
        for text in front_ends:
            b, a = (np.mean([r[f"fe {text}"][i] for r in rows]) for i in (0, 1))
            print(f"| {name} | {text or 'default (recomputed)'} | {b:.3f} | {a:.3f} |")
    print("\n| scenario | first step ([init_cluster] on the default) | within 2 samples |\n|---|---|---:|")
    for name in names:
        rows = [o.value for job, o in zip(jobs, outcomes, strict=True) if job.scenario == name and o.ok]
        for text in first_steps:
            print(f"| {name} | {text or 'default (recomputed)'} | {np.mean([r[f'fs {text}'] for r in rows]):.3f} |")


if __name__ == "__main__":
    main()
