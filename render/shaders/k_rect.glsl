// Conventional baseline, step 1: a rectilinear eye buffer per eye (the SDK's asymmetric frustum from
// DefaultEyeFov), one ray per texel centre, traced with the same scene code. Texel row 0 = top (+up).
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#include "counters.glsl"
#include "camera.glsl"
#include "trace.glsl"

layout(rgba16f, binding = 0) uniform writeonly image2D u_eye_buffer;
uniform int u_eye;
uniform ivec2 u_size;      // eye-buffer texels (1182 x 1461 at density 1.0)
uniform vec4 u_fov_eye;    // left, right, up, down tan half-angles of this eye

void main() {
    counters_begin();
    ivec2 t = ivec2(gl_GlobalInvocationID.xy);
    if (t.x < u_size.x && t.y < u_size.y) {
        vec2 uv = (vec2(t) + 0.5) / vec2(u_size);
        vec2 tan_xy = vec2(-u_fov_eye.x + uv.x * (u_fov_eye.x + u_fov_eye.y),
                           u_fov_eye.z - uv.y * (u_fov_eye.z + u_fov_eye.w));
        vec3 d = normalize(u_head * normalize(vec3(tan_xy, -1.0)));
        Hit first;
        vec3 col = radiance(u_eye_pos[u_eye], d, first);
        imageStore(u_eye_buffer, t, vec4(col, 1.0));
        counters_add(u_eye, ctr_primary(0, 1), 1u);
    }
    counters_add(u_eye, CTR_SHADOW, g_shadow_rays);
    counters_add(u_eye, CTR_REFLECTION, g_reflection_rays);
    counters_flush();
}
