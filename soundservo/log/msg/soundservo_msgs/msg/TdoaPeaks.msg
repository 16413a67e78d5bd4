# GCC-PHAT peaks of one analysis window (soundservo tdoa stage).
# header.stamp: end of the window, on the audio sample clock. header.frame_id: "mic".
std_msgs/Header header

# Candidate TDOAs tau = t_right - t_left (s), best first. Empty when the window was gated as silent.
float64[] tdoa

# GCC-PHAT value of each peak (dimensionless, 1 = one perfectly coherent source), same order as tdoa.
float64[] score

# A = d / c (s): the largest physical |tau| for this microphone pair.
float64 a

# Mean square of the window's samples, full scale = 1 (the energy gate's input).
float64 energy

# P(the best peak is within one sample of a direct path), in [0, 1]: the tracker's confidence gate reads it
# (soundservo tdoa's logistic model of the best score, its margin, the energy over the running noise floor;
# docs/benchmarks.md). 0 for a window without peaks; NaN when not computed (a log written before the field).
float64 confidence

# P(a source is heard in this window rather than the room's noise alone), in [0, 1]: a logistic model of
# the energy over the running noise floor and the window's spectro-temporal modulation (a steady noise
# barely moves a band's level across 21 ms frames, a voice or a burst does, from its first window), fitted
# on source and noise-only windows (equal priors): at or above 0.35 (stages.confidence PRESENCE_THRESHOLD)
# the window holds sound. A steady noise (a fan, ventilation) counts as the room's noise.
# 0 for a window without peaks; NaN when not computed (a log written before the field).
float64 presence
