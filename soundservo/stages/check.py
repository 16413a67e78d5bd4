"""The rig's pre-flight check: the sound card, the channel order and the robot's response (docs/design.md, "The rig").

`CheckStage` listens to `/audio` on a timeline of its own clock (the audio's): `quiet` s of background
(noise floor, DC, the pair's coherence), then `prompt` s during which the user claps (or speaks) on the
robot's LEFT side (tau = t_right - t_left > 0 expected), then, when asked, a countdown and a small turn
and move of the robot, whose odometry it compares with what it commanded. `verdicts()` gives one line
per finding: ok, warning or fail, with the fix in words. Pure: the caller prints the prompts
(`announcements`), sends the `/cmd_vel` it returns and gives back the odometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.signal import coherence

from soundservo.errors import BadInput
from soundservo.log.records import Audio, CmdVel, Message, Odometry
from soundservo.log.topics import AUDIO, CMD_VEL, ODOM, TF
from soundservo.stages._pair import densest, frames_of, pair_tdoa

__all__ = ["CheckPlan", "CheckStage", "Verdict", "onsets", "robot_verdicts", "sound_verdicts"]

_NS = 1_000_000_000
FULL_SCALE = 32768.0
CLIP_FAIL = 1e-3  # share of samples at full scale above which a channel clips (a warning below, if any)
CLIP_EVENTS = 3  # ... or this many frames clipped (a flat top: 2 samples in a row at full scale): every clap
# or word clips, however short (one knock on the robot clips once)
DEAD_DBFS = -80.0  # a channel quieter than this over the whole check carries nothing (1 LSB RMS: -90)
DEAD_GAP_DB = 30.0  # ... or this far below the other channel
DC_WARN = 0.01  # |mean| as a share of full scale
NOISY_DBFS = -30.0  # a background noise floor above this leaves little room for the sources
QUIET_DBFS = -60.0  # a prompt phase quieter than this: the gain is too low
IDENTICAL = 0.999  # correlation of the two channels above which they carry one signal
COHERENCE_BAND = (100.0, 1000.0)  # Hz: where two microphones in one room hear the same diffuse sound
COHERENCE_WARN = 0.1
AGREE_MIN = 0.3  # share of the prompt's loud windows that must agree on one TDOA: a sound both ears heard
SIDE_MIN = 0.2  # |tau| / A below which the prompt's sound came from ahead or behind, not the side
MAX_SPACING = 1.0  # m: lags searched for the prompt's TDOA
ONSET_FRAME = 0.005  # s: the frames in which a clap's or a word's start is looked for
ONSET_JUMP_DB = 12.0  # dB above the background before it: an onset (a clap rises 20-40 dB within a frame)
ONSET_BACKGROUND = 0.15  # s of frames before an onset whose median is its background
ONSET_GAP = 0.15  # s: one onset per clap (its echoes and flutter are not new onsets)
ONSET_WINDOW = 0.0107  # s of audio per onset's TDOA: the direct sound and the floor's, little of the room
ONSETS_MIN = 3  # onsets needed before they are believed over the loud windows
_FRAME = 0.02  # s: frames of the level statistics

Status = Literal["ok", "warning", "fail"]


@dataclass(frozen=True)
class Verdict:
    """One line of the check: what, its verdict, the value measured, and the fix (empty when ok)."""

    item: str
    status: Status
    value: str
    fix: str = ""


@dataclass(frozen=True)
class CheckPlan:
    """The check's timeline (s) and its small motions (only with `move`; rad, m, rad/s, m/s)."""

    quiet: float = 3.0
    prompt: float = 4.0
    move: bool = False
    countdown: float = 3.0
    turn: float = math.radians(20)
    turn_rate: float = math.radians(15)
    distance: float = 0.1
    speed: float = 0.05
    hold: float = 1.0

    def motions(self) -> list[tuple[str, float, float, float]]:
        """(name, start s, end s, (u, omega)) of the motion phases after the prompt."""
        if not self.move:
            return []
        t = self.quiet + self.prompt + self.countdown
        turn_end = t + self.turn / self.turn_rate
        move_start = turn_end + self.hold
        move_end = move_start + self.distance / self.speed
        return [("turn", t, turn_end, 0.0, self.turn_rate), ("move", move_start, move_end, self.speed, 0.0)]  # type: ignore[list-item]

    @property
    def end(self) -> float:
        """s after the start when the check is over."""
        motions = self.motions()
        return (motions[-1][2] + self.hold) if motions else self.quiet + self.prompt


