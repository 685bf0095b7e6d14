// Scene buffers (std430, packed by render/scene.py Scene.buffers()) and their counts.
// Objects are numbered for the id AOV in file order: spheres, then planes, then boxes.

struct Sphere { vec4 centre_radius; vec4 mat; };      // mat.x = material index
struct Plane  { vec4 normal_offset; vec4 mat; };      // dot(normal, p) == offset
struct Box    { vec4 min_mat; vec4 max_pad; };        // min_mat.w = material index
struct Material {
    vec4 color_type;      // rgb, type (0 flat, 1 lambert, 2 phong)
    vec4 checker;         // rgb second colour, w = checker cell size (0: no checker)
    vec4 params;          // specular, shininess, mirror, -
};
struct Light { vec4 vec_type; vec4 color_shadow; };   // xyz direction (travel) or position; w 0 dir / 1 point

layout(std430, binding = 1) readonly buffer SphereBuf { Sphere spheres[]; };
layout(std430, binding = 2) readonly buffer PlaneBuf { Plane planes[]; };
layout(std430, binding = 3) readonly buffer BoxBuf { Box boxes[]; };
layout(std430, binding = 4) readonly buffer MaterialBuf { Material materials[]; };
layout(std430, binding = 5) readonly buffer LightBuf { Light lights[]; };

uniform int u_n_spheres;
uniform int u_n_planes;
uniform int u_n_boxes;
uniform int u_n_lights;
uniform vec3 u_ambient;
uniform vec3 u_sky_zenith;
uniform vec3 u_sky_horizon;
uniform vec3 u_sky_ground;

// Rays end at T_MAX scene units: far enough for spheres at 1e5 units, near enough that squared
// distances stay finite in float32.
const float T_MAX = 1e8;
