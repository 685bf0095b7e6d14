// Fills the lattice points of spacing u_level (2, then 1) that were not traced: bilinear between the
// four corners of their 2*u_level cell, which the previous passes made valid. Corners that are not
// valid this frame (outside the eye viewport, masked by the SDK FOV) drop out and the weights are
// renormalised, so the result has neither holes nor seams at tier borders: a coarse block next to a
// finer one interpolates from the finer block's samples on their shared edge.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#define SAMPLED
#include "lens.glsl"
#include "sampling.glsl"

layout(rgba32f, binding = 0) uniform image2D u_hdr;
uniform int u_level;

vec4 corner(ivec2 c, int eye, float w) {
    if (c.x >= u_viewport.x || c.y >= u_viewport.y || w <= 0.0) return vec4(0.0);
    vec4 v = imageLoad(u_hdr, ivec2(c.x + eye * u_viewport.x, c.y));
    return (v.a == float(u_frame_tag)) ? vec4(v.rgb * w, w) : vec4(0.0);
}

void main() {
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 q = ivec2(gl_GlobalInvocationID.xy) * u_level;
    if (q.x >= u_viewport.x || q.y >= u_viewport.y) return;
    if (lattice_level(q) != u_level) return;
    int tier = block_tier(q, eye);
    if ((1 << tier) <= u_level) return;  // traced (or masked) this frame: nothing to fill
    int cell = 2 * u_level;
    ivec2 c0 = (q / cell) * cell;
    vec2 f = vec2(q - c0) / float(cell);
    vec4 acc = corner(c0, eye, (1.0 - f.x) * (1.0 - f.y))
             + corner(c0 + ivec2(cell, 0), eye, f.x * (1.0 - f.y))
             + corner(c0 + ivec2(0, cell), eye, (1.0 - f.x) * f.y)
             + corner(c0 + ivec2(cell, cell), eye, f.x * f.y);
    ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
    if (acc.w > 1e-6) {
        imageStore(u_hdr, fb, vec4(acc.rgb / acc.w, float(u_frame_tag)));
    } else {
        imageStore(u_hdr, fb, vec4(0.0, 0.0, 0.0, -1.0));  // no valid corner: a hole (counted in resolve)
    }
}
