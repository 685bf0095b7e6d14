// Per-pixel lens table, rebuilt when the lens settings change (the SDK compute path's "pins" at 1 px):
// the R, G, B tan-angles of every pixel centre from lens.glsl, and for "chroma resample" the display
// points whose green ray carries the R and B tan-angles. Frames then read instead of re-evaluating.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#include "lens.glsl"

layout(rgba32f, binding = 4) uniform writeonly image2D u_lut0;   // tan_g.xy, tan_r.xy
layout(rgba32f, binding = 5) uniform writeonly image2D u_lut1;   // tan_b.xy, -, -
layout(rgba32f, binding = 6) uniform writeonly image2D u_lut2;   // source point of R.xy, of B.xy
uniform ivec2 u_viewport;

void main() {
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 q = ivec2(gl_GlobalInvocationID.xy);
    if (q.x >= u_viewport.x || q.y >= u_viewport.y) return;
    ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
    vec2 p = vec2(fb) + 0.5;
    vec2 tr, tg, tb;
    lens_forward(p, eye, tr, tg, tb);
    imageStore(u_lut0, fb, vec4(tg, tr));
    imageStore(u_lut1, fb, vec4(tb, 0.0, 0.0));
    vec2 d = vec2(p.x - u_model_centre_px[eye].x, u_model_centre_px[eye].y - p.y) / u_px_per_tan;
    vec3 f = chroma_factors(dot(d, d));
    imageStore(u_lut2, fb, vec4(lens_source_point(p, eye, f.x), lens_source_point(p, eye, f.z)));
}
