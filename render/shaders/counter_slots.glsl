// The frame's counters: 16 uints per eye (render/frame_stats.py CTR_* names the same slots).
layout(std430, binding = 0) buffer Counters { uint counters[]; };

const int CTR_PER_EYE = 16;
const int CTR_SHADOW = 9;
const int CTR_REFLECTION = 10;
const int CTR_RECONSTRUCTED = 11;
const int CTR_HOLES = 12;
const int CTR_SS = 13;  // 13-15: tier 3 (matched mode's 2x2 rays per pixel) by channel
int ctr_primary(int tier, int channel) { return tier < 3 ? tier * 3 + channel : CTR_SS + channel; }
