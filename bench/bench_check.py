"""Bench: `soundservo check`'s sound-card verdicts on a good rig and on each fault it must find.

Each seed draws a room (4-8 x 3.5-7 x 2.5-3.2 m, RT60 0.3-0.9 s, sensor SNR 10-30 dB, the robot's fan
and a ventilation noise), a rig (d 0.15-0.40 m, D_x 0-0.2 m, the microphones 0.3-1.0 m above the
floor) and what the user does when the check says NOW, 0.3-1 s late: claps (every 0.4-0.8 s), speaks
(a LibriSpeech reading) or lets a loudspeaker play white noise (which then plays from the start, the
quiet phase included, as in data/scenarios/rig-*.toml), 0.7-1.5 m from the axle, 40-140 deg to the
robot's left, at a clap's or a mouth's or the microphones' height. The check's audio (3 s quiet, 4 s
prompt, its defaults) is rendered once by the simulator's `Renderer` with the robot still; the card's
gain puts the prompt's peak at -25 to -3 dBFS. Then the faults, as `RigSpec` (the sim's [rig]) makes
them, on that audio: the pair swapped; one channel dead (the card's own noise, 1 LSB RMS); one
channel's gain so high that its prompt peaks 6-20 dB above full scale.

Each rig runs through `CheckStage` as `soundservo check LOG` does. Right: the good rig has no failing
line; the swapped one fails "channels: order"; the dead one fails that channel's "signal"; the
clipping one fails that channel's "clipping". Anything else is wrong.

Tuning seeds 0-119; report seeds 3000-3119, never looked at before the report.

Run: python -m bench.bench_check [--seeds 3000-3119] [--jobs 2]
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfilt

from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.sim.acoustics import Emitter, Renderer, RoomModel
from soundservo.sim.scenario import RigSpec
from soundservo.sim.signals import LoopedSignal, fan_noise, file_signal, ventilation_noise, white_noise
from soundservo.stages.capture import CaptureConfig, CaptureStage
from soundservo.stages.check import CheckPlan, CheckStage

ROOT = Path(__file__).resolve().parents[1]
SPEECH = ROOT / "data" / "speech" / "librispeech_198-209-0000.ogg"
RATE, BLOCK, C = 48000, 2400, 343.0
PLAN = CheckPlan()
TAIL = 2.0  # s of silence after the prompt in the source's loop: the room before t = 0 is quiet
RIGS = ("good", "swapped", "dead", "clipping")
PROMPTS = ("clap", "speech", "loudspeaker")


def draw(seed: int) -> dict:
    """One seed's room, rig and prompt (SI units, angles in rad), from default_rng([seed, 33])."""
    rng = np.random.default_rng([seed, 33])
    size = (rng.uniform(4, 8), rng.uniform(3.5, 7), rng.uniform(2.5, 3.2))
    robot = (rng.uniform(1.6, size[0] - 1.6), rng.uniform(1.6, size[1] - 1.6), rng.uniform(-math.pi, math.pi))
    prompt = PROMPTS[int(rng.integers(0, len(PROMPTS)))]
    mic_height = rng.uniform(0.3, 1.0)
    height = {"clap": rng.uniform(0.8, 1.5), "speech": rng.uniform(1.1, 1.7), "loudspeaker": mic_height}[prompt]
    for _ in range(100):
        dist, bearing = rng.uniform(0.7, 1.5), math.radians(rng.uniform(40, 140))
        sx = robot[0] + dist * math.cos(robot[2] + bearing)
        sy = robot[1] + dist * math.sin(robot[2] + bearing)
        if 0.3 < sx < size[0] - 0.3 and 0.3 < sy < size[1] - 0.3:
            break
    return {
        "seed": seed, "size": size, "rt60": rng.uniform(0.3, 0.9), "snr_db": rng.uniform(10, 30), "robot": robot,
        "d": rng.uniform(0.15, 0.40), "d_x": rng.uniform(0.0, 0.2), "mic_height": mic_height, "prompt": prompt,
        "source": (sx, sy), "height": height, "distance": dist, "bearing": bearing,
        "late": rng.uniform(0.3, 1.0), "peak_dbfs": rng.uniform(-25, -3), "channel": int(rng.integers(0, 2)),
        "over_db": rng.uniform(6, 20),
    }  # fmt: skip


def _claps(rng: np.random.Generator, n: int) -> np.ndarray:
    """Hand claps: 5 ms-decaying noise bursts band-passed to 0.5-6 kHz, every 0.4-0.8 s."""
    out = np.zeros(n)
    sos = butter(2, [500, 6000], btype="band", fs=RATE, output="sos")
    k = 0
    m = round(0.05 * RATE)
    while k + m < n:
        burst = rng.standard_normal(m) * np.exp(-np.arange(m) / (0.005 * RATE))
        out[k : k + m] += sosfilt(sos, burst)
        k += round(rng.uniform(0.4, 0.8) * RATE)
    return out


