// Temporal accumulation (render/temporal.py, docs/render.md "Temporal accumulation"). Per display pixel:
// this frame's jittered sample (k_trace.glsl with JITTER) is blended into the history, which is fetched
// where the same surface point was in the previous frame. Reprojection: the pixel-centre green ray, cast
// to the nearest first-hit distance of the pixel and its 4 neighbours (Karis 2014, "High Quality Temporal
// Supersampling", SIGGRAPH course: foreground edges move with the foreground), gives a world point
// (a miss: a direction at infinity, where rotation alone moves it); the previous pose and eye position
// take it back to a tan-angle, and the lens model's inverse radius (a table of the float64
// Hmd.inverse_radius) to the previous frame's display point. Rejection: the history is clamped to the
// colour range of this frame's samples at the pixel and its 4 neighbours (Karis 2014), so a disoccluded or changed pixel cannot keep
// a colour its neighbourhood no longer has (no ghosts); a point that was off the eye's viewport, not
// displayed, or behind the previous eye starts afresh. Blend weight 1 / n for the n-th frame of a
// pixel's history, n capped at u_max_frames (then an exponential average).
// SPARSE (adaptive / foveated / matched): u_hdr holds only the pixels traced this frame (alpha = frame tag,
// one per k x k cell at u_cell_offset), u_recon their bilinear reconstruction. A traced pixel blends as
// above, n counting traced samples only (history alpha = 1 + n); an untraced one keeps its reprojected
// history once it holds a traced sample (n >= 1), else takes the reconstruction. The clamp range is the
// reconstruction at the pixel and its 8 neighbours k pixels away (the lattice's scale; the 1-pixel cross
// of an interpolated image spans almost nothing); the depth, the nearest traced hit among the 4 lattice
// points around the pixel. u_still (the pose bitwise equal to the last one): the history is read in place
// and not clamped, so k^2 still frames give every pixel its own ray.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;

#ifdef SPARSE
#define SAMPLED
#endif
#include "lens.glsl"
#include "sampling.glsl"
#include "camera.glsl"

// this frame's samples; alpha: the hit distance, -1 a miss, -2 not displayed (k_trace.glsl, JITTER)
layout(rgba32f, binding = 0) uniform readonly image2D u_hdr;
layout(rgba32f, binding = 4) uniform readonly image2D u_lut0;        // tan_g at the pixel centre
layout(rgba32f, binding = 10) uniform readonly image2D u_hist_prev;  // rgb history, alpha: its frames n
layout(rgba32f, binding = 12) uniform writeonly image2D u_hist_out;  // alpha: frames, 0 not displayed

uniform sampler2D u_hist_tex;     // the same previous history, filtered (the Catmull-Rom taps)
uniform sampler2D u_inv_radius;  // green r(T) (centre-tan units), T = (i / (n - 1)) u_inv_t_max, i < n
uniform float u_inv_t_max;
uniform int u_inv_n;
uniform mat3 u_prev_head;        // the previous frame's head -> world rotation
uniform vec3 u_prev_eye_pos[2];  // and its world eye positions
uniform int u_history_valid;     // 0: first frame after a reset (nothing to reproject)
uniform float u_max_frames;
#ifdef SPARSE
layout(rgba32f, binding = 7) uniform readonly image2D u_recon;  // alpha: tag, -1 a hole, 0 not displayed
layout(rg32f, binding = 9) uniform readonly image2D u_depth;    // traced: (hit distance or -1, tag)
uniform ivec2 u_cell_offset;  // this frame's traced pixel of each 4 x 4 cell (temporal.cell_offset)
uniform int u_still;
#endif

bool in_eye(ivec2 q) {
    return q.x >= 0 && q.y >= 0 && q.x < u_viewport.x && q.y < u_viewport.y;
}

// Eye-frame direction of the previous frame -> its framebuffer point (the radial model's inverse).
bool previous_point(vec3 dp, int eye, out vec2 p) {
    p = vec2(0.0);
    if (!(dp.z < -1e-6)) return false;  // at or behind the previous eye's image plane
    vec2 t = dp.xy / -dp.z;
    float T = length(t);
    if (!(T < u_inv_t_max)) return false;  // beyond the panel's farthest corner
    float u = T / u_inv_t_max * float(u_inv_n - 1);
    float r = texture(u_inv_radius, vec2((u + 0.5) / float(u_inv_n), 0.5)).r;
    vec2 d = T > 0.0 ? t * (r / T) : vec2(0.0);
    vec2 c = u_model_centre_px[eye];
    p = vec2(c.x + d.x * u_px_per_tan, c.y - d.y * u_px_per_tan);
    return true;
}

