// Ray-box (slabs). Zero direction components use a tiny signed stand-in so 1/d stays finite and
// (bound - o) * inv never becomes 0 * inf = NaN. Returns the entry axis for the normal.
vec3 safe_inverse(vec3 d) {
    vec3 s = vec3(d.x >= 0.0 ? 1.0 : -1.0, d.y >= 0.0 ? 1.0 : -1.0, d.z >= 0.0 ? 1.0 : -1.0);
    return 1.0 / (s * max(abs(d), vec3(1e-20)));
}

bool hit_box(vec3 o, vec3 inv, vec3 lo, vec3 hi, float t_min, inout float t_best, out vec3 n) {
    vec3 ta = (lo - o) * inv;
    vec3 tb = (hi - o) * inv;
    vec3 tn = min(ta, tb);
    vec3 tf = max(ta, tb);
    float t_near = max(max(tn.x, tn.y), tn.z);
    float t_far = min(min(tf.x, tf.y), tf.z);
    if (t_near > t_far || t_far <= t_min) {
        return false;
    }
    bool inside = t_near <= t_min;
    float t = inside ? t_far : t_near;
    if (t >= t_best) {
        return false;
    }
    t_best = t;
    vec3 tsel = inside ? tf : tn;
    float m = inside ? t_far : t_near;
    vec3 axis = vec3(equal(tsel, vec3(m)));
    if (axis.x > 0.0) axis = vec3(1.0, 0.0, 0.0);
    else if (axis.y > 0.0) axis = vec3(0.0, 1.0, 0.0);
    else axis = vec3(0.0, 0.0, 1.0);
    // the normal faces the incoming ray: -sign(inv) on the entry axis
    n = -axis * sign(inv);
    return true;
}
