"""Generated rooms with exact truth for the first-step, turn and tracker benchmarks.

Every room is drawn from `numpy.random.default_rng([seed, 11])`, so a seed names one room; the audio
is rendered by the simulator's `Renderer` (image sources up to 50 ms, a diffuse statistical tail,
sensor noise, the paper-b robot fan and a ventilation noise) with the robot still, at 16 kHz, and
cached (bench/cache.py: folder SIM_AUDIO, and ISM_AUDIO for the pyroomacoustics renders), named by
the room, the render's parameters and what renders it (this module, the simulator's modules, the
recordings): the peaks of any TDOA settings are then computed from the cached audio.

Two kinds of rooms:
    still(seed): two still sources, real speech (one of three speakers' recordings, random start) and
        the paper's noise bursts (25 ms on / 25 ms off) 3 to 9 dB below it, each 1 to 3 m from the
        microphones, TDOAs at least 4 samples apart; room 5-9 x 4-7 x 2.6-3.4 m, RT60 0.3-0.9 s, SNR
        10-25 dB.
    arc(seed, rt60): one speech source (optionally the bursts too, still) moving on an arc around the
        still robot: 1 s still, then 4-20 deg/s over 40-100 deg of arc, radius 1-2.5 m.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.signal import fftconvolve

from bench.cache import SIMULATOR, cache_dir, cached_array, digest, module_files
from soundservo.log.records import TdoaPeaks
from soundservo.sim.acoustics import Emitter, Renderer, RoomModel
from soundservo.sim.geometry import exact_tdoa, mic_positions, robot_to_room
from soundservo.sim.signals import LoopedSignal, fan_noise, file_signal, noise_bursts, ventilation_noise
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

ROOT = Path(__file__).resolve().parents[1]
SIM_AUDIO = "rooms-sim-16k"  # cache folder: the simulator's renders (still, arc and turning rooms)
ISM_AUDIO = "rooms-ism-16k"  # cache folder: pyroomacoustics' image-source renders of the still rooms
RATE = 16000
SAMPLE = 1.0 / RATE
D, D_X, MIC_HEIGHT, C = 0.31, 0.1, 0.8, 343.0
SPEECH = [
    ROOT / "data" / "speech" / "librispeech_198-209-0000.ogg",
    ROOT / "data" / "speech" / "cmu_arctic_us_axb_a0004.wav",
    ROOT / "data" / "speech" / "cmu_arctic_us_axb_a0006.wav",
]
BLOCK = 0.05  # s of audio rendered per geometry (a moving source is held over a block)
MADE_BY = (__file__, *module_files(*SIMULATOR), *SPEECH)  # the code and recordings, in every audio's name


@dataclass(frozen=True)
class Room:
    """One generated room: geometry, levels, and what the sources do (SI units, angles in deg)."""

    seed: int
    size: tuple[float, float, float]
    rt60: float
    snr_db: float
    robot: tuple[float, float, float]  # drive axle x, y (m), heading (rad)
    speech: int  # index into SPEECH
    speech_start: float  # s into the recording (the loop is rolled)
    bursts_db: float | None  # level of the burst source re the speech, None: no burst source
    speech_path: tuple[tuple[float, float], ...]  # speech position per block (m, room)
    bursts_xy: tuple[float, float] | None
    seconds: float
    heights: tuple[float, float]  # speech, bursts (m)
    speaks: bool = True  # False: the speech is silent (the bursts alone, the same levels and noises)

    def key(self) -> str:
        """The room's name in the cache: its fields and MADE_BY (the code and the recordings)."""
        return digest(asdict(self), files=MADE_BY)


def _mid(robot: tuple[float, float, float]) -> np.ndarray:
    x, y, th = robot
    return np.array([x + D_X * math.cos(th), y + D_X * math.sin(th)])


def _at(robot: tuple[float, float, float], bearing_deg: float, r: float) -> np.ndarray:
    """Room (x, y) at bearing (deg, CCW from the heading) and range r (m) from the microphone midpoint."""
    b = robot[2] + math.radians(bearing_deg)
    return _mid(robot) + r * np.array([math.cos(b), math.sin(b)])


def _inside(p: np.ndarray, size: tuple[float, ...], margin: float = 0.3) -> bool:
    return bool(margin <= p[0] <= size[0] - margin and margin <= p[1] <= size[1] - margin)


