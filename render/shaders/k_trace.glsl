// Primary rays straight through the lens model. Full mode: one invocation per pixel. SAMPLED (adaptive,
// foveated): one invocation per 4x4 block, tracing the top-left pixel of each k x k cell of its tier
// (neighbouring invocations run the same tier, so SIMD lanes stay coherent). Writes linear radiance into
// the HDR image with alpha = the frame tag (marks "traced this frame" for reconstruction).
// Defines: SAMPLED (tier 3, the matched mode's: every pixel with 2 x 2 stratified rays), FOV_SDK, CHROMA_RGB, SPP_N (stratified n x n sub-samples per pixel, reference),
// DIRECT_OUT (full mode: tonemap straight into the output, no resolve pass), AOV (write ray origins /
// directions / depth / ids / triangle indices; AOV_WORLD: directions in world space), HAS_* scene
// features. JITTER (temporal accumulation, render/temporal.py): the one ray per pixel goes through
// fb + 0.5 + u_jitter (lens.glsl evaluated there), and the HDR alpha holds the green ray's first-hit
// distance (-1 on a miss; -2 at a pixel not displayed) for k_accum.glsl's reprojection. CELL_OFFSET
// (SAMPLED with temporal accumulation): each k x k cell traces pixel u_cell_offset % k instead of its
// top-left one, and the green ray's first-hit distance goes to u_depth with the frame tag. With one sample per pixel the tan-angles come from the
// per-pixel lens table (k_lens_lut.glsl, the same lens model); sub-samples evaluate lens.glsl directly.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#include "lens.glsl"
#include "sampling.glsl"
#include "counters.glsl"
#include "camera.glsl"
#include "trace.glsl"

layout(rgba32f, binding = 0) uniform image2D u_hdr;
layout(rgba32f, binding = 4) uniform readonly image2D u_lut0;   // tan_g, tan_r
layout(rgba32f, binding = 5) uniform readonly image2D u_lut1;   // tan_b
#ifdef DIRECT_OUT
#include "tonemap.glsl"
layout(rgba8, binding = 2) uniform writeonly image2D u_out;
#endif

#ifdef AOV
layout(std430, binding = 6) buffer RayDirBuf { float aov_raydir[]; };   // [1080][1920][3 ch][3]
layout(std430, binding = 7) buffer DepthBuf { float aov_depth[]; };     // [1080][1920][3 ch]
layout(std430, binding = 8) buffer IdBuf { int aov_id[]; };             // [1080][1920][3 ch]
layout(std430, binding = 13) buffer OriginBuf { float aov_origin[]; };  // [1080][1920][3 ch][3], world
layout(std430, binding = 14) buffer PrimBuf { int aov_prim[]; };        // [1080][1920][3 ch]
#endif

#ifndef SPP_N
#define SPP_N 1
#endif

#ifdef CELL_OFFSET
uniform ivec2 u_cell_offset;  // in [0, 4)^2 (render/temporal.py cell_offset)
layout(rg32f, binding = 9) uniform writeonly image2D u_depth;
#endif

#ifdef JITTER
uniform vec2 u_jitter;  // this frame's sub-pixel offset, each component in [-0.5, 0.5)
#endif

vec3 trace_channel(vec2 tan_c, int eye, out Hit first) {
    return radiance(u_eye_pos[eye], u_head * tan_to_dir(tan_c), first);  // a rotation keeps it unit
}

