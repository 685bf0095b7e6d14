// One bilinear tap per channel into the eye buffer at that channel's UV; black outside the buffer.
#include "tonemap.glsl"
in vec2 v_tan_r;
in vec2 v_tan_g;
in vec2 v_tan_b;
out vec4 f_color;
uniform sampler2D u_eye_buffer;
uniform vec4 u_fov_eye;   // left, right, up, down

vec2 tan_to_uv(vec2 t) {
    return vec2((t.x + u_fov_eye.x) / (u_fov_eye.x + u_fov_eye.y),
                (u_fov_eye.z - t.y) / (u_fov_eye.z + u_fov_eye.w));
}

float tap(vec2 t, int channel) {
    vec2 uv = tan_to_uv(t);
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) return 0.0;
    return texture(u_eye_buffer, uv)[channel];
}

void main() {
    vec3 c = vec3(tap(v_tan_r, 0), tap(v_tan_g, 1), tap(v_tan_b, 2));
    f_color = vec4(tonemap(c), 1.0);
}
