# Tracked TDOA of each source in label order (soundservo track / servo; simulator truth).
# header.stamp: end of the window, on the audio sample clock.
std_msgs/Header header

# TDOA of each source (s), tau = t_right - t_left.
float64[] tdoa

# True where a GCC-PHAT peak was taken, false where the value is the prediction (paper eq. 21).
bool[] measured

# Desired TDOA tau* of each source (s); NaN when the run has no desired value.
float64[] desired

# tdoa - desired (s).
float64[] error
