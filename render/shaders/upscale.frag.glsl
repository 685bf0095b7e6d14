// Render scale > 1: every display pixel from the grid the frame was traced on, as a fragment pass (the
// rasteriser fills a full-resolution target at a fraction of a compute pass's cost on llvmpipe).
// Grid pixel g of an eye saw the rays of display point (g + 0.5) * u_scale (Hmd.at_scale), so display
// pixel q sits at grid texel coordinate (q + 0.5) / u_scale; the sampler's linear filter blends the 4
// grid pixels around it, clamped inside its own eye so nothing bleeds across the centre line. Works in
// display values (after the tonemap). Masked grid pixels are (0, 0, 0, 0) (GRID_OUT), so rgb / alpha
// renormalises the weights over the shown ones. With the SDK FOV, display pixels outside the
// full-resolution mask stay black; a shown pixel with no shown grid pixel around it takes the mean of
// the shown ones nearby (coarser mip levels), else it is a hole (counted).
#include "counter_slots.glsl"

out vec4 f_color;
uniform sampler2D u_grid_tex;   // the grid's rgba8 output, linear filter, row 0 = top like the output
uniform ivec2 u_grid;           // grid viewport per eye (480 x 540 at scale 2)
uniform ivec2 u_viewport;       // display viewport per eye (960 x 1080)
uniform float u_scale;          // display pixels per grid pixel
#ifdef FOV_SDK
uniform usampler2D u_fov_mask;  // display pixels shown (render/raycount.py fov_mask)
#endif

void main() {
    ivec2 fb = ivec2(gl_FragCoord.xy);  // output texel: framebuffer row y is texture row y
#ifdef FOV_SDK
    if (texelFetch(u_fov_mask, fb, 0).r == 0u) {
        f_color = vec4(0.0, 0.0, 0.0, 1.0);
        return;
    }
#endif
    int eye = fb.x >= u_viewport.x ? 1 : 0;
    vec2 size = vec2(2 * u_grid.x, u_grid.y);
    float x0 = float(eye * u_grid.x);
    vec2 u = (vec2(fb.x - eye * u_viewport.x, fb.y) + 0.5) / u_scale;  // eye-local grid texel units
    vec2 lo = vec2(x0 + 0.5, 0.5), hi = vec2(x0 + float(u_grid.x) - 0.5, float(u_grid.y) - 0.5);
    vec4 s = textureLod(u_grid_tex, clamp(u + vec2(x0, 0.0), lo, hi) / size, 0.0);
    if (s.a > 1e-3) {
        f_color = vec4(s.rgb / s.a, 1.0);
        return;
    }
    // At the FOV edge: the shown grid pixels of the 2 x 2, then 4 x 4 neighbourhood (the premultiplied
    // mip levels of the grid's output, built for the SDK FOV), else a hole.
    for (float level = 1.0; level <= 2.0; level += 1.0) {
        s = textureLod(u_grid_tex, clamp(u + vec2(x0, 0.0), lo, hi) / size, level);
        if (s.a > 1e-3) {
            f_color = vec4(s.rgb / s.a, 1.0);
            return;
        }
    }
    f_color = vec4(0.0, 0.0, 0.0, 1.0);
    atomicAdd(counters[eye * CTR_PER_EYE + CTR_HOLES], 1u);
}
