// Closest hit, shadow test, shading and mirror bounces for one ray. Only the code for the features the
// scene uses is assembled (HAS_* defines from render/scene.py Scene.features; see gl_shaders.py).
#include "scene_data.glsl"
#ifdef HAS_SPHERES
#include "isect_sphere.glsl"
#endif
#ifdef HAS_PLANES
#include "isect_plane.glsl"
#endif
#ifdef HAS_BOXES
#include "isect_box.glsl"
#else
#ifdef HAS_BVH
#include "isect_box.glsl"
#endif
#endif
#ifdef HAS_TRIANGLES
#include "tri_data.glsl"
#include "isect_tri.glsl"
#endif

struct Hit {
    float t;
    vec3 n;     // unit, facing the ray
    int mat;
    int id;     // spheres, planes, boxes in file order, then meshes
    int prim;   // triangle index in export order; -1 for analytic objects and misses
#ifdef HAS_TEXTURES
    vec3 tint;  // base colour texture at the hit (1 where untextured), times the material colour
#endif
};

// Per-invocation ray tallies, summed per workgroup in counters.glsl.
uint g_shadow_rays = 0u;
uint g_reflection_rays = 0u;

vec3 safe_normalize(vec3 v, vec3 fallback) {
    float l2 = dot(v, v);
    return (l2 > 1e-30 && l2 < 1e30) ? v * inversesqrt(l2) : fallback;
}

#ifdef HAS_TRIANGLES
// The surface at a triangle hit: interpolated vertex normal, turned to face the ray like the face normal.
void triangle_hit(int p, vec3 o, vec3 d, inout Hit h) {
    vec3 p0 = tris[p].p0_mat.xyz, p1 = tris[p].p1_obj.xyz, p2 = tris[p].p2.xyz;
    float t = 3.0e38;
    vec3 uvw;
    hit_tri(o, tri_ray(d), p0, p1, p2, t, uvw);
    vec3 ng = cross(p1 - p0, p2 - p0);
    vec3 ns = uvw.x * tri_normals[3 * p].xyz + uvw.y * tri_normals[3 * p + 1].xyz + uvw.z * tri_normals[3 * p + 2].xyz;
    float flip = dot(ng, d) < 0.0 ? 1.0 : -1.0;
    ng = safe_normalize(ng * flip, -d);
    ns = safe_normalize(ns * flip, ng);
    h.n = dot(ns, ng) > 0.0 ? ns : ng;
    h.mat = int(tris[p].p0_mat.w);
    h.id = int(tris[p].p1_obj.w);
    h.prim = p;
#ifdef HAS_TEXTURES
    float layer = tris[p].p2.w;
    if (layer >= 0.0) {
        vec2 uv = uvw.x * unpackHalf2x16(floatBitsToUint(tri_normals[3 * p].w))
                + uvw.y * unpackHalf2x16(floatBitsToUint(tri_normals[3 * p + 1].w))
                + uvw.z * unpackHalf2x16(floatBitsToUint(tri_normals[3 * p + 2].w));
        h.tint = textureLod(u_base_tex, vec3(uv, layer), 0.0).rgb;  // compute: no derivatives, level 0
    }
#endif
}

#ifndef HAS_BVH
// Without a BVH: every triangle, closest first wins (the "bvh off" comparison).
int triangles_closest(vec3 o, vec3 d, inout float t_best) {
    TriRay tr = tri_ray(d);
    int best = -1;
    for (int i = 0; i < u_n_tris; ++i) {
        vec3 uvw;
        if (hit_tri(o, tr, tris[i].p0_mat.xyz, tris[i].p1_obj.xyz, tris[i].p2.xyz, t_best, uvw)) best = i;
    }
    return best;
}
#endif
#endif

#ifdef HAS_BVH
// An analytic primitive in the tree (id p - u_n_tris: spheres, then boxes).
bool prim_hit(int p, vec3 o, vec3 d, vec3 inv, float t_min, inout float t_best) {
#ifdef HAS_TRIANGLES
    p -= u_n_tris;
#endif
#ifdef HAS_SPHERES
    if (p < u_n_spheres) return hit_sphere(o, d, spheres[p].centre_radius, t_min, t_best);
    p -= u_n_spheres;
#endif
#ifdef HAS_BOXES
    vec3 n;
    return hit_box(o, inv, boxes[p].min_mat.xyz, boxes[p].max_pad.xyz, t_min, t_best, n);
#else
    return false;
#endif
}
#include "bvh.glsl"
#endif

