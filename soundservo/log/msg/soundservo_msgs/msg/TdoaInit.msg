# Result of the tracker's first step (soundservo init-cluster): the TDOAs of k still sources.
# header.stamp: end of the last window used.
std_msgs/Header header

# The k TDOAs found (s), ascending. Their order defines the source labels.
float64[] tdoa

# Fraction of the windows in which each cluster appears (0..1).
float64[] frequency

# Mean rank of each cluster's peaks among a window's peaks (0 = best peak).
float64[] mean_rank

# Number of windows clustered.
uint32 windows

# True when these TDOAs are desired values tau* (recorded at the goal pose).
bool desired
