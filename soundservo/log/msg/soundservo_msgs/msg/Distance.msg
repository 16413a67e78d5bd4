# The distance feature of one window (the soundservo distance stage).
# header.stamp: end of the window, on the audio sample clock. header.frame_id: "mic".
std_msgs/Header header

# The servo feature (dB): one of the three values below, as the stage's `feature` setting names.
float64 value

# Direct-to-reverberant ratio from the pair's coherence (dB): falls with the distance to the source.
float64 drr

# Band level of the two microphones (dB re full scale): falls with distance up to the critical distance.
float64 level

# Level of the direct part of the sound, level + 10 log10(DRR share) (dB).
float64 direct
