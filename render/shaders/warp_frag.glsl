// One bilinear tap per channel into the eye buffer at that channel's UV; black outside the buffer.
#include "tonemap.glsl"
in vec2 v_uv_r;
in vec2 v_uv_g;
in vec2 v_uv_b;
out vec4 f_color;
uniform sampler2D u_eye_buffer;
uniform int u_chroma_rgb;   // 1: a tap per channel at its own UV (SDK chromatic cap); 0: green's UV for all

float tap(vec2 uv, int channel) {
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) return 0.0;
    return texture(u_eye_buffer, uv)[channel];
}

void main() {
    vec3 c = (u_chroma_rgb != 0) ? vec3(tap(v_uv_r, 0), tap(v_uv_g, 1), tap(v_uv_b, 2))
                                 : vec3(tap(v_uv_g, 0), tap(v_uv_g, 1), tap(v_uv_g, 2));
    f_color = vec4(tonemap(c), 1.0);
}
