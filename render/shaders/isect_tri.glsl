// Watertight ray/triangle intersection (Woop, Benthin and Wald 2013, "Watertight Ray/Triangle
// Intersection", JCGT 2(1)). The ray is sheared so it runs along +z; the 2-D edge functions U, V, W of the
// projected triangle are then exact in sign for an edge shared by two triangles (the same products, in the
// same order, from the same vertices), so a ray never slips through a shared edge or vertex. A zero edge
// function counts as inside for both orientations, so a ray exactly on a shared edge hits both triangles
// and the closest-hit test keeps one. (The paper recomputes zeros in double precision to sharpen that
// decision; on llvmpipe even the untaken branch costs 2.5x the whole test, and without it no ray is lost,
// at worst one that passes within float rounding of an edge is counted as a hit.) Both faces are hit.

struct TriRay {
    // Rows: e_kx - Sx e_kz, e_ky - Sy e_kz, Sz e_kz (kz the ray's dominant axis, kx/ky swapped to keep
    // the winding): M * (p - o) is the vertex in the sheared ray space, with exact zeros off the two or
    // three axes each row uses, so a vertex maps to the same values in every triangle sharing it.
    mat3 m;
};

TriRay tri_ray(vec3 d) {
    vec3 ad = abs(d);
    int kz = ad.x > ad.y ? (ad.x > ad.z ? 0 : 2) : (ad.y > ad.z ? 1 : 2);
    int kx = kz == 2 ? 0 : kz + 1;
    int ky = kx == 2 ? 0 : kx + 1;
    if (d[kz] < 0.0) {
        int tmp = kx;
        kx = ky;
        ky = tmp;
    }
    vec3 ex = vec3(0.0), ey = vec3(0.0), ez = vec3(0.0);
    ex[kx] = 1.0;
    ey[ky] = 1.0;
    ez[kz] = 1.0;
    float dz = d[kz];  // |d[kz]| >= 1/sqrt(3) for a unit d
    TriRay r;
    r.m = transpose(mat3(ex - (d[kx] / dz) * ez, ey - (d[ky] / dz) * ez, ez / dz));
    return r;
}

// Hit with t in (0, t_best): t_best and the barycentrics (u, v, w) of p0, p1, p2 are updated.
// t_min is 0 here, not the analytic objects' 1e-4: a triangle 1e-5 units from the eye is still seen.
bool hit_tri(vec3 o, TriRay r, vec3 p0, vec3 p1, vec3 p2, inout float t_best, out vec3 uvw) {
    uvw = vec3(0.0);
    vec3 a = r.m * (p0 - o), b = r.m * (p1 - o), c = r.m * (p2 - o);
    float u = c.x * b.y - c.y * b.x;
    float v = a.x * c.y - a.y * c.x;
    float w = b.x * a.y - b.y * a.x;
    if ((u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0)) return false;
    float det = u + v + w;
    if (det == 0.0) return false;  // degenerate (zero-area) triangle or a ray in its plane
    float t_scaled = u * a.z + v * b.z + w * c.z;
    float sgn = det < 0.0 ? -1.0 : 1.0;
    float td = t_scaled * sgn, dd = det * sgn;
    if (td <= 0.0 || td >= t_best * dd) return false;
    t_best = td / dd;
    uvw = vec3(u, v, w) / det;
    return true;
}