def _base(rng: np.random.Generator, rt60: tuple[float, float]) -> tuple:
    size = (float(rng.uniform(5, 9)), float(rng.uniform(4, 7)), float(rng.uniform(2.6, 3.4)))
    robot = (float(rng.uniform(1.0, size[0] - 1.0)), float(rng.uniform(1.0, size[1] - 1.0)),
             float(rng.uniform(-math.pi, math.pi)))  # fmt: skip
    return size, float(rng.uniform(*rt60)), float(rng.uniform(10, 25)), robot


def truth(room: Room) -> np.ndarray:
    """Exact TDOA (s) per block: (blocks, 2) speech then bursts (NaN without bursts)."""
    dz = np.array(room.heights) - MIC_HEIGHT
    sp = exact_tdoa(room.robot, np.array(room.speech_path), D_X, D, C, dz=dz[0])
    if room.bursts_xy is None:
        bu = np.full(sp.size, np.nan)
    else:
        bu = np.full(sp.size, float(exact_tdoa(room.robot, np.array(room.bursts_xy), D_X, D, C, dz=dz[1])))
    return np.column_stack([sp, bu])


def still(seed: int, seconds: float = 6.0) -> Room:
    """A room with two still sources (speech and bursts), see the module docstring."""
    rng = np.random.default_rng([seed, 11])
    while True:
        size, rt60, snr, robot = _base(rng, (0.3, 0.9))
        b1, b2 = rng.uniform(-80, 80, 2)
        r1, r2 = rng.uniform(1.0, 3.0, 2)
        p1, p2 = _at(robot, b1, r1), _at(robot, b2, r2)
        if not (_inside(p1, size) and _inside(p2, size)):
            continue
        room = Room(seed, size, rt60, snr, robot, int(rng.integers(len(SPEECH))), float(rng.uniform(0, 10)),
                    float(rng.uniform(-9, -3)), (tuple(p1),), tuple(p2), seconds,
                    (float(rng.uniform(1.0, 1.7)), float(rng.uniform(1.0, 1.7))))  # fmt: skip
        tau = truth(room)[0]
        if abs(tau[0] - tau[1]) >= 4 * SAMPLE:
            return room


def arc(seed: int, rt60: float | None = 0.58, bursts: bool = False, seconds: float = 8.0) -> Room:
    """A room with a speech source on an arc around the still robot (and still bursts if `bursts`)."""
    rng = np.random.default_rng([seed, 12])
    while True:
        size, rt60_drawn, snr, robot = _base(rng, (0.3, 0.9))
        r = float(rng.uniform(1.0, 2.5))
        speed = float(rng.uniform(4, 20)) * rng.choice([-1, 1])  # deg/s
        span = float(rng.uniform(40, 100))
        start = float(rng.uniform(-80, 80 - span)) if speed > 0 else float(rng.uniform(-80 + span, 80))
        blocks = round(seconds / BLOCK)
        t = np.arange(blocks) * BLOCK + BLOCK / 2
        bearing = start + speed * np.clip(t - 1.0, 0.0, span / abs(speed))
        path = [_at(robot, b, r) for b in bearing]
        if not all(_inside(p, size) for p in path):
            continue
        bxy = None
        if bursts:
            bxy = _at(robot, float(rng.uniform(-80, 80)), float(rng.uniform(1.0, 3.0)))
            if not _inside(bxy, size):
                continue
        room = Room(seed, size, rt60 if rt60 is not None else rt60_drawn, snr, robot,
                    int(rng.integers(len(SPEECH))), float(rng.uniform(0, 10)),
                    float(rng.uniform(-9, -3)) if bursts else None, tuple(tuple(p) for p in path),
                    None if bxy is None else tuple(bxy), seconds,
                    (float(rng.uniform(1.0, 1.7)), float(rng.uniform(1.0, 1.7))))  # fmt: skip
        return room


def _looped(index: int, start_s: float) -> LoopedSignal:
    """SPEECH[index] looped, rolled to start `start_s` seconds in."""
    sig = file_signal(SPEECH[index % len(SPEECH)], RATE)
    shift = round(start_s * RATE) % sig.period.size
    return LoopedSignal(np.roll(sig.period, -shift), RATE, sig.name)


def _speech(room: Room) -> LoopedSignal:
    return _looped(room.speech, room.speech_start)


