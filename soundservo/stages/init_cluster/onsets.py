"""The onset evidence: how strongly each delay is heard at the sound's onsets.

A source's direct sound reaches the microphones before its reflections, so at an onset (a frame whose
power rises over the frames 8-16 ms before it) the direct path's delay dominates. Per 8 ms frame over
500 Hz-8 kHz, the PHAT cross-spectrum weighted by the share of the frame's power that is new is summed;
the onset correlation at a delay is that sum steered to it (1 = every onset a pure delay there). It is
linear in the frames, so it streams. Over the first step's turn each block comes with the robot's turn
from the start heading: the sums are kept per turn and read at each delay's TDOA at that turn, under
both front/back hypotheses (`turn.from_reference`), the better kept.
"""

from __future__ import annotations

import numpy as np

from soundservo.errors import BadInput
from soundservo.stages.init_cluster.constants import (  # the caller resamples to RATE
    ONSET_BACK,
    ONSET_BAND,
    ONSET_FRAME,
    ONSET_HOP,
    RATE,
    TURN_BIN,
)
from soundservo.stages.init_cluster.turn import from_reference

__all__ = ["OnsetEvidence"]


class OnsetEvidence:
    """Accumulates the onset-weighted PHAT cross-spectrum of 16 kHz two-channel audio (module docstring)."""

    def __init__(self) -> None:
        self._buffer = np.zeros((0, 2))
        self._window = np.hanning(ONSET_FRAME)
        freq = np.fft.rfftfreq(ONSET_FRAME, 1.0 / RATE)
        self._band = (freq >= ONSET_BAND[0]) & (freq <= ONSET_BAND[1])
        self.freq = freq[self._band]  # Hz, the bins summed
        self._history = np.zeros(0)  # the last ONSET_BACK[1] frames' powers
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
        n = (self._buffer.shape[0] - ONSET_FRAME) // ONSET_HOP + 1
        if n <= 0:
            return
        starts = np.arange(n) * ONSET_HOP
        frames = self._buffer[starts[:, None] + np.arange(ONSET_FRAME)[None, :]] * self._window[None, :, None]
        self._buffer = self._buffer[n * ONSET_HOP :]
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
        """Onset weight of each new frame (F,): the share of its power new against hops ONSET_BACK before."""
        history = np.concatenate([self._history, power])
        t = self._seen + np.arange(power.size)  # the frames' indices in the whole stream
        i = self._history.size + np.arange(power.size)  # and in `history`
        ok = t >= ONSET_BACK[1]
        lags = np.arange(ONSET_BACK[0], ONSET_BACK[1] + 1)
        before = np.zeros(power.size)
        before[ok] = history[i[ok, None] - lags[None, :]].mean(axis=1)
        w = np.zeros(power.size)
        live = ok & (power > 0)
        w[live] = np.maximum(0.0, 1.0 - before[live] / power[live])
        self._history = history[-ONSET_BACK[1] :]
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