bool scene_hit(vec3 o, vec3 d, out Hit h) {
    h.t = T_MAX;
    h.n = -d;
    h.mat = -1;
    h.id = -1;
    h.prim = -1;
#ifdef HAS_TEXTURES
    h.tint = vec3(1.0);
#endif
    float t_min = 1e-4;
#ifdef HAS_BVH
    int best = bvh_closest(o, d, t_min, h.t);
#ifdef HAS_PLANES
    int best_p = -1;
    for (int i = 0; i < u_n_planes; ++i) {
        if (hit_plane(o, d, planes[i].normal_offset, t_min, h.t)) best_p = i;
    }
    if (best_p >= 0) {
        vec3 n = planes[best_p].normal_offset.xyz;
        h.n = dot(n, d) < 0.0 ? n : -n;
        h.mat = int(planes[best_p].mat.x);
        h.id = u_n_spheres + best_p;
        return true;
    }
#endif
    if (best < 0) return false;
#ifdef HAS_TRIANGLES
    if (best < u_n_tris) {
        triangle_hit(best, o, d, h);
        return true;
    }
    best -= u_n_tris;
#endif
#ifdef HAS_SPHERES
    if (best < u_n_spheres) {
        vec4 cr = spheres[best].centre_radius;
        vec3 n = safe_normalize(o + h.t * d - cr.xyz, -d);
        h.n = dot(n, d) < 0.0 ? n : -n;
        h.mat = int(spheres[best].mat.x);
        h.id = best;
        return true;
    }
    best -= u_n_spheres;
#endif
#ifdef HAS_BOXES
    float tb = 3.0e38;
    vec3 bn = vec3(0.0, 1.0, 0.0);
    hit_box(o, safe_inverse(d), boxes[best].min_mat.xyz, boxes[best].max_pad.xyz, t_min, tb, bn);
    h.n = bn;
    h.mat = int(boxes[best].min_mat.w);
    h.id = u_n_spheres + u_n_planes + best;
#endif
    return true;
#else
#ifdef HAS_SPHERES
    int best_s = -1;
    for (int i = 0; i < u_n_spheres; ++i) {
        if (hit_sphere(o, d, spheres[i].centre_radius, t_min, h.t)) best_s = i;
    }
#endif
#ifdef HAS_PLANES
    int best_p = -1;
    for (int i = 0; i < u_n_planes; ++i) {
        if (hit_plane(o, d, planes[i].normal_offset, t_min, h.t)) best_p = i;
    }
#endif
#ifdef HAS_BOXES
    int best_b = -1;
    vec3 box_n = vec3(0.0, 1.0, 0.0);
    vec3 inv = safe_inverse(d);
    for (int i = 0; i < u_n_boxes; ++i) {
        vec3 n;
        if (hit_box(o, inv, boxes[i].min_mat.xyz, boxes[i].max_pad.xyz, t_min, h.t, n)) {
            best_b = i;
            box_n = n;
        }
    }
#endif
#ifdef HAS_TRIANGLES
    int best_t = triangles_closest(o, d, h.t);
    if (best_t >= 0) {
        triangle_hit(best_t, o, d, h);
        return true;
    }
#endif
#ifdef HAS_BOXES
    if (best_b >= 0) {
        h.n = box_n;
        h.mat = int(boxes[best_b].min_mat.w);
        h.id = u_n_spheres + u_n_planes + best_b;
        return true;
    }
#endif
#ifdef HAS_PLANES
    if (best_p >= 0) {
        vec3 n = planes[best_p].normal_offset.xyz;
        h.n = dot(n, d) < 0.0 ? n : -n;
        h.mat = int(planes[best_p].mat.x);
        h.id = u_n_spheres + best_p;
        return true;
    }
#endif
#ifdef HAS_SPHERES
    if (best_s >= 0) {
        vec4 cr = spheres[best_s].centre_radius;
        vec3 n = safe_normalize(o + h.t * d - cr.xyz, -d);
        h.n = dot(n, d) < 0.0 ? n : -n;
        h.mat = int(spheres[best_s].mat.x);
        h.id = best_s;
        return true;
    }
#endif
    return false;
#endif
}

#ifdef HAS_SHADOWS
// Any hit before t_max: hard shadows.
bool scene_occluded(vec3 o, vec3 d, float t_max) {
    float t = t_max;
    float t_min = 1e-4;
#ifdef HAS_BVH
    if (bvh_any(o, d, t_min, t_max)) return true;
#ifdef HAS_PLANES
    for (int i = 0; i < u_n_planes; ++i) {
        if (hit_plane(o, d, planes[i].normal_offset, t_min, t)) return true;
    }
#endif
#else
#ifdef HAS_SPHERES
    for (int i = 0; i < u_n_spheres; ++i) {
        if (hit_sphere(o, d, spheres[i].centre_radius, t_min, t)) return true;
    }
#endif
#ifdef HAS_PLANES
    for (int i = 0; i < u_n_planes; ++i) {
        if (hit_plane(o, d, planes[i].normal_offset, t_min, t)) return true;
    }
#endif
#ifdef HAS_BOXES
    vec3 inv = safe_inverse(d);
    for (int i = 0; i < u_n_boxes; ++i) {
        vec3 n;
        if (hit_box(o, inv, boxes[i].min_mat.xyz, boxes[i].max_pad.xyz, t_min, t, n)) return true;
    }
#endif
#ifdef HAS_TRIANGLES
    float tt = t_max;
    if (triangles_closest(o, d, tt) >= 0) return true;
#endif
#endif
    return false;
}
#endif

