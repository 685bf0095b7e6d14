// The frame's counters: 16 uints per eye (render/frame_stats.py CTR_* names the same slots).
layout(std430, binding = 0) buffer Counters { uint counters[]; };

const int CTR_PER_EYE = 16;
const int CTR_SHADOW = 9;
const int CTR_REFLECTION = 10;
const int CTR_RECONSTRUCTED = 11;
const int CTR_HOLES = 12;
int ctr_primary(int tier, int channel) { return tier * 3 + channel; }