def render(room: Room) -> np.ndarray:
    """The room's two-channel audio (n, 2) at 16 kHz, cached in SIM_AUDIO."""
    return cached_array(cache_dir(SIM_AUDIO) / f"audio-{room.key()}.npy", lambda: _render(room))


def _render(room: Room) -> np.ndarray:
    r, _, xy = _renderer(room)
    n = round(room.seconds * RATE)
    step = round(BLOCK * RATE)
    out = np.zeros((n, 2))
    if len(room.speech_path) == 1:  # still: one block, one geometry
        out[:] = r.render(0, n, room.robot, np.array([x[0] for x in xy]))
    else:
        for b in range(len(room.speech_path)):
            lo = b * step
            m = min(step, n - lo)
            if m > 0:
                out[lo : lo + m] = r.render(lo, m, room.robot, np.array([x[b] for x in xy]))
    return out.astype(np.float32)


def _renderer(room: Room) -> tuple[Renderer, list[Emitter], list[np.ndarray]]:
    """The room's renderer, its target emitters and their positions per block."""
    sources = [Emitter(_speech(room), 0.0, room.heights[0])] if room.speaks else []
    xy = [np.array(room.speech_path)] if room.speaks else []
    if room.bursts_xy is not None:
        sources.append(Emitter(noise_bursts(RATE, room.seed + 7), room.bursts_db, room.heights[1]))
        xy.append(np.tile(room.bursts_xy, (len(room.speech_path), 1)))
    corner = (room.size[0] - 0.4, 0.4)
    noises = [
        Emitter(fan_noise(RATE, room.seed + 8), -22.0, 0.3, (-0.1, 0.0), True, False),
        Emitter(ventilation_noise(RATE, room.seed + 9), -10.0, room.size[2] - 0.3, corner, False, False),
    ]
    model = RoomModel(room.size, room.rt60, room.snr_db, True)
    return Renderer(model, sources, noises, d_x=D_X, d=D, mic_height=MIC_HEIGHT, rate=RATE, seed=room.seed), sources, xy


def render_turning(room: Room, still_s: float, heading: Callable[[float], float]) -> np.ndarray:
    """A still room (`still`) heard while the robot turns in place: still for `still_s` seconds, then
    each BLOCK rendered with the robot's heading `heading(t)` (rad from its start heading, t in s at the
    block's centre), for room.seconds in all. (n, 2) at 16 kHz, cached in SIM_AUDIO (named by the
    room, still_s and the headings)."""
    n, step = round(room.seconds * RATE), round(BLOCK * RATE)
    first = round(still_s / BLOCK) * step
    starts = list(range(first, n, step))
    turns = [heading((lo + min(step, n - lo) / 2) / RATE) for lo in starts]
    tag = digest(room.key(), first, np.round(turns, 6).tolist())
    return cached_array(cache_dir(SIM_AUDIO) / f"turning-{tag}.npy", lambda: _render_turning(room, first, turns))


def _render_turning(room: Room, first: int, turns: list[float]) -> np.ndarray:
    n, step = round(room.seconds * RATE), round(BLOCK * RATE)
    starts = list(range(first, n, step))
    r, _, xy = _renderer(room)
    x, y, th = room.robot
    out = np.zeros((n, 2))
    out[:first] = r.render(0, first, room.robot, np.array([p[0] for p in xy]))
    for lo, turn in zip(starts, turns, strict=True):
        m = min(step, n - lo)
        out[lo : lo + m] = r.render(lo, m, (x, y, th + turn), np.array([p[0] for p in xy]))
    return out.astype(np.float32)


ISM_TURN_STEP = math.radians(0.5)  # rad, the headings render_ism_turning computes responses at


def _ism_emitters(room: Room) -> list[tuple[LoopedSignal, float, tuple[float, ...] | None, bool]]:
    """render_ism's emitters: (signal, gain dB, room position or None for the robot's fan, target)."""
    out: list[tuple[LoopedSignal, float, tuple[float, ...] | None, bool]] = []
    if room.speaks:
        out.append((_speech(room), 0.0, (*room.speech_path[0], room.heights[0]), True))
    if room.bursts_xy is not None:
        out.append((noise_bursts(RATE, room.seed + 7), room.bursts_db, (*room.bursts_xy, room.heights[1]), True))
    out.append((fan_noise(RATE, room.seed + 8), -22.0, None, False))
    out.append((ventilation_noise(RATE, room.seed + 9), -10.0, (room.size[0] - 0.4, 0.4, room.size[2] - 0.3), False))
    return out


