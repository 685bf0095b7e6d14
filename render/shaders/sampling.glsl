// Shared sampling geometry (docs/render.md "Sampling tiers"): per-eye viewports, the 4x4-block tier map
// and the nested lattices. Eye-local pixel q (0..959, 0..1079); framebuffer x = q.x + eye * 960.
uniform ivec2 u_viewport;           // 960, 1080
uniform vec4 u_fov[2];              // left, right, up, down tan half-angles per eye
uniform int u_frame_tag;            // written into HDR alpha: marks values valid for this frame

#ifdef SAMPLED
layout(r8ui, binding = 1) uniform readonly uimage2D u_tiers;  // (bx + eye * blocks_x, by) -> tier 0..2
int block_tier(ivec2 q, int eye) {
    ivec2 b = q >> 2;
    return int(imageLoad(u_tiers, ivec2(b.x + eye * (u_viewport.x >> 2), b.y)).r);
}
#endif

// The largest lattice spacing (1, 2 or 4) that q lies on.
int lattice_level(ivec2 q) {
    int m = q.x | q.y;
    if ((m & 3) == 0) return 4;
    if ((m & 1) == 0) return 2;
    return 1;
}

vec2 fb_point(ivec2 q, int eye) {
    return vec2(float(q.x + eye * u_viewport.x) + 0.5, float(q.y) + 0.5);
}

#ifdef FOV_SDK
// Per-pixel SDK FOV mask (1 = green tan inside the DefaultEyeFov rectangle), uploaded from the optics
// reference (render/raycount.py fov_mask) so the GPU's decisions equal the analytic counts bit for bit.
layout(r8ui, binding = 3) uniform readonly uimage2D u_mask;
#endif

// Is the pixel shown (not masked black)?
bool displayed(ivec2 q, int eye) {
#ifdef FOV_SDK
    return imageLoad(u_mask, ivec2(q.x + eye * u_viewport.x, q.y)).r != 0u;
#else
    return true;
#endif
}

// Is a ray traced at q this frame? (full: every displayed pixel; sampled: q on its block's lattice.)
bool traced(ivec2 q, int eye) {
#ifdef SAMPLED
    if ((1 << block_tier(q, eye)) > lattice_level(q)) return false;
#endif
    return displayed(q, eye);
}