# ----------------------------------------------------------------------------------------- the sound


def _dbfs(x: np.ndarray) -> float:
    rms = float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) if x.size else 0.0
    return 20 * math.log10(max(rms, 1e-12))


def _frame_dbfs(x: np.ndarray, n: int) -> np.ndarray:
    k = len(x) // n
    if k == 0:
        return np.array([_dbfs(x)])
    f = x[: k * n].reshape(k, n).astype(np.float64)
    return 20 * np.log10(np.maximum(np.sqrt(np.mean(f**2, axis=1)), 1e-12))


def _clipping(x: np.ndarray, rate: int) -> tuple[float, bool]:
    """(share of the int16 samples `x` at full scale, whether the channel clips: that share above
    CLIP_FAIL, or CLIP_EVENTS frames with a flat top, two samples in a row at full scale)."""
    full = (x >= 32767) | (x <= -32768)
    if not full.size:
        return 0.0, False
    flat = np.zeros(len(full), dtype=bool)
    flat[1:] = full[1:] & full[:-1]
    n = max(1, round(_FRAME * rate))
    k = len(flat) // n
    events = int(np.count_nonzero(flat[: k * n].reshape(k, n).any(axis=1))) if k else int(flat.any())
    share = float(np.mean(full))
    return share, share > CLIP_FAIL or events >= CLIP_EVENTS


def _channel_verdicts(k: int, name: str, quiet: np.ndarray, prompt: np.ndarray, rate: int,
                      other_dbfs: float, other_clips: bool) -> list[Verdict]:  # fmt: skip
    both = np.concatenate([quiet, prompt])
    x = both / FULL_SCALE
    level = _dbfs(x)
    out = []
    # far below the other channel is dead, unless the other's gain is far too high (it clips)
    if level < DEAD_DBFS or (level < other_dbfs - DEAD_GAP_DB and not other_clips):
        out.append(Verdict(f"{name}: signal", "fail", f"{level:.0f} dBFS",
                           f"channel {k} carries (almost) nothing: the microphone is unplugged, unpowered "
                           "(plug-in or phantom power) or muted in the mixer"))  # fmt: skip
    else:
        p = _dbfs(prompt / FULL_SCALE)
        status: Status = "warning" if p < QUIET_DBFS else "ok"
        fix = "raise the input gain (alsamixer, pavucontrol) until speech peaks near -12 dBFS" if status != "ok" else ""
        peak = 20 * math.log10(max(float(np.max(np.abs(x))), 1e-12)) if x.size else -240.0
        out.append(Verdict(f"{name}: level", status, f"{p:.0f} dBFS RMS during the prompt, peak {peak:.0f} dBFS", fix))
    clipped, clips = _clipping(both, rate)
    if clips:
        out.append(Verdict(f"{name}: clipping", "fail", f"{clipped:.1%} of samples at full scale",
                           "lower the input gain (or move the microphone away from the loudspeaker)"))  # fmt: skip
    else:
        out.append(Verdict(f"{name}: clipping", "warning" if clipped > 0 else "ok",
                           f"{clipped:.3%} of samples at full scale",
                           "lower the input gain a little" if clipped > 0 else ""))  # fmt: skip
    dc = float(np.mean(x)) if x.size else 0.0
    out.append(
        Verdict(
            f"{name}: DC offset",
            "warning" if abs(dc) > DC_WARN else "ok",
            f"{dc:+.3%} of full scale",
            "a DC offset: a faulty preamp or the card's high-pass is off" if abs(dc) > DC_WARN else "",
        )
    )
    floor = float(np.percentile(_frame_dbfs(quiet / FULL_SCALE, max(1, round(_FRAME * rate))), 10))
    noisy = floor > NOISY_DBFS
    out.append(
        Verdict(
            f"{name}: noise floor",
            "warning" if noisy else "ok",
            f"{floor:.0f} dBFS",
            "a loud background or too much gain: quieten the room or lower the gain" if noisy else "",
        )
    )
    return out


