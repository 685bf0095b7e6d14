// Triangle buffers (render/bvh.py triangle_buffers): world-space vertices in export order, the material
// index in p0_mat.w and the object id (the `id` AOV) in p1_obj.w; three unit vertex normals per triangle.
struct Tri { vec4 p0_mat; vec4 p1_obj; vec4 p2; };
layout(std430, binding = 11) readonly buffer TriBuf { Tri tris[]; };
layout(std430, binding = 12) readonly buffer TriNormalBuf { vec4 tri_normals[]; };
uniform int u_n_tris;
#ifdef HAS_TEXTURES
// Base colour textures (linear rgb), one layer each; p2.w is a triangle's layer (-1: none) and each
// normal's w holds its vertex's uv as two float16 (unpackHalf2x16).
uniform sampler2DArray u_base_tex;
#endif
