// Linear radiance -> display value in [0, 1]: clamp, then the sRGB transfer curve (approximated by
// gamma 1/2.2). Non-finite input (never expected) maps to black.
vec3 tonemap(vec3 c) {
    if (!all(lessThan(abs(c), vec3(1e30)))) return vec3(0.0);
    return pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2));  // base >= 0, exponent > 0: defined everywhere
}