// Catmull-Rom weights of texels i0 - 1 .. i0 + 2 at fraction f (tension 0.5).
void catmull_rom(vec2 f, out vec2 w0, out vec2 w1, out vec2 w2, out vec2 w3) {
    w0 = f * (-0.5 + f * (1.0 - 0.5 * f));
    w1 = 1.0 + f * f * (-2.5 + 1.5 * f);
    w2 = f * (0.5 + f * (2.0 - 1.5 * f));
    w3 = f * f * (-0.5 + 0.5 * f);
}

// History at framebuffer point p of this eye. Where the 4 x 4 texels around p all hold a history
// (inside the eye; with FOV_SDK the footprint's corners displayed: the mask region is convex), a
// Catmull-Rom filter, which keeps the history sharp under repeated resampling (bilinear blurs it a
// little more every frame), in the 5 bilinear taps of Jimenez 2016 ("Filmic SMAA", SIGGRAPH course;
// the 4 corner texels, whose weights are smallest, dropped and the rest renormalised). Elsewhere
// bilinear over the texels that hold one. False where too little of the footprint has a history.
bool history_at(vec2 p, int eye, out vec3 col, out float frames) {
    col = vec3(0.0);
    frames = 0.0;
    vec2 x = p - 0.5 - vec2(float(eye * u_viewport.x), 0.0);  // eye-local texel coordinates
    ivec2 i0 = ivec2(floor(x));
    vec2 f = x - vec2(i0);
    bool full = in_eye(i0 - 1) && in_eye(i0 + 2);
#ifdef FOV_SDK
    full = full && displayed(i0 - 1, eye) && displayed(i0 + 2, eye) && displayed(ivec2(i0.x - 1, i0.y + 2), eye)
        && displayed(ivec2(i0.x + 2, i0.y - 1), eye);
#endif
    if (full) {
        vec2 w0, w1, w2, w3;
        catmull_rom(f, w0, w1, w2, w3);
        vec2 w12 = w1 + w2;
        vec2 base = vec2(i0) + 0.5 + vec2(float(eye * u_viewport.x), 0.0);  // texel i0's centre
        vec2 t0 = base - 1.0, t3 = base + 2.0, t12 = base + w2 / w12;
        vec2 inv = 1.0 / vec2(2 * u_viewport.x, u_viewport.y);
        vec4 acc = texture(u_hist_tex, vec2(t12.x, t0.y) * inv) * (w12.x * w0.y)
                 + texture(u_hist_tex, vec2(t0.x, t12.y) * inv) * (w0.x * w12.y)
                 + texture(u_hist_tex, t12 * inv) * (w12.x * w12.y)
                 + texture(u_hist_tex, vec2(t3.x, t12.y) * inv) * (w3.x * w12.y)
                 + texture(u_hist_tex, vec2(t12.x, t3.y) * inv) * (w12.x * w3.y);
        float wsum = w12.x * w0.y + w0.x * w12.y + w12.x * w12.y + w3.x * w12.y + w12.x * w3.y;
        acc /= wsum;  // > 0: the centre tap's weight alone is >= 1
        col = max(acc.rgb, vec3(0.0));
        frames = acc.a;
        return true;
    }
    float wsum = 0.0;
    for (int k = 0; k < 4; ++k) {
        ivec2 o = ivec2(k & 1, k >> 1);
        ivec2 q = i0 + o;
        if (!in_eye(q)) continue;
        vec4 h = imageLoad(u_hist_prev, ivec2(q.x + eye * u_viewport.x, q.y));
        if (!(h.a > 0.0)) continue;
        float w = (o.x == 1 ? f.x : 1.0 - f.x) * (o.y == 1 ? f.y : 1.0 - f.y);
        col += w * h.rgb;
        frames += w * h.a;
        wsum += w;
    }
    if (wsum < 0.5) return false;  // mostly off the history: start afresh
    col /= wsum;
    frames /= wsum;
    return true;
}

// This frame's world direction of the pixel's green ray, cast to distance z (a miss: at infinity),
// in the previous eye's frame.
vec3 previous_dir(ivec2 fb, int eye, float z) {
    vec3 dw = u_head * tan_to_dir(imageLoad(u_lut0, fb).xy);
    vec3 v = z > 0.0 ? u_eye_pos[eye] + dw * z - u_prev_eye_pos[eye] : dw;
    return transpose(u_prev_head) * v;
}

