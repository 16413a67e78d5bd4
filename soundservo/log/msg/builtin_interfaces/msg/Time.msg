# Time since an epoch (for soundservo: the audio sample clock).
int32 sec
uint32 nanosec
