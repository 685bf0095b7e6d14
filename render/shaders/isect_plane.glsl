// Ray-plane with a near-parallel guard: |dot(n, d)| below 1e-7 is a miss (t would overflow or be noise).
bool hit_plane(vec3 o, vec3 d, vec4 no, float t_min, inout float t_best) {
    float denom = dot(no.xyz, d);
    if (abs(denom) < 1e-7) {
        return false;
    }
    float t = (no.w - dot(no.xyz, o)) / denom;
    if (t > t_min && t < t_best) {
        t_best = t;
        return true;
    }
    return false;
}