def _ism_responses(room: Room, turns: np.ndarray, max_order: int) -> list[list[np.ndarray]]:
    """pyroomacoustics responses per emitter of `_ism_emitters`, per robot turn (rad): [e][t] (2, L)."""
    import pyroomacoustics as pra

    e_abs, order = pra.inverse_sabine(room.rt60, room.size)
    x, y, th = room.robot
    poses = [(x, y, th + t) for t in turns]
    mics = np.concatenate([mic_positions(p, D_X, D) for p in poses])  # (2 T, 2): left, right per turn

    def shoebox(source: tuple[float, ...], at: np.ndarray) -> list[np.ndarray]:
        r = pra.ShoeBox(list(room.size), fs=RATE, materials=pra.Material(e_abs), max_order=min(order, max_order),
                        air_absorption=True)  # fmt: skip
        r.add_source(list(source))
        r.add_microphone_array(np.column_stack([at, np.full(len(at), MIC_HEIGHT)]).T)
        r.compute_rir()
        n = max(len(h[0]) for h in r.rir)
        return [np.stack([np.pad(r.rir[m][0], (0, n - len(r.rir[m][0]))) for m in (i, i + 1)])
                for i in range(0, len(at), 2)]  # fmt: skip

    out = []
    for _, _, pos, _ in _ism_emitters(room):
        if pos is not None:  # a room-fixed emitter: one image set, every heading's pair as microphones
            out.append(shoebox(pos, mics))
        else:  # the robot's fan turns with it
            out.append([shoebox((*robot_to_room(p, (-0.1, 0.0)), 0.3), mic_positions(p, D_X, D))[0] for p in poses])
    return out


def render_ism_turning(
    room: Room, still_s: float, heading: Callable[[float], float], max_order: int = 40
) -> np.ndarray:
    """`render_ism` of a robot that turns in place as `render_turning` says (still for `still_s` s, then
    `heading(t)` per BLOCK): each output sample is the sum of the emitters' signals through the image-source
    response of its block's heading (rounded to ISM_TURN_STEP); levels, noise and scale as `render_ism`.
    (n, 2) at 16 kHz, cached in ISM_AUDIO."""
    n, step = round(room.seconds * RATE), round(BLOCK * RATE)
    first = round(still_s / BLOCK) * step
    starts = list(range(first, n, step))
    turns = [round(heading((lo + min(step, n - lo) / 2) / RATE) / ISM_TURN_STEP) for lo in starts]
    tag = digest(room.key(), first, max_order, turns)
    path = cache_dir(ISM_AUDIO) / f"ism-turning-{tag}.npy"
    return cached_array(path, lambda: _render_ism_turning(room, first, turns, max_order))


def _render_ism_turning(room: Room, first: int, turns: list[int], max_order: int) -> np.ndarray:
    n, step = round(room.seconds * RATE), round(BLOCK * RATE)
    starts = list(range(first, n, step))
    steps = sorted(set(turns) | {0})
    responses = _ism_responses(room, np.array(steps) * ISM_TURN_STEP, max_order)
    blocks = [(0, first, steps.index(0))] + [
        (lo, min(step, n - lo), steps.index(t)) for lo, t in zip(starts, turns, strict=True)
    ]
    parts = []
    for (sig, gain_db, _, _), hs in zip(_ism_emitters(room), responses, strict=True):
        s = 10 ** (gain_db / 20) * sig.samples(0, n)
        out = np.zeros((n, 2))
        for lo, m, k in blocks:  # y[t] = sum_j h[j] s[t - j] with h the response of t's block
            h, tail = hs[k], hs[k].shape[1] - 1
            seg = np.concatenate([np.zeros(max(0, tail - lo)), s[max(0, lo - tail) : lo + m]])
            out[lo : lo + m] = np.stack([fftconvolve(seg, h[c])[tail : tail + m] for c in range(2)], axis=1)
        parts.append(out)
    return _ism_mix(room, parts, [e[3] for e in _ism_emitters(room)])


