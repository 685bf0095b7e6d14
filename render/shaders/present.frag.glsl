// Presentation pass: the raycaster's landscape frame (1920 x 1080, texel row 0 = top of the image) onto
// the window's framebuffer, rotated for a portrait panel, letterboxed into `viewport`, and the latency
// tester's FrameID written into the green channel of the framebuffer's four corner pixels (the DK2 reads
// the first pixel of its video signal; which corner of riftd's frame that is depends on how the OS
// rotates the output, and all four corners lie outside the lenses' field of view).
uniform sampler2D frame;
uniform int rotation;      // 0 none, 1 left (90 deg counter-clockwise), 2 right (90 deg clockwise)
uniform ivec4 viewport;    // x, y (from the top-left), width, height of the image area, in pixels
uniform ivec2 fb_size;     // framebuffer width, height
uniform int frame_id;      // 0..255, or -1 for none
uniform bool row0_top;     // texel row 0 holds the top image row

out vec4 colour;

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    bool corner = (px.x == 0 || px.x == fb_size.x - 1) && (px.y == 0 || px.y == fb_size.y - 1);
    // Continuous position inside the viewport, 0..1, top-left origin (GL's window origin is bottom-left).
    vec2 uv = (vec2(gl_FragCoord.x, float(fb_size.y) - gl_FragCoord.y) - vec2(viewport.xy)) / vec2(viewport.zw);
    vec3 rgb = vec3(0.0);
    if (all(greaterThanEqual(uv, vec2(0.0))) && all(lessThan(uv, vec2(1.0)))) {
        vec2 st;  // landscape image coordinates, 0..1, top-left origin
        if (rotation == 1) {
            st = vec2(1.0 - uv.y, uv.x);   // image right edge at the top (first scanned row of the panel)
        } else if (rotation == 2) {
            st = vec2(uv.y, 1.0 - uv.x);   // image left edge at the top
        } else {
            st = uv;
        }
        if (!row0_top) st.y = 1.0 - st.y;
        rgb = texture(frame, st).rgb;
    }
    if (corner && frame_id >= 0) rgb.g = float(frame_id) / 255.0;
    colour = vec4(rgb, 1.0);
}
