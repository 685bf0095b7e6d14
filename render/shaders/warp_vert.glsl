// Conventional baseline, step 2: the SDK-style distortion mesh (render/distortion_mesh.py DistortionMesh). Each
// vertex carries its framebuffer position, the three channels' eye-buffer UVs (v down) and the SDK's
// edge-vignette shade; all are interpolated linearly across each triangle, as in the SDK.
in vec2 in_pos_px;     // framebuffer pixels, row 0 at the top
in vec2 in_uv_r;
in vec2 in_uv_g;
in vec2 in_uv_b;
in float in_shade;
out vec2 v_uv_r;
out vec2 v_uv_g;
out vec2 v_uv_b;
out float v_shade;
uniform vec2 u_framebuffer;   // 1920, 1080

void main() {
    // Framebuffer row y lands in texture row y, so the output keeps row 0 at the top.
    vec2 ndc = in_pos_px / u_framebuffer * 2.0 - 1.0;
    gl_Position = vec4(ndc, 0.0, 1.0);
    v_uv_r = in_uv_r;
    v_uv_g = in_uv_g;
    v_uv_b = in_uv_b;
    v_shade = in_shade;
}