def prompt_signal(run: dict) -> LoopedSignal:
    """What the user's source emits: silence, then the prompt from `late` s into it (unit power while on);
    a loudspeaker plays throughout."""
    rng = np.random.default_rng([run["seed"], 34])
    total = round((PLAN.quiet + PLAN.prompt + TAIL) * RATE)
    if run["prompt"] == "loudspeaker":
        return LoopedSignal(white_noise(RATE, run["seed"]).samples(0, total), RATE, "white")
    start = round((PLAN.quiet + run["late"]) * RATE)
    n = round((PLAN.quiet + PLAN.prompt) * RATE) - start
    if run["prompt"] == "clap":
        on = _claps(rng, n)
    else:
        speech = file_signal(SPEECH, RATE)
        on = speech.samples(int(rng.integers(0, len(speech.period))), n)
    x = np.zeros(total)
    x[start : start + n] = on / math.sqrt(float(np.mean(on**2)))
    return LoopedSignal(x, RATE, run["prompt"])


def render(run: dict) -> np.ndarray:
    """The check's audio (n, 2) float, full scale 1, the robot still; the card's gain not yet applied."""
    seed = run["seed"]
    room = RoomModel(tuple(run["size"]), run["rt60"], run["snr_db"])
    source = Emitter(prompt_signal(run), 0.0, run["height"])
    noises = [
        Emitter(fan_noise(RATE, seed + 1), -22.0, run["mic_height"] - 0.2, (-0.1, 0.0), True, False),
        Emitter(ventilation_noise(RATE, seed + 2), -10.0, run["size"][2] - 0.3,
                (run["size"][0] - 0.4, run["size"][1] - 0.4), False, False),
    ]  # fmt: skip
    r = Renderer(room, [source], noises, d_x=run["d_x"], d=run["d"], mic_height=run["mic_height"], rate=RATE,
                 seed=seed)  # fmt: skip
    n = round((PLAN.quiet + PLAN.prompt) * RATE) + BLOCK
    src = np.array([run["source"]])
    return np.concatenate([r.render(k, BLOCK, run["robot"], src) for k in range(0, n, BLOCK)])


def rig_spec(run: dict, rig: str, y: np.ndarray) -> RigSpec:
    """The fault `rig` on this run's audio `y`: the gains put the prompt's peak where the run says."""
    prompt = y[round(PLAN.quiet * RATE) : round((PLAN.quiet + PLAN.prompt) * RATE)]
    peak = 20 * math.log10(float(np.max(np.abs(prompt))))
    gain = [run["peak_dbfs"] - peak] * 2
    if rig == "clipping":
        gain[run["channel"]] = run["over_db"] - peak
    return RigSpec(swapped=rig == "swapped", dead=run["channel"] if rig == "dead" else None,
                   gain_db=(gain[0], gain[1]))  # fmt: skip


def check(y: np.ndarray, a: float) -> list:
    """`CheckStage`'s sound verdicts on the card's float audio `y` (n, 2), as `check LOG` runs them."""
    stage = CheckStage(PLAN, a=a, c=C)
    capture = CaptureStage(RATE, 2, CaptureConfig())
    for k in range(0, len(y), BLOCK):
        for msg in capture.push(y[k : k + BLOCK]):
            stage.process(msg)
    return stage.verdicts()


def expected(run: dict, rig: str) -> str | None:
    """The line that must fail (None: none may)."""
    name = ["left (0)", "right (1)"][run["channel"]]
    return {"good": None, "swapped": "channels: order", "dead": f"{name}: signal",
            "clipping": f"{name}: clipping"}[rig]  # fmt: skip


def _one(seed: int) -> dict:
    run = draw(seed)
    y = render(run)
    out = {"run": run}
    for rig in RIGS:
        spec = rig_spec(run, rig, y)
        verdicts = check(spec.apply(y, 0, seed), run["d"] / C)
        failed = [v.item for v in verdicts if v.status == "fail"]
        want = expected(run, rig)
        right = (not failed) if want is None else want in failed
        out[rig] = {"right": right, "failed": failed, "warned": [v.item for v in verdicts if v.status == "warning"],
                    "lines": {v.item: v.value for v in verdicts}}  # fmt: skip
    return out


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    add_seeds(ap, "3000-3119", "tuning 0-119, report 3000-3119")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--verbose", action="store_true", help="print every run's failing and warning lines")
    args = ap.parse_args()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(_one, args.seeds))
    print(f"seeds {seeds_text(args.seeds)}")
    print(f"{'prompt':>12} {'runs':>5} " + " ".join(f"{rig:>9}" for rig in RIGS))
    for prompt in (*PROMPTS, "all"):
        rs = [o for o in results if prompt in ("all", o["run"]["prompt"])]
        cells = " ".join(f"{sum(o[rig]['right'] for o in rs):>4d}/{len(rs):<4d}" for rig in RIGS)
        print(f"{prompt:>12} {len(rs):5d} {cells}")
    warned = sum(bool(o["good"]["warned"]) for o in results)
    print(f"good rigs with a warning: {warned}/{len(results)}")
    for o in results:
        r = o["run"]
        for rig in RIGS:
            if args.verbose or not o[rig]["right"]:
                lines = o[rig]["lines"]
                print(f"{'WRONG' if not o[rig]['right'] else 'ok':5} seed {r['seed']} {rig} ({r['prompt']}, rt60 "
                      f"{r['rt60']:.2f}, snr {r['snr_db']:.0f}, d {r['d']:.2f}, {r['distance']:.1f} m at "
                      f"{math.degrees(r['bearing']):.0f} deg): fail {o[rig]['failed']} warn {o[rig]['warned']}; "
                      f"order: {lines.get('channels: order')}")  # fmt: skip


if __name__ == "__main__":
    main()
