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
#endif

struct Hit {
    float t;
    vec3 n;     // unit, facing the ray
    int mat;
    int id;     // spheres, planes, boxes in file order
};

// Per-invocation ray tallies, summed per workgroup in counters.glsl.
uint g_shadow_rays = 0u;
uint g_reflection_rays = 0u;

vec3 safe_normalize(vec3 v, vec3 fallback) {
    float l2 = dot(v, v);
    return (l2 > 1e-30 && l2 < 1e30) ? v * inversesqrt(l2) : fallback;
}

bool scene_hit(vec3 o, vec3 d, out Hit h) {
    h.t = T_MAX;
    h.n = -d;
    h.mat = -1;
    h.id = -1;
    float t_min = 1e-4;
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
}

#ifdef HAS_SHADOWS
// Any hit before t_max: hard shadows.
bool scene_occluded(vec3 o, vec3 d, float t_max) {
    float t = t_max;
    float t_min = 1e-4;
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
