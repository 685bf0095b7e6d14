// One bilinear tap per channel into the eye buffer at that channel's UV, times the edge vignette.
// u_edge 1: clamp-to-edge taps (the sampler's CLAMP_TO_EDGE, as the SDK's distortion sampler), 0: black
// outside the buffer. The FOV mask (render/raycount.py fov_mask, row 0 = top like the output) shows
// exactly the pixels whose green tan lies in the DefaultEyeFov rectangle, as the direct sdk-FOV mode does.
#include "tonemap.glsl"
in vec2 v_uv_r;
in vec2 v_uv_g;
in vec2 v_uv_b;
in float v_shade;
out vec4 f_color;
uniform sampler2D u_eye_buffer;
uniform usampler2D u_fov_mask;
uniform int u_chroma_rgb;   // 1: a tap per channel at its own UV (SDK chromatic cap); 0: green's UV for all
uniform int u_edge;
uniform int u_vignette;     // 1: multiply by the mesh's interpolated shade (SDK vignette cap)

float tap(vec2 uv, int channel) {
    if (u_edge == 0 && (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0))))) return 0.0;
    return texture(u_eye_buffer, uv)[channel];
}

void main() {
    if (texelFetch(u_fov_mask, ivec2(gl_FragCoord.xy), 0).r == 0u) discard;  // stays the cleared black
    vec3 c = (u_chroma_rgb != 0) ? vec3(tap(v_uv_r, 0), tap(v_uv_g, 1), tap(v_uv_b, 2))
                                 : vec3(tap(v_uv_g, 0), tap(v_uv_g, 1), tap(v_uv_g, 2));
    float shade = (u_vignette != 0) ? clamp(v_shade, 0.0, 1.0) : 1.0;
    f_color = vec4(tonemap(c) * shade, 1.0);
}