#ifdef SPARSE
void main_sparse(ivec2 q, int eye, ivec2 fb) {
    vec4 r = imageLoad(u_recon, fb);
    if (r.a == 0.0) {  // not displayed
        imageStore(u_hist_out, fb, vec4(0.0));
        return;
    }
    vec4 me = imageLoad(u_hdr, fb);
    bool traced = me.a == float(u_frame_tag);
    int tier = block_tier(q, eye);
    int k = tier == 3 ? 1 : 1 << tier;  // tier 3 traces every pixel
    vec3 c = traced ? me.rgb : r.rgb;
    vec3 lo = c, hi = c;
    for (int j = -1; j <= 1; ++j) {
        for (int i = -1; i <= 1; ++i) {
            ivec2 n = q + k * ivec2(i, j);
            if (!in_eye(n)) continue;
            vec4 v = imageLoad(u_recon, ivec2(n.x + eye * u_viewport.x, n.y));
            if (!(v.a > 0.0)) continue;
            lo = min(lo, v.rgb);
            hi = max(hi, v.rgb);
        }
    }
    ivec2 base = q - ((q - (u_cell_offset & (k - 1))) & (k - 1));  // the traced lattice point at or above-left
    float z = -1.0;
    for (int m = 0; m < 4; ++m) {
        ivec2 p = base + k * ivec2(m & 1, m >> 1);
        if (!in_eye(p)) continue;
        vec2 d = imageLoad(u_depth, ivec2(p.x + eye * u_viewport.x, p.y)).xy;
        if (d.y == float(u_frame_tag) && d.x > 0.0 && (z <= 0.0 || d.x < z)) z = d.x;
    }
    vec3 outc = c;
    float n = traced ? 1.0 : 0.0;
    if (u_history_valid != 0) {
        vec3 hist;
        float hn;
        bool ok;
        vec2 p;
        if (u_still != 0) {
            vec4 h = imageLoad(u_hist_prev, fb);
            ok = h.a > 0.0;
            hist = h.rgb;
            hn = h.a;
        } else {
            ok = previous_point(previous_dir(fb, eye, z), eye, p) && history_at(p, eye, hist, hn);
            hist = clamp(hist, lo, hi);
        }
        hn -= 1.0;  // alpha: 1 + the traced samples
        if (ok && traced) {
            n = min(max(hn, 0.0) + 1.0, u_max_frames);
            outc = mix(hist, c, 1.0 / n);
        } else if (ok && hn >= 0.5) {
            n = hn;
            outc = hist;
        }
    }
    if (!traced && n == 0.0 && r.a < 0.0) {  // a hole, and no history: the resolve counts it
        imageStore(u_hist_out, fb, vec4(0.0));
        return;
    }
    imageStore(u_hist_out, fb, vec4(outc, 1.0 + n));
}
#endif

void main() {
    int eye = int(gl_GlobalInvocationID.z);
    ivec2 q = ivec2(gl_GlobalInvocationID.xy);
    if (!in_eye(q)) return;
    ivec2 fb = ivec2(q.x + eye * u_viewport.x, q.y);
#ifdef SPARSE
    main_sparse(q, eye, fb);
#else
    vec4 me = imageLoad(u_hdr, fb);
    if (me.a < -1.5) {  // not displayed
        imageStore(u_hist_out, fb, vec4(0.0));
        return;
    }
    vec3 c = me.rgb;
    vec3 lo = c, hi = c;
    float z = me.a;
    ivec2 x0 = ivec2(eye * u_viewport.x, 0), x1 = x0 + u_viewport - 1;
    const ivec2 cross[4] = ivec2[4](ivec2(-1, 0), ivec2(1, 0), ivec2(0, -1), ivec2(0, 1));
    for (int k = 0; k < 4; ++k) {
        vec4 v = imageLoad(u_hdr, clamp(fb + cross[k], x0, x1));  // the eye's edge repeats
        if (v.a < -1.5) continue;
        lo = min(lo, v.rgb);
        hi = max(hi, v.rgb);
        if (v.a > 0.0 && (z <= 0.0 || v.a < z)) z = v.a;  // the nearest hit (a miss is farthest)
    }
    vec3 outc = c;
    float frames = 1.0;
    if (u_history_valid != 0) {
        vec3 dp = previous_dir(fb, eye, z);
        vec2 p;
        vec3 hist;
        float n;
        if (previous_point(dp, eye, p) && history_at(p, eye, hist, n)) {
            frames = min(n + 1.0, u_max_frames);
            outc = mix(clamp(hist, lo, hi), c, 1.0 / frames);
        }
    }
    imageStore(u_hist_out, fb, vec4(outc, frames));  // also the resolve's input (k_resolve.glsl HISTORY_IN)
#endif
}
