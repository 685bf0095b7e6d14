// HDR -> rgba8 output (row 0 = top), black outside the FOV mask; counts reconstructed pixels and holes.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#include "lens.glsl"
#include "sampling.glsl"
#include "counters.glsl"
#include "tonemap.glsl"

layout(rgba32f, binding = 0) uniform readonly image2D u_hdr;
layout(rgba8, binding = 2) uniform writeonly image2D u_out;

void main() {
    counters_begin();
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 q = ivec2(gl_GlobalInvocationID.xy);
    if (q.x < u_viewport.x && q.y < u_viewport.y) {
        ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
        vec3 c = vec3(0.0);
        if (displayed(q, eye)) {
            vec4 v = imageLoad(u_hdr, fb);
            if (v.a == float(u_frame_tag)) {
                c = tonemap(v.rgb);
            } else {
                counters_add(eye, CTR_HOLES, 1u);
            }
#ifdef SAMPLED
            if (!traced(q, eye)) counters_add(eye, CTR_RECONSTRUCTED, 1u);
#endif
        }
        imageStore(u_out, fb, vec4(c, 1.0));
    }
    counters_flush();
}
