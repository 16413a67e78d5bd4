"""The first step as its windows come: the robot's heading, the audio heard, each window's peaks.

Used by the init-cluster stage, by servo's own first step and by the simulator.
"""

from __future__ import annotations

from collections.abc import Sequence

from soundservo.errors import BadInput
from soundservo.log.records import Audio, Odometry, TdoaInit, TdoaPeaks
from soundservo.stages.init_cluster.choice import choose
from soundservo.stages.init_cluster.clusters import Window
from soundservo.stages.init_cluster.config import InitClusterConfig, ZeroPolicy
from soundservo.stages.init_cluster.constants import MIN_VOICING, RATE
from soundservo.stages.init_cluster.gather import Evidence, OnsetCorrelation, gather
from soundservo.stages.init_cluster.harmonic import HarmonicAnchor, HarmonicEvidence, as_float
from soundservo.stages.init_cluster.onsets import OnsetEvidence
from soundservo.stages.init_cluster.turn import heading_change, turned
from soundservo.stages.tdoa import StreamingResampler

__all__ = ["FirstStep", "FirstStepHeading", "VoiceListener"]


class VoiceListener:
    """The first step's ear: the `/audio` heard until the first step ends, the voiced anchor found in it
    (harmonic.HarmonicEvidence, selection "anchored") and its onset evidence (onsets.OnsetEvidence)."""

    def __init__(self, config: InitClusterConfig) -> None:
        self.config = config
        self.rate: int | None = None  # of the /audio heard
        self.evidence: HarmonicEvidence | None = None
        self.onsets: OnsetEvidence | None = None
        self.anchor: HarmonicAnchor | None = None
        self._resampler: StreamingResampler | None = None

    def listen(self, audio: Audio, delta: float = 0.0, still: bool = True) -> None:
        """Add one `/audio` block (any rate, resampled to 16 kHz once; the first block's rate is kept),
        heard with the robot turned by `delta` (rad) from the reference heading; `still`: during the
        first step's still windows (the voiced anchor listens to those only)."""
        if not self.config.listens:
            return
        if self.onsets is None:
            self.rate = audio.rate
            self.onsets = OnsetEvidence()
            self.evidence = HarmonicEvidence(RATE, self.config.a) if self.config.anchored else None
            if audio.rate != RATE:
                self._resampler = StreamingResampler(audio.rate, RATE)
        elif audio.rate != self.rate:
            raise BadInput(f"/audio changes its sample rate from {self.rate} to {audio.rate} Hz")
        x = as_float(audio.samples)
        if self._resampler is not None:
            x = self._resampler.process(x)
        if self.evidence is not None and still:
            self.evidence.push(x)
        self.onsets.push(x, delta)

    def gather(self, peaks: Sequence[Window]) -> Evidence:
        """The clusters of `peaks` with the voice heard (if one is looked for) and the onsets."""
        if self.evidence is not None and peaks:
            exclude = self.config.zero_width_s if self.config.zero == ZeroPolicy.EXCLUDE else 0
            self.anchor = self.evidence.anchor(peaks[0].a, MIN_VOICING, exclude)
        tau = self.anchor.tdoa if self.anchor is not None else None
        return gather(peaks, self.config, tau, self.onset_correlation(peaks))

    def result(self, peaks: Sequence[Window]) -> TdoaInit:
        """The first step's result from `peaks` and what was heard (`gather`, then the selection)."""
        return choose(self.gather(peaks), self.config)

    def onset_correlation(self, peaks: Sequence[Window]) -> OnsetCorrelation | None:
        """The onset correlation heard so far, at delays (s) of `peaks`' reference heading; None if no
        onset was heard (or no /audio)."""
        if self.onsets is None or self.onsets.weight <= 0 or not peaks:
            return None
        heard, a = self.onsets, peaks[0].a
        return lambda taus: heard.correlation(taus, a)


class FirstStepHeading:
    """The robot's turn from the heading the first step started at, from `/odom` (the reference of a
    turning first step, turn.py); 0 until an odometry message came (a still recording)."""

    def __init__(self) -> None:
        self.reference: float | None = None
        self.delta = 0.0  # rad, the latest

    def observe(self, odom: Odometry) -> None:
        if self.reference is None:
            self.reference = odom.theta
        self.delta = heading_change(odom.theta, self.reference)


class FirstStep:
    """The first step as its windows come, for the init-cluster stage and for servo's own first step:
    the robot's heading (`/odom`), the audio heard (`VoiceListener`: the voice in the still windows
    only, the onsets at each turn) and each window's peaks taken to the start heading (turn.turned)."""

    def __init__(self, config: InitClusterConfig) -> None:
        self.config = config
        self.heading = FirstStepHeading()
        self.listener = VoiceListener(config)
        self.windows: list[Window] = []

    def odometry(self, odom: Odometry) -> None:
        self.heading.observe(odom)

    def audio(self, audio: Audio) -> None:
        self.listener.listen(audio, self.heading.delta, len(self.windows) < self.config.still_count)

    def window(self, peaks: TdoaPeaks) -> bool:
        """Add a window; True once the first step has all its windows."""
        self.windows.append(turned(peaks, self.heading.delta))
        return len(self.windows) >= self.config.window_count

    def gather(self) -> Evidence:
        """What the windows so far and the audio heard give (`VoiceListener.gather`)."""
        return self.listener.gather(self.windows)

    def result(self) -> TdoaInit:
        """The first step's result from the windows so far (`VoiceListener.result`)."""
        return self.listener.result(self.windows)
