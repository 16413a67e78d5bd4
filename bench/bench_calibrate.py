"""Bench: `soundservo calibrate`'s fit of d, the channel order and D_x from a turn in place.

Each run draws a room (5-8 x 4-7 x 2.7-3.2 m, RT60 given, SNR 15-25 dB, the robot's fan and a
ventilation noise as in data/scenarios/paper-a.toml), a rig (d given, D_x uniform in 0-0.2 m, the
channels swapped in every other run) and a steady source (real speech or white noise, 1-2.5 m from
the axle, within 45 deg of straight ahead, at the microphones' height). The robot's turn is closed
offline: `CalibrateStage` commands it, a unicycle with the Pioneer's acceleration (100 deg/s^2) turns,
the room's audio is rendered by the simulator's `Renderer` block by block (53 ms) at the heading of
each block, and the stage gets the odometry as the ARCOS driver gives it (heading in 4096 units per
turn, one block late). The live path (the sim's served world, the driver, pipes) is tested in
tests/cli/test_rig_cli.py; it runs in real time, too slow for hundreds of runs.

Each run is fitted twice from the same audio: without the source's distance (d and the channel order)
and with it (`--source-distance`: D_x too). A run is right when |d - d_true| <= 1 % of d_true and the
channel order is right, refused when the stage refuses (no rig file written), wrong otherwise (a wrong
rig file: worse than a refusal). D_x is scored (within 2 cm) on the runs where it says it estimated it.

Tuning seeds 0-15 (noise) and 0-9 (speech): the thresholds of soundservo.stages.calibrate were chosen on
them. Report seeds 2000-2007, never looked at before the report (the earlier report seeds 1000-1011
were used while tuning).

Run: python -m bench.bench_calibrate [--seeds 2000-2007] [--d 0.15 0.25 0.40] [--rt60 0.3 0.6 0.9]
     [--distance] [--jobs 2]
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.log.records import Odometry
from soundservo.sim.acoustics import Emitter, Renderer, RoomModel
from soundservo.sim.signals import fan_noise, file_signal, ventilation_noise, white_noise
from soundservo.stages.calibrate import CalibrateStage, CalibrationRefused, TurnPlan
from soundservo.stages.capture import CaptureConfig, CaptureStage

ROOT = Path(__file__).resolve().parents[1]
SPEECH = ROOT / "data" / "speech" / "librispeech_198-209-0000.ogg"
RATE, BLOCK = 48000, 2560
MIC_HEIGHT, C = 0.8, 343.0
ACCEL = math.radians(100)  # rad/s^2, the P3-DX firmware default
ARCOS_UNIT = 2 * math.pi / 4096  # rad: the heading's resolution in a SIP


def draw(seed: int, d: float, rt60: float) -> dict:
    """One run's room, rig and source (SI units), from default_rng([seed, 32])."""
    rng = np.random.default_rng([seed, 32, round(d * 1000), round(rt60 * 100)])
    size = (rng.uniform(5, 8), rng.uniform(4, 7), rng.uniform(2.7, 3.2))
    robot = (rng.uniform(1.5, size[0] - 1.5), rng.uniform(1.5, size[1] - 1.5), rng.uniform(-math.pi, math.pi))
    for _ in range(100):
        dist, bearing = rng.uniform(1.0, 2.5), rng.uniform(-math.pi / 4, math.pi / 4)
        sx = robot[0] + dist * math.cos(robot[2] + bearing)
        sy = robot[1] + dist * math.sin(robot[2] + bearing)
        if 0.5 < sx < size[0] - 0.5 and 0.5 < sy < size[1] - 0.5:
            break
    return {
        "seed": seed, "d": d, "rt60": rt60, "size": size, "snr_db": rng.uniform(15, 25), "robot": robot,
        "source": (sx, sy), "distance": dist, "bearing": bearing, "d_x": rng.uniform(0.0, 0.2),
        "swapped": bool(seed % 2), "speech": bool(rng.integers(0, 3) > 0),
    }  # fmt: skip


def renderer(run: dict) -> Renderer:
    room = RoomModel(tuple(run["size"]), run["rt60"], run["snr_db"])
    seed = run["seed"]
    signal = file_signal(SPEECH, RATE) if run["speech"] else white_noise(RATE, seed)
    source = Emitter(signal, 0.0, MIC_HEIGHT)
    x, y, _ = run["robot"]
    noises = [
        Emitter(fan_noise(RATE, seed + 1), -22.0, 0.3, (-0.1, 0.0), True, False),
        Emitter(ventilation_noise(RATE, seed + 2), -10.0, 2.5, (run["size"][0] - 0.4, run["size"][1] - 0.4), False,
                False),
    ]  # fmt: skip
    del x, y
    return Renderer(room, [source], noises, d_x=run["d_x"], d=run["d"], mic_height=MIC_HEIGHT, rate=RATE, seed=seed)


