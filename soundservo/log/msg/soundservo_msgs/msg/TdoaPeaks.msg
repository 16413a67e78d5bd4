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