// One traced point: eye-local pixel q, counted in `tier`, with n x n stratified sub-samples (SPP_N, or
// 2 in the matched mode's supersampled tier 3).
void trace_point(ivec2 q, int eye, int tier, int n) {
    ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
    vec3 col = vec3(0.0);
    Hit hit_r, hit_g, hit_b;
    vec2 t_r, t_g, t_b;
    for (int sy = 0; sy < n; ++sy) {
        for (int sx = 0; sx < n; ++sx) {
#if defined(JITTER)
            lens_forward(vec2(fb) + 0.5 + u_jitter, eye, t_r, t_g, t_b);
#else
            if (n == 1) {
                vec4 l0 = imageLoad(u_lut0, fb);
                t_g = l0.xy;
                t_r = l0.zw;
#ifdef CHROMA_RGB
                t_b = imageLoad(u_lut1, fb).xy;
#endif
            } else {
                vec2 p = vec2(fb) + (vec2(sx, sy) + 0.5) / float(n);
                lens_forward(p, eye, t_r, t_g, t_b);
            }
#endif
#ifdef CHROMA_RGB
            col.r += trace_channel(t_r, eye, hit_r).r;
            col.g += trace_channel(t_g, eye, hit_g).g;
            col.b += trace_channel(t_b, eye, hit_b).b;
#else
            col += trace_channel(t_g, eye, hit_g);
            hit_r = hit_g;
            hit_b = hit_g;
            t_r = t_g;
            t_b = t_g;
#endif
        }
    }
    col /= float(n * n);
#if defined(JITTER)
    imageStore(u_hdr, fb, vec4(col, hit_g.t < 0.5 * T_MAX ? hit_g.t : -1.0));
#elif defined(DIRECT_OUT)
    imageStore(u_out, fb, vec4(tonemap(col), 1.0));
#else
    imageStore(u_hdr, fb, vec4(col, float(u_frame_tag)));
#endif
#ifdef CELL_OFFSET
    imageStore(u_depth, fb, vec4(hit_g.t < 0.5 * T_MAX ? hit_g.t : -1.0, float(u_frame_tag), 0.0, 0.0));
#endif
    uint rays = uint(n * n);
#ifdef CHROMA_RGB
    counters_add(eye, ctr_primary(tier, 0), rays);
    counters_add(eye, ctr_primary(tier, 1), rays);
    counters_add(eye, ctr_primary(tier, 2), rays);
#else
    counters_add(eye, ctr_primary(tier, 1), rays);
#endif
#ifdef AOV
    int base = fb.y * 2 * u_viewport.x + fb.x;
    vec3 dr = tan_to_dir(t_r), dg = tan_to_dir(t_g), db = tan_to_dir(t_b);
#ifdef AOV_WORLD
    dr = u_head * dr;  // the very directions trace_channel casts
    dg = u_head * dg;
    db = u_head * db;
#endif
    vec3 eye_o = u_eye_pos[eye];
    for (int k = 0; k < 3; ++k) {
        aov_raydir[base * 9 + k] = dr[k];
        aov_raydir[base * 9 + 3 + k] = dg[k];
        aov_raydir[base * 9 + 6 + k] = db[k];
        aov_origin[base * 9 + k] = eye_o[k];
        aov_origin[base * 9 + 3 + k] = eye_o[k];
        aov_origin[base * 9 + 6 + k] = eye_o[k];
    }
    aov_prim[base * 3 + 0] = hit_r.prim;
    aov_prim[base * 3 + 1] = hit_g.prim;
    aov_prim[base * 3 + 2] = hit_b.prim;
    aov_depth[base * 3 + 0] = hit_r.t;
    aov_depth[base * 3 + 1] = hit_g.t;
    aov_depth[base * 3 + 2] = hit_b.t;
    aov_id[base * 3 + 0] = hit_r.id;
    aov_id[base * 3 + 1] = hit_g.id;
    aov_id[base * 3 + 2] = hit_b.id;
#endif
}

void main() {
    counters_begin();
    int eye = int(gl_GlobalInvocationID.z);
#ifdef SAMPLED
    ivec2 b = ivec2(gl_GlobalInvocationID.xy);
    if (b.x < (u_viewport.x >> 2) && b.y < (u_viewport.y >> 2)) {
        int tier = block_tier(b * 4, eye);
        int k = tier == 3 ? 1 : 1 << tier;  // tier 3: every pixel, 2 x 2 sub-samples each
        int n = tier == 3 ? 2 : 1;
#ifdef CELL_OFFSET
        ivec2 o = b * 4 + (u_cell_offset & (k - 1));
#else
        ivec2 o = b * 4;
#endif
        for (int y = 0; y < 4; y += k) {
            for (int x = 0; x < 4; x += k) {
                ivec2 q = o + ivec2(x, y);
                if (displayed(q, eye)) trace_point(q, eye, tier, n);
            }
        }
    }
#else
    ivec2 q = ivec2(gl_GlobalInvocationID.xy);
    if (q.x < u_viewport.x && q.y < u_viewport.y) {
        if (displayed(q, eye)) {
            trace_point(q, eye, 0, SPP_N);
        } else {
#ifdef DIRECT_OUT
            imageStore(u_out, ivec2(q.x + eye * u_viewport.x, q.y), vec4(0.0, 0.0, 0.0, MASKED_ALPHA));
#endif
#ifdef JITTER
            imageStore(u_hdr, ivec2(q.x + eye * u_viewport.x, q.y), vec4(0.0, 0.0, 0.0, -2.0));
#endif
        }
    }
#endif
    counters_add(eye, CTR_SHADOW, g_shadow_rays);
    counters_add(eye, CTR_REFLECTION, g_reflection_rays);
    counters_flush();
}
