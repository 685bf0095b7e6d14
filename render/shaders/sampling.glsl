// Shared sampling geometry (docs/render.md "Sampling tiers"): per-eye viewports, the 4x4-block tier map
// and the FOV mask. Eye-local pixel q (0..959, 0..1079); framebuffer x = q.x + eye * 960.
uniform ivec2 u_viewport;           // 960, 1080
uniform int u_frame_tag;            // written into HDR alpha: marks values valid for this frame

#ifdef SAMPLED
layout(r8ui, binding = 1) uniform readonly uimage2D u_tiers;  // (bx + eye * blocks_x, by) -> tier 0..2
int block_tier(ivec2 q, int eye) {
    ivec2 b = q >> 2;
    return int(imageLoad(u_tiers, ivec2(b.x + eye * (u_viewport.x >> 2), b.y)).r);
}
#endif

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
