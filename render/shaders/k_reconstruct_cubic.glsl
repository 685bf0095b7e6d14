// Catmull-Rom fill of one lattice level (RenderSettings.reconstruct = "cubic"), one invocation per 4x4
// block, before k_reconstruct.glsl (CUBIC) writes the result out. SPACING 4: the block's untraced
// spacing-2 points from the spacing-4 lattice; SPACING 2: its remaining untraced pixels from the spacing-2
// lattice (traced, or filled by the SPACING 4 pass). At a lattice cell's midpoint Catmull-Rom is the
// cubic Lagrange interpolant, weights (-1, 9, 9, -1) / 16 per axis (Keys 1981, a = -0.5): exact for
// polynomials up to bicubic. A tap outside the eye viewport, masked, or without a value makes the point
// fall back to bilinear over its cell's valid corners (what the bilinear reconstruction computes there).
// Results are clamped at 0 (radiance; the negative lobes overshoot at edges) and stored with alpha =
// -frame tag. Each pass writes only points off its source lattice and reads only lattice points, so
// blocks never race.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#define SAMPLED
#include "lens.glsl"
#include "sampling.glsl"

#ifndef SPACING
#define SPACING 4
#endif

layout(rgba32f, binding = 0) uniform image2D u_hdr;

// (rgb, 1) for a lattice point with a value this frame inside the eye viewport, else 0.
vec4 tap(ivec2 q, int eye) {
    if (q.x < 0 || q.y < 0 || q.x >= u_viewport.x || q.y >= u_viewport.y) return vec4(0.0);
    vec4 v = imageLoad(u_hdr, ivec2(q.x + eye * u_viewport.x, q.y));
    float tag = float(u_frame_tag);
    return (v.a == tag || v.a == -tag) ? vec4(v.rgb, 1.0) : vec4(0.0);
}

// Per-axis weights of taps base + (i - 1) SPACING, i = 0..3, at offset f (0: on the lattice, 1: midway).
vec4 cubic_w(int f) { return f == 0 ? vec4(0.0, 1.0, 0.0, 0.0) : vec4(-1.0, 9.0, 9.0, -1.0) / 16.0; }
vec4 linear_w(int f) { return f == 0 ? vec4(0.0, 1.0, 0.0, 0.0) : vec4(0.0, 0.5, 0.5, 0.0); }

vec4 fill(ivec2 base, ivec2 f, int eye) {
    vec4 cx = cubic_w(f.x), cy = cubic_w(f.y), lx = linear_w(f.x), ly = linear_w(f.y);
    vec3 cub = vec3(0.0);
    vec4 lin = vec4(0.0);
    bool complete = true;
    for (int j = 0; j < 4; ++j) {
        for (int i = 0; i < 4; ++i) {
            float w = cx[i] * cy[j];
            if (w == 0.0) continue;
            vec4 t = tap(base + ivec2(i - 1, j - 1) * SPACING, eye);
            complete = complete && t.a > 0.0;
            cub += w * t.rgb;
            lin += vec4(t.rgb, 1.0) * (t.a * lx[i] * ly[j]);
        }
    }
    if (complete) return vec4(max(cub, vec3(0.0)), 1.0);
    return lin.a > 1e-6 ? vec4(lin.rgb / lin.a, 1.0) : vec4(0.0);
}

void main() {
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 b = ivec2(gl_GlobalInvocationID.xy);
    if (b.x >= (u_viewport.x >> 2) || b.y >= (u_viewport.y >> 2)) return;
    ivec2 o = b * 4;
    const int STEP = SPACING / 2;  // the points this pass fills lie on the lattice of half its spacing
    for (int y = 0; y < 4; y += STEP) {
        for (int x = 0; x < 4; x += STEP) {
            ivec2 r = ivec2(x, y);
            if (r.x % SPACING == 0 && r.y % SPACING == 0) continue;  // a source lattice point
            ivec2 q = o + r;
            if (!displayed(q, eye)) continue;
            ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
            if (imageLoad(u_hdr, fb).a == float(u_frame_tag)) continue;  // traced
            ivec2 base = o + (r / SPACING) * SPACING;
            vec4 v = fill(base, ivec2(r.x % SPACING != 0 ? 1 : 0, r.y % SPACING != 0 ? 1 : 0), eye);
            if (v.a > 0.0) imageStore(u_hdr, fb, vec4(v.rgb, -float(u_frame_tag)));
        }
    }
}
