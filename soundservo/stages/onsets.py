"""Onset evidence for the first step: how strongly each delay is heard at the sound's onsets.

Beyond the paper (issue 11); used by init_cluster for one source (the best-scored clusters reranked)
and for the other sources beside a voiced anchor. The co-activity rule of the first step tells two
sources apart, but not the direct path of the second source from its own reflections when that source
never stops (the paper's noise bursts, 25 ms on and 25 ms off, are in every 53 ms window): its
family's members then co-vary only by who wins a window's peaks, and a weak member that shows when the
voice pauses looks more "other" than the direct path heard through it. One source's clusters have the
same trouble: a strong reflection scores as well as the direct path. What does tell a direct path from
its reflections is precedence: at an onset the direct sound arrives first and its reflections
milliseconds later.

Over the first step's audio (16 kHz), per 8 ms frame (128 samples, Hann, a hop of 4 ms):

    1. the frame's power P(t) over 500 Hz-8 kHz, both channels (summed over the bins, so a stationary
       noise's bin-by-bin fluctuations do not make onsets);
    2. its onset weight w(t) = max(0, 1 - mean(P(t - 4), P(t - 3), P(t - 2)) / P(t)): the share of its power
       that is new against the frames 8-16 ms before (0 for the first four frames);
    3. the weighted sum of the PHAT cross-spectrum X_right X_left^* / |.| over the frames.

The onset correlation at a delay tau is the real part of that sum steered to tau, over its bins and its
total weight: 1 = every onset frame a pure delay tau. It is linear in the frames, so it streams (a few
dozen complex numbers), and blocks of any size give the same result. The frame, band and reference
were set before measuring; the hop was then chosen among eight settings on the tuning rooms of
bench/bench_first_step.py (README, "First step").

While the robot turns in place (the first step's turn, `soundservo.stages.turn`), each block comes with
the robot's turn from the reference heading; the sums are kept per turn (0.25 deg bins: at most 0.07
samples of TDOA at 16 kHz) and read at each delay's TDOA at that turn, under both front/back
hypotheses, the better kept.
"""

from __future__ import annotations

import numpy as np

from soundservo.errors import BadInput
from soundservo.stages.harmonic import RATE  # the first step's analysis rate (the caller resamples)
from soundservo.stages.turn import from_reference

__all__ = ["OnsetEvidence"]

FRAME = 128  # samples (8 ms)
HOP = 64  # samples (4 ms)
BACK = (2, 4)  # the reference frames: hops 2-4 before (their power's mean)
BAND = (500.0, 8000.0)  # Hz
TURN_BIN = np.radians(0.25)  # rad, the turns the sums are kept apart by


class OnsetEvidence:
    """Accumulates the onset-weighted PHAT cross-spectrum of 16 kHz two-channel audio (module docstring)."""

    def __init__(self) -> None:
        self._buffer = np.zeros((0, 2))
        self._window = np.hanning(FRAME)
        freq = np.fft.rfftfreq(FRAME, 1.0 / RATE)
        self._band = (freq >= BAND[0]) & (freq <= BAND[1])
        self.freq = freq[self._band]  # Hz, the bins summed
        self._history = np.zeros(0)  # the last BACK[1] frames' powers
        self._seen = 0  # frames analysed so far
        self._cross = np.zeros(self.freq.size, dtype=complex)  # still (at the reference heading)
        self._weight = 0.0
        self._turned: dict[int, np.ndarray] = {}  # turn bin -> its sum, while the robot turns

    @property
    def frames(self) -> int:
        return self._seen

    @property
    def weight(self) -> float:
        """The summed onset weights (about the number of onset frames)."""
        return self._weight

    def push(self, samples: np.ndarray, delta: float = 0.0) -> None:
        """Add a block (n, 2) of 16 kHz float audio (full scale 1; channel 0 left, 1 right), heard with
        the robot turned by `delta` (rad) from the reference heading (the frames this block completes).

        Raises:
            BadInput: not two channels, or NaN or infinite samples.
        """
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 2:
            raise BadInput(f"/audio for the onset evidence must have 2 channels, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise BadInput("/audio for the onset evidence holds NaN or infinite samples")
        self._buffer = np.concatenate([self._buffer, x])
        n = (self._buffer.shape[0] - FRAME) // HOP + 1
        if n <= 0:
            return
        starts = np.arange(n) * HOP
        frames = self._buffer[starts[:, None] + np.arange(FRAME)[None, :]] * self._window[None, :, None]
        self._buffer = self._buffer[n * HOP :]
        spec = np.fft.rfft(frames, axis=1)[:, self._band]  # (F, bins, 2)
        left, right = spec[..., 0], spec[..., 1]
        power = (np.abs(left) ** 2 + np.abs(right) ** 2).sum(axis=1)
        w = self._onset(power)
        cross = right * np.conj(left)
        phat = cross / np.maximum(np.abs(cross), 1e-20)
        turn = round(delta / TURN_BIN)
        if turn == 0:
            self._cross += w @ phat
        else:
            self._turned[turn] = self._turned.get(turn, 0.0) + w @ phat
        self._weight += float(w.sum())

    def _onset(self, power: np.ndarray) -> np.ndarray:
        """Onset weight of each new frame (F,): the share of its power new against hops BACK before."""
        history = np.concatenate([self._history, power])
        t = self._seen + np.arange(power.size)  # the frames' indices in the whole stream
        i = self._history.size + np.arange(power.size)  # and in `history`
        ok = t >= BACK[1]
        lags = np.arange(BACK[0], BACK[1] + 1)
        before = np.zeros(power.size)
        before[ok] = history[i[ok, None] - lags[None, :]].mean(axis=1)
        w = np.zeros(power.size)
        live = ok & (power > 0)
        w[live] = np.maximum(0.0, 1.0 - before[live] / power[live])
        self._history = history[-BACK[1] :]
        self._seen += power.size
        return w

    def correlation(self, taus: np.ndarray, a: float | None = None) -> np.ndarray:
        """The onset correlation (-1..1) at each delay of `taus` (s at the reference heading; right
        relative to left); zeros while no onset was heard. `a` = d / c (s) is needed once a block came
        with a turn (ValueError otherwise)."""
        taus = np.atleast_1d(np.asarray(taus, dtype=np.float64))
        if self._weight <= 0:
            return np.zeros(taus.size)
        still = np.real(self._steer(taus) @ self._cross)
        if self._turned:
            if a is None:
                raise ValueError("the onset correlation of a turn needs a = d / c")
            both = np.zeros((2, taus.size))
            for turn, cross in self._turned.items():
                for h, heard in enumerate(from_reference(taus, turn * TURN_BIN, a)):
                    both[h] += np.real(self._steer(heard) @ cross)
            still = still + both.max(axis=0)
        return still / (self._weight * self.freq.size)

    def _steer(self, taus: np.ndarray) -> np.ndarray:
        return np.exp(2j * np.pi * self.freq[None, :] * taus[:, None])