def simulate(run: dict, *, turn_rate: float = 20.0) -> dict:
    """Close the turn offline (see the module docstring); the outcome without ("far") and with ("near")
    the source's distance."""
    r = renderer(run)
    stage = CalibrateStage(TurnPlan(rate=math.radians(turn_rate)), c=C)
    capture = CaptureStage(RATE, 2, CaptureConfig())
    x, y, th0 = run["robot"]
    theta, omega, target = 0.0, 0.0, 0.0
    odom_lag = theta
    dt = BLOCK / RATE
    src = np.array([run["source"]])
    try:
        for k in range(int(120 / dt)):
            y_block = r.render(k * BLOCK, BLOCK, (x, y, th0 + theta + 0.5 * omega * dt), src)
            if run["swapped"]:
                y_block = y_block[:, ::-1]
            t_ns = ((k + 1) * BLOCK * 1_000_000_000) // RATE
            for msg in capture.push(y_block):
                for out in stage.process(msg):
                    if out.topic == "/cmd_vel":
                        target = out.record.omega
            # the unicycle: omega ramps to the target at ACCEL
            step = max(-ACCEL * dt, min(ACCEL * dt, target - omega))
            theta += (omega + 0.5 * step) * dt
            omega += step
            stage.odometry(Odometry(t_ns, 0.0, 0.0, round(odom_lag / ARCOS_UNIT) * ARCOS_UNIT), t_ns)
            odom_lag = theta
            if stage.done:
                break
    except CalibrationRefused as err:
        return {"run": run, "far": _refused(err), "near": _refused(err)}
    far = _score(stage, run)
    stage.distance = run["distance"]
    return {"run": run, "far": far, "near": _score(stage, run)}


def _refused(err: Exception) -> dict:
    return {"verdict": "refused", "refused": str(err)}


def _score(stage: CalibrateStage, run: dict) -> dict:
    """Fit the stage's turn; right / refused / wrong, d's error, D_x."""
    try:
        fit = stage.fit()
    except CalibrationRefused as err:
        return _refused(err)
    err = fit.d / run["d"] - 1
    right = abs(err) <= 0.01 and fit.swapped == run["swapped"]
    return {"verdict": "right" if right else "wrong", "refused": None, "d_err": err, "d_x": fit.d_x,
            "d_x_sigma": fit.d_x_sigma, "order": fit.swapped == run["swapped"], "residual": fit.residual}  # fmt: skip


def _one(args: tuple[int, float, float, str]) -> dict:
    seed, d, rt60, signal = args
    run = draw(seed, d, rt60)
    if signal != "mixed":
        run["speech"] = signal == "speech"
    return simulate(run)


def _row(d: float, rt: float, rs: list[dict]) -> str:
    far, near = [o["far"] for o in rs], [o["near"] for o in rs]
    n = {v: sum(o["verdict"] == v for o in far) for v in ("right", "refused", "wrong")}
    errs = np.abs([o["d_err"] for o in far if o["refused"] is None]) * 100
    med = f"{np.median(errs):9.2f}%" if errs.size else f"{'-':>10}"
    dx = [(o, r["run"]) for o, r in zip(near, rs, strict=True) if o.get("d_x") is not None]
    dx_ok = sum(abs(o["d_x"] - run["d_x"]) <= 0.02 for o, run in dx)
    wrong_near = sum(o["verdict"] == "wrong" for o in near)
    return (f"{d:6.2f} {rt:5.2f} {len(rs):5d} {n['right']:6d} {n['refused']:8d} {n['wrong']:6d} {med} "
            f"{len(dx):8d} {dx_ok:8d} {wrong_near:11d}")  # fmt: skip


def main() -> None:
    ap = BenchParser(description=__doc__.splitlines()[0])
    add_seeds(ap, "2000-2007", "tuning 0-15, report 2000-2007")
    ap.add_argument("--d", type=float, nargs="+", default=[0.15, 0.25, 0.40])
    ap.add_argument("--rt60", type=float, nargs="+", default=[0.3, 0.6, 0.9])
    ap.add_argument(
        "--signal",
        choices=["mixed", "speech", "noise"],
        default="noise",
        help="the loudspeaker's signal: always noise, always speech, or speech in 2 of 3 runs (mixed)",
    )
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--verbose", action="store_true", help="print every run's D_x, not only the misses")
    args = ap.parse_args()
    seeds = args.seeds
    cases = [(s, d, rt, args.signal) for d in args.d for rt in args.rt60 for s in seeds]
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(_one, cases))
    print(f"seeds {seeds_text(seeds)}, signal {args.signal}")
    print(f"{'d (m)':>6} {'RT60':>5} {'runs':>5} {'right':>6} {'refused':>8} {'wrong':>6} {'|d err| med':>10} "
          f"{'D_x est':>8} {'D_x 2cm':>8} {'wrong (l)':>11}")  # fmt: skip
    for d in args.d:
        for rt in args.rt60:
            print(_row(d, rt, [o for (_, dd, r, _), o in zip(cases, results, strict=True) if dd == d and r == rt]))
    for key, label in (("far", "distance unknown"), ("near", "distance given")):
        n = {v: sum(o[key]["verdict"] == v for o in results) for v in ("right", "refused", "wrong")}
        print(f"all, {label}: {n['right']}/{len(results)} right ({n['right'] / len(results):.1%}), "
              f"{n['refused']} refused, {n['wrong']} wrong")  # fmt: skip
    for o in results:
        near, r = o["near"], o["run"]
        if near.get("d_x") is not None and (args.verbose or abs(near["d_x"] - r["d_x"]) > 0.02):
            print(f"D_x seed {r['seed']} d {r['d']} rt60 {r['rt60']}: {near['d_x']:.3f} +- {near['d_x_sigma']:.3f} m "
                  f"for {r['d_x']:.3f} (d error {near['d_err']:+.2%}, "
                  f"residual {near['residual'] * 1e6:.1f} us)")  # fmt: skip
        if near.get("refused") is None and near.get("d_x") is None and args.verbose:
            print(f"D_x seed {r['seed']} d {r['d']} rt60 {r['rt60']}: not claimed (residual "
                  f"{near['residual'] * 1e6:.1f} us)")  # fmt: skip
        if o["far"]["refused"] is not None:
            print(f"refused seed {r['seed']} d {r['d']} rt60 {r['rt60']}: {o['far']['refused']}")


if __name__ == "__main__":
    main()
