// Exact ray accounting in compute kernels: per-workgroup sums in shared memory, one global atomicAdd per
// counter and workgroup. Every invocation must reach counters_flush().
#include "counter_slots.glsl"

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
