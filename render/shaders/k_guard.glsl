// Chroma resample's guard band, traced before the resolve: one invocation per guard pixel of the
// uploaded list (render/raycount.py guard_map, compacted: framebuffer x, y, channel bits). Where a
// pixel's R or B source point leaves the valid image, that channel traces its own ray here and its
// radiance goes to u_guard_rad (r: R, g: B), which k_resolve.glsl reads instead of the tap. A separate,
// compact pass: inlined in the per-pixel resolve, the tracer made every display pixel pay for the ~4 %
// that need it (several times the resolve's cost on llvmpipe).
layout(local_size_x = 64, local_size_y = 1, local_size_z = 1) in;

#include "lens.glsl"
#include "sampling.glsl"
#include "counters.glsl"
#include "camera.glsl"
#include "trace.glsl"

layout(std430, binding = 15) readonly buffer GuardList { ivec4 guard_px[]; };  // fb x, y, bits, 0
uniform int u_guard_n;
layout(rgba32f, binding = 4) uniform readonly image2D u_lut0;   // tan_g, tan_r
layout(rgba32f, binding = 5) uniform readonly image2D u_lut1;   // tan_b
layout(rg32f, binding = 8) uniform writeonly image2D u_guard_rad;

// Counted in the tier of the pixel's block (SAMPLED: the uploaded tier map), like the samples around it.
float own_ray(vec2 tan_c, ivec2 q, int eye, int channel) {
    Hit first;
#ifdef SAMPLED
    int tier = block_tier(q, eye);
#else
    int tier = 0;
#endif
    counters_add(eye, ctr_primary(tier, channel), 1u);
    return radiance(u_eye_pos[eye], u_head * tan_to_dir(tan_c), first)[channel];
}

void main() {
    counters_begin();
    int i = int(gl_GlobalInvocationID.x);
    int eye = 0;
    if (i < u_guard_n) {
        ivec4 g = guard_px[i];
        ivec2 fb = g.xy;
        eye = fb.x >= u_viewport.x ? 1 : 0;
        ivec2 q = ivec2(fb.x - eye * u_viewport.x, fb.y);
        float r = (g.z & 1) != 0 ? own_ray(imageLoad(u_lut0, fb).zw, q, eye, 0) : 0.0;
        float b = (g.z & 2) != 0 ? own_ray(imageLoad(u_lut1, fb).xy, q, eye, 2) : 0.0;
        imageStore(u_guard_rad, fb, vec4(r, b, 0.0, 0.0));
        counters_add(eye, CTR_SHADOW, g_shadow_rays);
        counters_add(eye, CTR_REFLECTION, g_reflection_rays);
    }
    counters_flush();
}