def _ism_mix(room: Room, parts: list[np.ndarray], targets: list[bool]) -> np.ndarray:
    """The emitters' parts (n, 2) summed, sensor noise at the room's SNR against the target ones, scaled to
    -30 dBFS of the targets (float32)."""
    target = sum(p for p, t in zip(parts, targets, strict=True) if t)
    ref = float(np.mean(target**2))
    rng = np.random.default_rng([room.seed, 13])
    out = sum(parts) + np.sqrt(ref * 10 ** (-room.snr_db / 10)) * rng.standard_normal(parts[0].shape)
    return (out * 0.0316 / np.sqrt(ref)).astype(np.float32)


def peaks_of(room: Room, tdoa: TdoaConfig) -> list[TdoaPeaks]:
    """The TDOA stage's peaks of the room's audio (int16-quantised as captured; streaming = batch)."""
    audio = np.round(np.clip(render(room).astype(np.float64), -1, 1) * 32767) / 32768
    return tdoa_of_signal(audio, RATE, tdoa)


def window_truth(peaks: list[TdoaPeaks], room: Room, tdoa: TdoaConfig) -> np.ndarray:
    """Truth (windows, 2) of each window: the block holding the window's centre."""
    tr = truth(room)
    length = tdoa.frames * tdoa.frame_length
    centre = np.array([p.stamp for p in peaks]) * 1e-9 - length / 2
    return tr[np.clip((centre / BLOCK).astype(int), 0, len(tr) - 1)]


def second_talker(room: Room) -> LoopedSignal:
    """Another speaker's recording than the room's speech (the next of SPEECH), 2.5 s further in."""
    return _looped(room.speech + 1, room.speech_start + 2.5)


def render_ism(room: Room, max_order: int = 40, talker: bool = False) -> np.ndarray:
    """The same still room heard through pyroomacoustics' image-source model instead of the simulator's
    renderer: every emitter (speech, bursts, the robot's fan, the ventilation) its own full response (no
    shared statistical tail), image order capped at `max_order` (so the measured decay is shorter than
    the drawn RT60 in the largest, most reverberant rooms), the same levels, sensor noise at the room's
    SNR against the target sources, -30 dBFS; `speaks=False` leaves the speech out. With `talker`, the
    burst source plays a second speaker's speech (`second_talker`) 3 dB louder than the bursts would
    (0-6 dB below the first voice). (n, 2) at 16 kHz, cached in ISM_AUDIO."""
    path = cache_dir(ISM_AUDIO) / f"ism-{max_order}{'-talker' if talker else ''}-{room.key()}.npy"
    return cached_array(path, lambda: _render_ism(room, max_order, talker))


def _render_ism(room: Room, max_order: int, talker: bool) -> np.ndarray:
    import pyroomacoustics as pra

    n = round(room.seconds * RATE)
    emitters = [(_speech(room), 0.0, (*room.speech_path[0], room.heights[0]), True)] if room.speaks else []
    if room.bursts_xy is not None:
        where = (*room.bursts_xy, room.heights[1])
        if talker:
            emitters.append((second_talker(room), room.bursts_db + 3.0, where, True))
        else:
            emitters.append((noise_bursts(RATE, room.seed + 7), room.bursts_db, where, True))
    fan = robot_to_room(room.robot, (-0.1, 0.0))
    emitters.append((fan_noise(RATE, room.seed + 8), -22.0, (fan[0], fan[1], 0.3), False))
    emitters.append(
        (ventilation_noise(RATE, room.seed + 9), -10.0, (room.size[0] - 0.4, 0.4, room.size[2] - 0.3), False)
    )
    e_abs, order = pra.inverse_sabine(room.rt60, room.size)
    mics = np.column_stack([mic_positions(room.robot, D_X, D), np.full(2, MIC_HEIGHT)]).T  # (3, 2) left, right
    parts = []
    for sig, gain_db, pos, _ in emitters:
        r = pra.ShoeBox(list(room.size), fs=RATE, materials=pra.Material(e_abs), max_order=min(order, max_order),
                        air_absorption=True)  # fmt: skip
        r.add_source(list(pos))
        r.add_microphone_array(mics)
        r.compute_rir()
        s = 10 ** (gain_db / 20) * sig.samples(0, n)
        parts.append(np.stack([fftconvolve(s, r.rir[m][0])[:n] for m in range(2)], axis=1))
    return _ism_mix(room, parts, [e[3] for e in emitters])
