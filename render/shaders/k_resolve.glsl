// HDR -> rgba8 output (row 0 = top), black outside the FOV mask; counts holes. Used for chroma resample
// (full mode: the traced image; sampled modes: k_reconstruct's output).
// CHROMA_RESAMPLE: the HDR image holds green-tan rays; R and B are read bilinearly at the display points
// whose green ray has this pixel's R / B tan-angle (k_lens_lut.glsl), so chromatic aberration is
// corrected without extra rays (a display-resolution version of the SDK warp's per-channel taps).
// GUARD: where a tap's footprint leaves the valid image (the panel edge, the SDK FOV mask) the uploaded
// guard map (render/raycount.py guard_map) says so per channel, and that channel's own ray, traced by
// k_guard.glsl before this pass, is used instead: a guard band, so resample stays exact at the edge
// instead of clamping onto wrong texels.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#include "lens.glsl"
#include "sampling.glsl"
#include "counters.glsl"
#include "tonemap.glsl"
#ifdef GUARD
layout(r8ui, binding = 7) uniform readonly uimage2D u_guard;    // bit 0: R, bit 1: B traced their own ray
layout(rg32f, binding = 8) uniform readonly image2D u_guard_rad;  // their radiance (k_guard.glsl)
#endif

layout(rgba32f, binding = 0) uniform readonly image2D u_hdr;
#ifdef HISTORY_IN
// temporal accumulation's history (k_accum.glsl): alpha = its frames, 0 where not displayed
#define IS_VALID(v) ((v).a > 0.0)
#else
#define IS_VALID(v) ((v).a == float(u_frame_tag))
#endif
layout(rgba8, binding = 2) uniform writeonly image2D u_out;

#ifdef CHROMA_RESAMPLE
layout(rgba32f, binding = 6) uniform readonly image2D u_lut2;   // source points of R, B

#ifdef ALL_VALID
// Full panel: every texel was traced this frame, so the sampler's bilinear filter can do the taps.
uniform sampler2D u_hdr_tex;

float tap(vec2 s, int eye, int channel, float fallback) {
    float x0 = float(eye * u_viewport.x);
    vec2 c = clamp(s, vec2(x0 + 0.5, 0.5), vec2(x0 + float(u_viewport.x) - 0.5, float(u_viewport.y) - 0.5));
    return texture(u_hdr_tex, c / vec2(2 * u_viewport.x, u_viewport.y))[channel];
}
#else

// Bilinear tap of one channel at framebuffer point s, inside this eye's viewport, valid texels only.
float tap(vec2 s, int eye, int channel, float fallback) {
    vec2 x = s - 0.5;
    vec2 lo = vec2(float(eye * u_viewport.x), 0.0);
    vec2 hi = lo + vec2(u_viewport) - 1.0;
    x = clamp(x, lo, hi);
    ivec2 i0 = ivec2(floor(x));
    vec2 f = x - vec2(i0);
    ivec2 i1 = min(i0 + 1, ivec2(hi));
    float acc = 0.0, wsum = 0.0;
    vec4 v;
    float w;
    v = imageLoad(u_hdr, i0);                  w = (1.0 - f.x) * (1.0 - f.y);
    if (IS_VALID(v)) { acc += w * v[channel]; wsum += w; }
    v = imageLoad(u_hdr, ivec2(i1.x, i0.y));   w = f.x * (1.0 - f.y);
    if (IS_VALID(v)) { acc += w * v[channel]; wsum += w; }
    v = imageLoad(u_hdr, ivec2(i0.x, i1.y));   w = (1.0 - f.x) * f.y;
    if (IS_VALID(v)) { acc += w * v[channel]; wsum += w; }
    v = imageLoad(u_hdr, i1);                  w = f.x * f.y;
    if (IS_VALID(v)) { acc += w * v[channel]; wsum += w; }
    return wsum > 1e-6 ? acc / wsum : fallback;
}
#endif
#endif

void main() {
    counters_begin();
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 q = ivec2(gl_GlobalInvocationID.xy);
    if (q.x < u_viewport.x && q.y < u_viewport.y) {
        ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
        vec3 c = vec3(0.0);
        float alpha = MASKED_ALPHA;
        if (displayed(q, eye)) {
            alpha = 1.0;
            vec4 v = imageLoad(u_hdr, fb);
            if (IS_VALID(v)) {
#ifdef CHROMA_RESAMPLE
                vec4 src = imageLoad(u_lut2, fb);
#ifdef GUARD
                uint guard = imageLoad(u_guard, fb).r;
                vec2 own = guard != 0u ? imageLoad(u_guard_rad, fb).xy : vec2(0.0);
                v.r = (guard & 1u) != 0u ? own.x : tap(src.xy, eye, 0, v.r);
                v.b = (guard & 2u) != 0u ? own.y : tap(src.zw, eye, 2, v.b);
#else
                v.r = tap(src.xy, eye, 0, v.r);
                v.b = tap(src.zw, eye, 2, v.b);
#endif
#endif
                c = tonemap(v.rgb);
            } else {
                counters_add(eye, CTR_HOLES, 1u);
            }
        }
        imageStore(u_out, fb, vec4(c, alpha));
    }
    counters_flush();
}
