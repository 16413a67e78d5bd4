"""The first step's fixed numbers, each named for what it means.

No setting reaches these: no measured variant ever changed them (docs/benchmarks.md has what was
measured). Counts in samples are at the first step's analysis rate `RATE`.
"""

from __future__ import annotations

import numpy as np

RATE = 16000  # Hz, the rate the first step analyses /audio at (the TDOA stage's processing rate)

# --- Clustering the peaks (paper section III-B) ---------------------------------------------------------
RANK_WEIGHT = 0.5  # w in score = frequency / (1 + w mean rank): a window's 2nd-best peak counts 2/3 of its best
REFINE = 10  # mean-shift iterations per cluster (it settles in 2-3 on real data)
SEPARATION = 2.0  # thresholds: two sources closer than this would share their clusters' peaks
ZERO_WIDTH = 0.25  # samples: half-width of the tau = 0 artefact zone (crosstalk, a fan heard by both mics)
ONSET_FLOOR = 1e-6  # floor of an onset correlation raised to a power (a zero or negative one would veto)

# --- A source straight ahead, told from the tau = 0 artefact by a turn -----------------------------------
STRAIGHT_TURN = np.radians(5.0)  # rad, the turn from which the robot-frame artefact has left the zone
# a source ahead is heard about as often turned as still; the artefact only as often as the turned
# windows' clutter (twice a still window's: every turned peak is kept under two hypotheses)
STRAIGHT_KEPT = 0.75

# --- The voiced anchor (harmonic.py) ------------------------------------------------------------------
VOICE_FRAME = 512  # samples (32 ms): harmonics 31 Hz apart are resolved for f0 >= 80 Hz
VOICE_HOP = VOICE_FRAME // 2
F0 = np.arange(80.0, 320.0, 2.0)  # Hz, the pitch candidates (a speaking voice)
F_MAX = 4000.0  # Hz, highest harmonic used (voiced speech has little harmonic power above)
F_MIN = 300.0  # Hz, lowest harmonic used for the TDOA (below, the GCC peak is too wide; a fan hums)
SMOOTH = 9  # bins (280 Hz) of the moving average that whitens the log spectrum (removes its tilt)
VOICE_ONSET = 4  # frames before a frame that its onset weight compares its power with
VOICED = 0.3  # share of the frames taken as voiced (the most harmonic ones)
CONTRAST = 0.5  # weight of the all-bin curve subtracted from the harmonic one (broadband leakage)
GLIDE = 6.0  # Hz, the largest f0 change between two frames 16 ms apart that counts as the same voice
MIN_HARMONICITY = 0.3  # the voiced frames' mean harmonicity under which nothing is voiced (silence: 0)
MIN_VOICING = 0.4  # voicing under which no voice is heard: between a noise's and a talker's (docs/benchmarks.md)
LAG_STEP = 4  # lags per sample on the harmonic curve's grid (1/4 sample)
ANCHOR_REACH = 1.0  # samples beyond A the anchor may lie (a source near the axis is measured beyond A)
# samples beyond A that the lag grid covers: the anchor's reach and half a sample more, which for the
# paper's pair (A = 14.46 samples) gives the +-1 ms (64-step) grid every anchor so far was found on
LAG_MARGIN = 1.5

# --- The onset evidence (onsets.py) -------------------------------------------------------------------
ONSET_FRAME = 128  # samples (8 ms): short enough that a direct sound and its reflections fall apart
ONSET_HOP = 64  # samples (4 ms)
ONSET_BACK = (2, 4)  # the reference frames of an onset: the mean power of hops 2-4 before (8-16 ms)
ONSET_BAND = (500.0, 8000.0)  # Hz, where speech and the bursts have their onsets (not a fan's hum)
TURN_BIN = np.radians(0.25)  # rad, the turns the onset sums are kept apart by (<= 0.07 samples of TDOA)