def sound_verdicts(quiet: np.ndarray, prompt: np.ndarray, rate: int, *, a: float, c: float,
                   expected_rate: int = 48000) -> list[Verdict]:  # fmt: skip
    """The sound card's lines from the quiet phase's and the prompt's int16 samples (n, 2).

    `a` = d / c (s) of the configured pair, to judge the prompt's TDOA.
    """
    out = [
        Verdict(
            "audio: format",
            "ok" if rate == expected_rate else "warning",
            f"{rate} Hz, 2 channels",
            "" if rate == expected_rate else f"the stages expect {expected_rate} Hz: capture at that rate",
        )
    ]
    levels = [_dbfs(np.concatenate([quiet[:, k], prompt[:, k]]) / FULL_SCALE) for k in (0, 1)]
    clips = [_clipping(np.concatenate([quiet[:, k], prompt[:, k]]), rate)[1] for k in (0, 1)]
    for k, name in ((0, "left (0)"), (1, "right (1)")):
        out += _channel_verdicts(k, name, quiet[:, k], prompt[:, k], rate, levels[1 - k], clips[1 - k])
    both = np.concatenate([quiet, prompt]).astype(np.float64)
    corr = float(np.corrcoef(both[:, 0], both[:, 1])[0, 1]) if both.std(axis=0).min() > 0 else 0.0
    same = corr > IDENTICAL
    out.append(Verdict("channels: distinct", "fail" if same else "ok", f"correlation {corr:.3f}",
                       "both channels carry one signal: the card records mono, or one microphone feeds both"
                       if same else ""))  # fmt: skip
    out.append(_coherence_verdict(quiet, rate))
    out.append(_order_verdict(prompt, rate, a=a, c=c))
    return out


def _coherence_verdict(quiet: np.ndarray, rate: int) -> Verdict:
    x = quiet.astype(np.float64)
    if len(x) < 2048 or x.std(axis=0).min() == 0:
        return Verdict("channels: coherence", "warning", "no background heard", "check both microphones")
    f, msc = coherence(x[:, 0], x[:, 1], fs=rate, nperseg=2048)
    band = (f >= COHERENCE_BAND[0]) & (f <= COHERENCE_BAND[1])
    value = float(np.mean(msc[band]))
    low = value < COHERENCE_WARN
    return Verdict("channels: coherence", "warning" if low else "ok", f"{value:.2f} on the background (100-1000 Hz)",
                   "the microphones do not hear the same room: one dead, or each hears mostly its own noise"
                   if low else "")  # fmt: skip


