// The GLSL lens model at arbitrary framebuffer points (tests compare it with render/optics.py there,
// including the exact lens centre and radii far beyond the spline's last knot).
layout(local_size_x = 64) in;

#include "lens.glsl"

layout(std430, binding = 0) readonly buffer Points { vec4 points[]; };   // x, y, eye, -
layout(std430, binding = 1) writeonly buffer Tans { vec2 tans[]; };      // [n][3 channels]
uniform int u_n;

void main() {
    int i = int(gl_GlobalInvocationID.x);
    if (i >= u_n) return;
    vec4 p = points[i];
    vec2 r, g, b;
    lens_forward(p.xy, int(p.z), r, g, b);
    tans[3 * i + 0] = r;
    tans[3 * i + 1] = g;
    tans[3 * i + 2] = b;
}