vec3 background(vec3 d) {
    if (d.y >= 0.0) {
        return mix(u_sky_horizon, u_sky_zenith, sqrt(clamp(d.y, 0.0, 1.0)));
    }
    return mix(u_sky_horizon, u_sky_ground, clamp(-4.0 * d.y, 0.0, 1.0));
}

vec3 surface_color(Material m, vec3 p, vec3 n) {
#ifdef HAS_CHECKER
    if (m.checker.w > 0.0) {
        // Step a little into the surface so points on an axis plane do not flicker between cells.
        vec3 q = floor((p - n * (1e-3 * m.checker.w)) / m.checker.w);
        if (mod(q.x + q.y + q.z, 2.0) >= 1.0) return m.checker.rgb;
    }
#endif
    return m.color_type.rgb;
}

// Offset along the normal scaled with the magnitude of p: escapes self-intersection at any distance.
vec3 offset_point(vec3 p, vec3 n) {
    float scale = max(1.0, max(abs(p.x), max(abs(p.y), abs(p.z))));
    return p + n * (1e-4 * scale);
}

vec3 shade(vec3 p, vec3 n, vec3 d, Material m) {
    vec3 base = surface_color(m, p, n);
#ifdef HAS_LIGHTING
    if (m.color_type.w < 0.5) {
        return base;  // flat
    }
    vec3 col = u_ambient * base;
    vec3 po = offset_point(p, n);
    for (int i = 0; i < u_n_lights; ++i) {
        Light li = lights[i];
        vec3 l;
        float dist;
        float atten = 1.0;
#if defined(HAS_DIR_LIGHTS) && defined(HAS_POINT_LIGHTS)
        bool is_point = li.vec_type.w > 0.5;
#elif defined(HAS_POINT_LIGHTS)
        const bool is_point = true;
#else
        const bool is_point = false;
#endif
        if (is_point) {
            vec3 lv = li.vec_type.xyz - p;
            dist = length(lv);
            l = dist > 1e-6 ? lv / dist : n;
            atten = 1.0 / max(dist * dist, 1e-4);  // inverse square, bounded at the light
        } else {
            l = -li.vec_type.xyz;
            dist = T_MAX;
        }
        float ndl = dot(n, l);
        if (ndl <= 0.0) continue;
#ifdef HAS_SHADOWS
        if (li.color_shadow.w > 0.5) {
            g_shadow_rays += 1u;
            if (scene_occluded(po, l, dist)) continue;
        }
#endif
        vec3 lc = li.color_shadow.rgb * atten;
        col += base * ndl * lc;
#ifdef HAS_PHONG
        if (m.color_type.w > 1.5 && m.params.x > 0.0) {
            float rv = dot(reflect(-l, n), -d);
            if (rv > 0.0) col += m.params.x * pow(rv, m.params.y) * lc;  // base > 0, exponent >= 1
        }
#endif
    }
    return col;
#else
    return base;
#endif
}

// Radiance along a primary ray; `first` gets the primary hit (t < 0 on a miss) for the AOVs.
vec3 radiance(vec3 o, vec3 d, out Hit first) {
    vec3 acc = vec3(0.0);
    vec3 throughput = vec3(1.0);
    first.t = -1.0;
    first.id = -1;
    first.prim = -1;
#ifdef HAS_MIRRORS
    for (int bounce = 0; bounce <= MAX_BOUNCES; ++bounce) {
#endif
        Hit h;
        if (!scene_hit(o, d, h)) {
            acc += throughput * background(d);
#ifdef HAS_MIRRORS
            break;
#endif
        } else {
#ifdef HAS_MIRRORS
            if (bounce == 0) first = h;
#else
            first = h;
#endif
            Material m = materials[h.mat];
#ifdef HAS_TEXTURES
            m.color_type.rgb *= h.tint;
#endif
            vec3 p = o + h.t * d;
            vec3 local = shade(p, h.n, d, m);
#ifdef HAS_MIRRORS
            float k = m.params.z;
            if (k > 0.0 && bounce < MAX_BOUNCES) {
                acc += throughput * (1.0 - k) * local;
                throughput *= k;
                o = offset_point(p, h.n);
                d = safe_normalize(reflect(d, h.n), h.n);
                g_reflection_rays += 1u;
                continue;
            }
#endif
            acc += throughput * local;
#ifdef HAS_MIRRORS
            break;
#endif
        }
#ifdef HAS_MIRRORS
    }
#endif
    // No NaN/Inf leaves a ray (comparisons with NaN are false).
    return all(lessThan(abs(acc), vec3(1e30))) ? acc : vec3(0.0);
}
