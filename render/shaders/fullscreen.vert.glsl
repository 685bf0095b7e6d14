// One triangle that covers the whole target, no vertex buffer (3 vertices): the presentation pass and
// the render-scale upscale (upscale.frag.glsl).
void main() {
    vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
