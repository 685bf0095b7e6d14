// Linear radiance -> display value in [0, 1]: clamp, then the sRGB transfer curve (approximated by
// gamma 1/2.2). Non-finite input (never expected) maps to black.
// x^(1/2.2) as a polynomial in t = x^(1/4) (two square roots), fitted on [0, 1] by weighted least squares:
// within 0.12 of an 8-bit step of pow() (tests/render/test_render_scale.py holds the bound), at a
// fraction of its cost on llvmpipe, where pow() takes a third of a reconstructed frame.
vec3 tonemap(vec3 c) {
    if (!all(lessThan(abs(c), vec3(1e30)))) return vec3(0.0);
    vec3 t = sqrt(sqrt(clamp(c, 0.0, 1.0)));  // sqrt of a value >= 0: defined everywhere
    return clamp(t * (0.033452 + t * (1.24108 + t * (-0.415351 + t * 0.14125))), 0.0, 1.0);
}

// Alpha of a masked (black) output pixel: 1 on the display; 0 on a scaled grid's output (GRID_OUT), so
// the upscale's linear filter leaves it out of the weights.
#ifdef GRID_OUT
const float MASKED_ALPHA = 0.0;
#else
const float MASKED_ALPHA = 1.0;
#endif
