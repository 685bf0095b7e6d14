// Ray-sphere in the stable form (discriminant from the perpendicular distance, roots via q and c/q):
// no cancellation for spheres far away (1e5 units) or rays grazing them. d must be unit length.
bool hit_sphere(vec3 o, vec3 d, vec4 cr, float t_min, inout float t_best) {
    vec3 f = o - cr.xyz;
    float b = dot(f, d);
    vec3 perp = f - b * d;
    float r2 = cr.w * cr.w;
    float disc = r2 - dot(perp, perp);
    if (disc < 0.0) {
        return false;
    }
    float q = -b - ((b >= 0.0) ? 1.0 : -1.0) * sqrt(disc);
    if (abs(q) < 1e-30) {
        return false;  // tangent at the origin: both roots 0
    }
    float c = dot(f, f) - r2;
    float t0 = c / q;
    float t1 = q;
    float tn = min(t0, t1);
    float tf = max(t0, t1);
    float t = (tn > t_min) ? tn : tf;
    if (t > t_min && t < t_best) {
        t_best = t;
        return true;
    }
    return false;
}
