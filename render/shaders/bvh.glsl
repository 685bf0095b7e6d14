// Scene BVH (render/bvh.py builds and flattens it) and the triangle buffers. Primitive ids in the tree:
// [0, u_n_tris) triangles in export order (the `prim` AOV), then spheres, then boxes. Planes are
// unbounded and stay outside the tree (trace.glsl tests them in a loop).

struct BvhNode { vec4 lo_a; vec4 hi_n; };  // a, n as int bits: n == 0 inner (children a, a+1), else leaf
layout(std430, binding = 9) readonly buffer BvhNodeBuf { BvhNode bvh_nodes[]; };
layout(std430, binding = 10) readonly buffer BvhPrimBuf { int bvh_prims[]; };

#ifndef BVH_STACK
#define BVH_STACK 48
#endif

// Slab test of node i against (0, t_best); the entry distance goes to t_enter. From 0, not the analytic
// objects' t_min: triangles count from 0 (a mesh 1e-6 units across, 1e-5 from the eye). The far distance
// is widened by a few ulp so float32 rounding never culls a box the ray just touches (Ize 2013).
bool bvh_enter(int i, vec3 o, vec3 inv, float t_best, out float t_enter) {
    vec3 ta = (bvh_nodes[i].lo_a.xyz - o) * inv;
    vec3 tb = (bvh_nodes[i].hi_n.xyz - o) * inv;
    vec3 tn = min(ta, tb), tf = max(ta, tb);
    t_enter = max(max(tn.x, tn.y), max(tn.z, 0.0));
    float t_exit = min(min(tf.x, tf.y), min(tf.z, t_best)) * 1.0000004;
    return t_enter <= t_exit;
}

// Closest primitive hit by (o, d) with t in (t_min, t_best), or -1; t_best becomes its distance.
int bvh_closest(vec3 o, vec3 d, float t_min, inout float t_best) {
    vec3 inv = safe_inverse(d);
#ifdef HAS_TRIANGLES
    TriRay tr = tri_ray(d);
#endif
    int best = -1;
    int stack[BVH_STACK];
    int sp = 0;
    float te;
    int node = 0;
    if (!bvh_enter(0, o, inv, t_best, te)) return -1;
    while (true) {
        int a = floatBitsToInt(bvh_nodes[node].lo_a.w);
        int n = floatBitsToInt(bvh_nodes[node].hi_n.w);
        if (n > 0) {
            for (int j = a; j < a + n; ++j) {
                int p = bvh_prims[j];
#ifdef HAS_TRIANGLES
                if (p < u_n_tris) {
                    vec3 uvw;
                    if (hit_tri(o, tr, tris[p].p0_mat.xyz, tris[p].p1_obj.xyz, tris[p].p2.xyz, t_best, uvw)) best = p;
                    continue;
                }
#endif
                if (prim_hit(p, o, d, inv, t_min, t_best)) best = p;
            }
        } else {
            float tl, tr2;
            bool hl = bvh_enter(a, o, inv, t_best, tl);
            bool hr = bvh_enter(a + 1, o, inv, t_best, tr2);
            if (hl && hr) {
                if (sp < BVH_STACK) stack[sp++] = tl <= tr2 ? a + 1 : a;
                node = tl <= tr2 ? a : a + 1;
                continue;
            }
            if (hl || hr) {
                node = hl ? a : a + 1;
                continue;
            }
        }
        if (sp == 0) break;
        node = stack[--sp];
    }
    return best;
}

#ifdef HAS_SHADOWS
// Any primitive hit before t_max: stops at the first one (shadow rays).
bool bvh_any(vec3 o, vec3 d, float t_min, float t_max) {
    vec3 inv = safe_inverse(d);
#ifdef HAS_TRIANGLES
    TriRay tr = tri_ray(d);
#endif
    int stack[BVH_STACK];
    int sp = 0;
    float te;
    int node = 0;
    if (!bvh_enter(0, o, inv, t_max, te)) return false;
    while (true) {
        int a = floatBitsToInt(bvh_nodes[node].lo_a.w);
        int n = floatBitsToInt(bvh_nodes[node].hi_n.w);
        if (n > 0) {
            for (int j = a; j < a + n; ++j) {
                int p = bvh_prims[j];
                float t = t_max;
#ifdef HAS_TRIANGLES
                if (p < u_n_tris) {
                    vec3 uvw;
                    if (hit_tri(o, tr, tris[p].p0_mat.xyz, tris[p].p1_obj.xyz, tris[p].p2.xyz, t, uvw)) return true;
                    continue;
                }
#endif
                if (prim_hit(p, o, d, inv, t_min, t)) return true;
            }
        } else {
            float tl, tr2;
            bool hl = bvh_enter(a, o, inv, t_max, tl);
            bool hr = bvh_enter(a + 1, o, inv, t_max, tr2);
            if (hl && hr) {
                if (sp < BVH_STACK) stack[sp++] = a + 1;
                node = a;
                continue;
            }
            if (hl || hr) {
                node = hl ? a : a + 1;
                continue;
            }
        }
        if (sp == 0) break;
        node = stack[--sp];
    }
    return false;
}
#endif
