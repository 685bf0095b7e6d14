// Tier per 4x4 block (docs/render.md "Sampling tiers"): eccentricity of the green ray through the block
// centre (a pixel corner) from the centre direction (lens axis, or the gaze for foveated), then
// tier = number of ring radii <= e, at least u_min_tier (the lattice a lowered density allows).
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#include "lens.glsl"

layout(r8ui, binding = 1) uniform writeonly uimage2D u_tiers;
uniform ivec2 u_viewport;
uniform vec3 u_centre_dir[2];   // unit, eye frame
uniform vec2 u_radii_deg;       // ascending
uniform uint u_min_tier;        // 0: 1x1, 1: 2x2, 2: 4x4

void main() {
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 b = ivec2(gl_GlobalInvocationID.xy);
    ivec2 nb = u_viewport >> 2;
    if (b.x >= nb.x || b.y >= nb.y) return;
    vec2 p = vec2(float(b.x * 4 + 2 + eye * u_viewport.x), float(b.y * 4 + 2));
    vec3 d = tan_to_dir(lens_forward_green(p, eye));
    vec3 c = u_centre_dir[eye];
    // atan2(|a x b|, a.b): accurate at small and large angles, unlike acos.
    float e = degrees(atan(length(cross(d, c)), dot(d, c)));
    uint tier = max(uint(e >= u_radii_deg.x) + uint(e >= u_radii_deg.y), u_min_tier);
    imageStore(u_tiers, ivec2(b.x + eye * nb.x, b.y), uvec4(tier));
}
