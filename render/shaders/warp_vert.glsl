// Conventional baseline, step 2: the SDK-style distortion mesh (render/mesh.py). Each vertex carries its
// framebuffer position and the three channel tan-angles; tan-angles are interpolated linearly across
// each triangle, as in the SDK.
in vec2 in_pos_px;     // framebuffer pixels, row 0 at the top
in vec2 in_tan_r;
in vec2 in_tan_g;
in vec2 in_tan_b;
out vec2 v_tan_r;
out vec2 v_tan_g;
out vec2 v_tan_b;
uniform vec2 u_framebuffer;   // 1920, 1080

void main() {
    // Framebuffer row y lands in texture row y, so the output keeps row 0 at the top.
    vec2 ndc = in_pos_px / u_framebuffer * 2.0 - 1.0;
    gl_Position = vec4(ndc, 0.0, 1.0);
    v_tan_r = in_tan_r;
    v_tan_g = in_tan_g;
    v_tan_b = in_tan_b;
}
