// Reconstruction for adaptive / foveated, one invocation per 4x4 block. The HDR image holds only this
// frame's traced samples (alpha == frame tag), on nested lattices: spacing 4 points are always traced
// (unless masked), spacing 2 points in tier <= 1 blocks, every pixel in tier 0 blocks.
//   1. the block's 4 corners (spacing-4 points, right/bottom ones in the neighbours),
//   2. its 3 x 3 spacing-2 points: traced, or bilinear between the corners,
//   3. every pixel: traced, or bilinear between the spacing-2 points of its 2 x 2 cell.
// A coarse block next to a finer one thus uses the finer block's samples on their shared edge (the
// neighbour traced them): continuous across tier borders, no seams. Points outside the eye or masked drop
// out and the weights are renormalised; a displayed pixel with no valid input is a hole (counted).
// Reads only traced samples and writes elsewhere, so blocks never race. CUBIC (RenderSettings.reconstruct):
// steps 1-3 are k_reconstruct_cubic.glsl's two Catmull-Rom passes, which leave each filled pixel in the HDR
// image with alpha = -frame tag; this pass only writes the result out. Without RESAMPLE_OUT the result is
// tonemapped into the output; with it, it goes to an HDR image (alpha = tag) for the resample resolve or
// the temporal accumulation. CELL_OFFSET (temporal accumulation): the lattices are shifted by
// u_cell_offset (k_trace.glsl), so invocation b fills the shifted block at 4 (b - 1) + u_cell_offset, one
// extra block per axis covering the eye's top and left edge; pixels outside the eye are skipped.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#define SAMPLED
#include "lens.glsl"
#include "sampling.glsl"
#include "counters.glsl"
#include "tonemap.glsl"

layout(rgba32f, binding = 0) uniform readonly image2D u_hdr;
#ifdef CELL_OFFSET
uniform ivec2 u_cell_offset;
#endif
#ifdef RESAMPLE_OUT
layout(rgba32f, binding = 7) uniform writeonly image2D u_recon;
#else
layout(rgba8, binding = 2) uniform writeonly image2D u_out;
#endif

// (rgb, 1) for a sample traced this frame inside the eye viewport, else 0.
vec4 sample_at(ivec2 q, int eye) {
    if (q.x < 0 || q.y < 0 || q.x >= u_viewport.x || q.y >= u_viewport.y) return vec4(0.0);
    vec4 v = imageLoad(u_hdr, ivec2(q.x + eye * u_viewport.x, q.y));
    return (v.a == float(u_frame_tag)) ? vec4(v.rgb, 1.0) : vec4(0.0);
}

// Bilinear between four weighted values (w in .a), renormalised over the valid ones.
vec4 blend(vec4 a, vec4 b, vec4 c, vec4 d, vec2 f) {
    vec4 wa = vec4(a.rgb, 1.0) * (a.a * (1.0 - f.x) * (1.0 - f.y));
    vec4 wb = vec4(b.rgb, 1.0) * (b.a * f.x * (1.0 - f.y));
    vec4 wc = vec4(c.rgb, 1.0) * (c.a * (1.0 - f.x) * f.y);
    vec4 wd = vec4(d.rgb, 1.0) * (d.a * f.x * f.y);
    vec4 s = wa + wb + wc + wd;
    return s.a > 1e-6 ? vec4(s.rgb / s.a, 1.0) : vec4(0.0);
}

void main() {
    counters_begin();
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 b = ivec2(gl_GlobalInvocationID.xy);
#ifdef CELL_OFFSET
    if (b.x <= (u_viewport.x >> 2) && b.y <= (u_viewport.y >> 2)) {
        ivec2 o = (b - 1) * 4 + u_cell_offset;
#else
    if (b.x < (u_viewport.x >> 2) && b.y < (u_viewport.y >> 2)) {
        ivec2 o = b * 4;
#endif
#ifndef CUBIC
        vec4 c00 = sample_at(o, eye), c10 = sample_at(o + ivec2(4, 0), eye);
        vec4 c01 = sample_at(o + ivec2(0, 4), eye), c11 = sample_at(o + ivec2(4, 4), eye);
#endif
#ifndef CUBIC
        vec4 g[9];  // spacing-2 points (o + 2 (i, j)), i, j in 0..2
        for (int j = 0; j < 3; ++j) {
            for (int i = 0; i < 3; ++i) {
                vec4 s = sample_at(o + 2 * ivec2(i, j), eye);
                g[j * 3 + i] = s.a > 0.0 ? s : blend(c00, c10, c01, c11, vec2(i, j) * 0.5);
            }
        }
#endif
        for (int y = 0; y < 4; ++y) {
            for (int x = 0; x < 4; ++x) {
                ivec2 q = o + ivec2(x, y);
#ifdef CELL_OFFSET
                if (q.x < 0 || q.y < 0 || q.x >= u_viewport.x || q.y >= u_viewport.y) continue;
#endif
                if (!displayed(q, eye)) {
#ifndef RESAMPLE_OUT
                    imageStore(u_out, ivec2(q.x + eye * u_viewport.x, q.y), vec4(0.0, 0.0, 0.0, MASKED_ALPHA));
#else
                    imageStore(u_recon, ivec2(q.x + eye * u_viewport.x, q.y), vec4(0.0));
#endif
                    continue;
                }
                vec4 v = sample_at(q, eye);
                if (v.a == 0.0) {
                    counters_add(eye, CTR_RECONSTRUCTED, 1u);
#ifdef CUBIC
                    vec4 h = imageLoad(u_hdr, ivec2(q.x + eye * u_viewport.x, q.y));
                    v = h.a == -float(u_frame_tag) ? vec4(h.rgb, 1.0) : vec4(0.0);
#else
                    int i = x >> 1, j = y >> 1;
                    v = blend(g[j * 3 + i], g[j * 3 + i + 1], g[(j + 1) * 3 + i], g[(j + 1) * 3 + i + 1],
                              vec2(x & 1, y & 1) * 0.5);
#endif
                }
                ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
#ifdef RESAMPLE_OUT
                imageStore(u_recon, fb, vec4(v.rgb, v.a > 0.0 ? float(u_frame_tag) : -1.0));
#else
                if (v.a == 0.0) counters_add(eye, CTR_HOLES, 1u);
                imageStore(u_out, fb, vec4(tonemap(v.rgb), 1.0));
#endif
            }
        }
    }
    counters_flush();
}