def onsets(x: np.ndarray, rate: int) -> np.ndarray:
    """Sample indices where a clap or a word starts in `x` (n, 2): an ONSET_FRAME whose energy (both
    channels) stands ONSET_JUMP_DB above the median of the ONSET_BACKGROUND s before it, at most one per
    ONSET_GAP s."""
    from scipy.ndimage import median_filter

    n = max(1, round(ONSET_FRAME * rate))
    k = len(x) // n
    if k < 3:
        return np.zeros(0, dtype=np.int64)
    e = np.sum(x[: k * n].astype(np.float64).reshape(k, n, -1) ** 2, axis=(1, 2))
    m = 2 * round(ONSET_BACKGROUND / ONSET_FRAME / 2) + 1  # odd: the median filter ends at the frame
    background = median_filter(e, size=m, origin=m // 2, mode="nearest")  # frames i - m + 1 .. i
    before = np.concatenate([[np.inf], background[:-1]])  # the background up to the previous frame
    jumps = np.flatnonzero(e > before * 10 ** (ONSET_JUMP_DB / 10))
    out: list[int] = []
    for i in jumps:
        if i >= m and (not out or (i * n - out[-1]) >= ONSET_GAP * rate):
            out.append(int(i) * n)
    return np.array(out, dtype=np.int64)


def _onset_taus(prompt: np.ndarray, rate: int, max_tau: float) -> np.ndarray:
    """The TDOA of each onset's first ONSET_WINDOW s (from half an ONSET_FRAME before it): the direct
    sound, before the room's reflections pile up."""
    n, pre = round(ONSET_WINDOW * rate), round(0.5 * ONSET_FRAME * rate)
    out = []
    for i in onsets(prompt, rate):
        w = prompt[max(0, i - pre) : max(0, i - pre) + n] / FULL_SCALE
        if len(w) == n:
            out.append(pair_tdoa(frames_of(w, n), rate, max_tau).tau)
    return np.array(out)


def _window_taus(prompt: np.ndarray, rate: int, max_tau: float) -> np.ndarray:
    """The TDOA of each loud 85 ms window (the louder half: the voice or a loudspeaker, not the pauses)."""
    n = round(0.085 * rate)
    windows = [prompt[i : i + n] / FULL_SCALE for i in range(0, len(prompt) - n + 1, n)]
    if windows:
        energy = np.array([np.mean(w.astype(np.float64) ** 2) for w in windows])
        windows = [w for w, e in zip(windows, energy, strict=True) if e >= np.percentile(energy, 50)]
    return np.array([pair_tdoa(frames_of(w), rate, max_tau).tau for w in windows])


def _order_verdict(prompt: np.ndarray, rate: int, *, a: float, c: float) -> Verdict:
    # claps (and a word's start) are judged by their onsets, a steady sound by its loud windows; the one
    # that agrees more is the sound both ears heard
    by_onset = _onset_taus(prompt, rate, MAX_SPACING / c)
    tau, agree = densest(_window_taus(prompt, rate, MAX_SPACING / c))
    what = "loud windows"
    if len(by_onset) >= ONSETS_MIN:
        tau_o, agree_o = densest(by_onset)
        if agree_o > agree:
            tau, agree, what = tau_o, agree_o, f"{len(by_onset)} onsets"
    value = f"tau = {tau * 1e6:+.0f} us ({agree:.0%} of the {what} agree)"
    if agree < AGREE_MIN:
        return Verdict(
            "channels: order",
            "warning",
            value,
            "heard no one sound on both microphones during the prompt: clap louder, 1 m from the robot",
        )
    if tau > SIDE_MIN * a:
        return Verdict("channels: order", "ok", value + ": the left microphone is channel 0")
    if tau < -SIDE_MIN * a:
        return Verdict("channels: order", "fail", value + ": the sound reached channel 1 first",
                       "the pair is swapped: capture with --channels 1,0, or put [capture] channels = [1, 0] "
                       "in the --config file (soundservo calibrate writes it)")  # fmt: skip
    return Verdict("channels: order", "warning", value + ": from ahead or behind",
                   "clap or speak on the robot's LEFT side, level with the microphones")  # fmt: skip


# ----------------------------------------------------------------------------------------- the robot


def robot_verdicts(*, identity: str | None, error: str | None, battery: float | None,
                   motors: bool | None) -> list[Verdict]:  # fmt: skip
    """The robot's connection lines: `error` when it did not connect, else its identity and status."""
    if error is not None:
        return [
            Verdict(
                "robot: connection",
                "fail",
                error,
                "check the cable or URL, the robot's power, and that no other program holds the port",
            )
        ]
    out = [Verdict("robot: connection", "ok", identity or "connected")]
    if battery is not None and battery > 0:
        status: Status = "fail" if battery < 11.0 else "warning" if battery < 11.5 else "ok"
        fix = "" if status == "ok" else "charge the batteries"
        out.append(Verdict("robot: battery", status, f"{battery:.1f} V", fix))
    if motors is not None:
        out.append(Verdict("robot: motors", "ok" if motors else "fail", "enabled" if motors else "not enabled",
                           "" if motors else "release the e-stop and switch the motors on"))  # fmt: skip
    return out


def _motion_verdict(name: str, expected: float, measured: float, unit: str, scale: float) -> Verdict:
    value = f"{measured * scale:+.1f} {unit} for {expected * scale:+.1f} commanded"
    if abs(measured) < 0.1 * abs(expected):
        return Verdict(f"robot: {name}", "fail", value,
                       "it did not move: motors disabled, e-stop pressed, or wheels blocked")  # fmt: skip
    if measured * expected < 0:
        return Verdict(f"robot: {name}", "fail", value,
                       "it moved the wrong way: the motor wiring or the odometry's sign is reversed")  # fmt: skip
    ratio = measured / expected
    if 0.8 <= ratio <= 1.25:
        return Verdict(f"robot: {name}", "ok", value)
    return Verdict(
        f"robot: {name}",
        "warning",
        value,
        "odometry and command disagree: check the wheel size (RevCount, DriftFactor) and the floor",
    )


# ----------------------------------------------------------------------------------------- the stage


@dataclass
class CheckStage:
    """The check's timeline (see the module docstring). Feed `/audio` with `process`, or, with no
    sound card, the clock with `tick`; `done` once the plan is over; then `verdicts()`."""

    plan: CheckPlan = field(default_factory=CheckPlan)
    a: float = 0.31 / 343.0
    c: float = 343.0
    name: str = "check"
    topics: frozenset[str] = frozenset({AUDIO})
    writes: frozenset[str] = frozenset({CMD_VEL, ODOM, TF})

    def __post_init__(self) -> None:
        self._t0: int | None = None
        self._now = 0.0
        self._rate = 0
        self._quiet: list[np.ndarray] = []
        self._prompt: list[np.ndarray] = []
        self._odom: list[tuple[float, Odometry]] = []  # (s since the start, odometry)
        self.announcements: list[str] = []
        self._said: set[str] = set()
        self.done = False

    # -- input ---------------------------------------------------------------------------------

    def process(self, msg: Message) -> list[Message]:
        audio = msg.record
        if not isinstance(audio, Audio):
            return []
        if audio.channels != 2:
            raise BadInput(f"/audio has {audio.channels} channel(s); the check needs two (left, right)")
        if self._rate and audio.rate != self._rate:
            raise BadInput(f"/audio changes its rate from {self._rate} to {audio.rate} Hz")
        self._rate = audio.rate
        if self._t0 is None:
            self._t0 = audio.stamp
        t = (audio.stamp - self._t0) / _NS
        p = self.plan
        if t < p.quiet:
            self._quiet.append(audio.samples)
        elif t < p.quiet + p.prompt:
            self._prompt.append(audio.samples)
        return self.tick(audio.end)

    def tick(self, now_ns: int) -> list[Message]:
        """Advance the timeline to `now_ns` (ns): prompts to announce, and the command to send now."""
        if self._t0 is None:
            self._t0 = now_ns
        t = self._now = (now_ns - self._t0) / _NS
        self._announce(t)
        if t >= self.plan.end:
            self.done = True
        for _, start, end, u, omega in self.plan.motions():
            if start <= t < end:
                return [Message(CMD_VEL, now_ns, CmdVel(u, omega))]
        return [Message(CMD_VEL, now_ns, CmdVel(0.0, 0.0))] if self.plan.move else []

    def odometry(self, odom: Odometry, log_time: int) -> None:
        if self._t0 is not None:
            self._odom.append(((log_time - self._t0) / _NS, odom))

    def _say(self, key: str, text: str) -> None:
        if key not in self._said:
            self._said.add(key)
            self.announcements.append(text)

    def _announce(self, t: float) -> None:
        p = self.plan
        if self._rate:
            self._say("quiet", f"listening to the background for {p.quiet:g} s: keep quiet")
            if t >= p.quiet:
                self._say("prompt", f"NOW: clap a few times on the robot's LEFT side, about 1 m away ({p.prompt:g} s)")
            if t >= p.quiet + p.prompt:
                self._say("heard", "thank you")
        motions = p.motions()
        if motions:
            start = motions[0][1]
            for k in range(math.ceil(p.countdown), 0, -1):
                if t >= start - k:
                    self._say(f"count{k}", f"the robot moves in {k} s (a {math.degrees(p.turn):.0f} deg turn left, "
                                           f"then {p.distance * 100:.0f} cm forward)")  # fmt: skip
            if t >= p.end:
                self._say("stopped", "the robot is stopped")

    # -- the result ----------------------------------------------------------------------------

    def _delta(self, start: float, end: float) -> tuple[float, float] | None:
        """Heading change (rad) and forward distance (m, along the start heading) from before `start`
        to after `end` (the motion's ramps included), from the odometry."""
        before = [o for t, o in self._odom if t <= start]
        after = [o for t, o in self._odom if t >= end + 0.8 * self.plan.hold]
        if not before or not after:
            return None
        o0, o1 = before[-1], after[0]
        dth = math.atan2(math.sin(o1.theta - o0.theta), math.cos(o1.theta - o0.theta))
        fwd = (o1.x - o0.x) * math.cos(o0.theta) + (o1.y - o0.y) * math.sin(o0.theta)
        return dth, fwd

    def motion_verdicts(self) -> list[Verdict]:
        """The turn and the move compared with the odometry, and the stop at the end."""
        out = []
        for name, start, end, u, omega in self.plan.motions():
            delta = self._delta(start, end)
            if delta is None:
                out.append(Verdict(f"robot: {name}", "fail", "no odometry", "the robot sent no odometry"))
            elif name == "turn":
                out.append(_motion_verdict("turn", omega * (end - start), delta[0], "deg", 180 / math.pi))
            else:
                out.append(_motion_verdict("move", u * (end - start), delta[1], "cm", 100.0))
        if self.plan.move and self._odom:
            last = self._odom[-1][1]
            still = abs(last.u) < 0.01 and abs(last.omega) < math.radians(1)
            out.append(Verdict("robot: stop", "ok" if still else "fail",
                               f"{last.u * 100:.1f} cm/s, {math.degrees(last.omega):.1f} deg/s at the end",
                               "" if still else "the robot did not stop: press its e-stop"))  # fmt: skip
        return out

    def verdicts(self) -> list[Verdict]:
        """The sound card's lines (when audio came) and the motion's (with `move`)."""
        out = []
        if self._rate:
            quiet = np.concatenate(self._quiet) if self._quiet else np.zeros((0, 2), np.int16)
            prompt = np.concatenate(self._prompt) if self._prompt else np.zeros((0, 2), np.int16)
            out += sound_verdicts(quiet, prompt, self._rate, a=self.a, c=self.c)
        return out + self.motion_verdicts()

    def parameters(self) -> dict[str, Any]:
        p = self.plan
        return {"quiet": p.quiet, "prompt": p.prompt, "move": p.move, "countdown": p.countdown,
                "turn_deg": math.degrees(p.turn), "distance": p.distance, "a": self.a}  # fmt: skip
