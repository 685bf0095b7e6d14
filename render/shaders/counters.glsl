// Exact ray accounting: per-workgroup sums in shared memory, one global atomicAdd per counter and
// workgroup (render/gl_counters.py names the slots). Every invocation must reach counters_flush().
layout(std430, binding = 0) buffer Counters { uint counters[]; };

const int CTR_PER_EYE = 16;
const int CTR_SHADOW = 9;
const int CTR_REFLECTION = 10;
const int CTR_RECONSTRUCTED = 11;
const int CTR_HOLES = 12;
int ctr_primary(int tier, int channel) { return tier * 3 + channel; }

shared uint s_counts[2 * CTR_PER_EYE];

void counters_begin() {
    uint i = gl_LocalInvocationIndex;
    if (i < uint(2 * CTR_PER_EYE)) s_counts[i] = 0u;
    barrier();
}

void counters_add(int eye, int slot, uint n) {
    if (n > 0u) atomicAdd(s_counts[eye * CTR_PER_EYE + slot], n);
}

void counters_flush() {
    barrier();
    uint i = gl_LocalInvocationIndex;
    if (i < uint(2 * CTR_PER_EYE) && s_counts[i] > 0u) atomicAdd(counters[i], s_counts[i]);
}
