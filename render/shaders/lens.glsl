// DK2 lens models: display pixel -> tan-angle per channel (R, G, B), x right, y UP.
// An independent GLSL implementation of docs/render.md "Optics" (the numpy reference is
// render/optics.py; tests compare the two through the raydir AOV). Uniforms: Hmd.gl_uniforms().
//   d = ((px - cx) / px_per_tan, (cy - py) / px_per_tan)   (centre-tan units, y up)
//   tan_c = unit(d) * T(|d|) * chroma_c(|d|^2)
// Models (u_model): 0 sdk  T = r s(r^2), s = LibOVR Catmull-Rom over r^2 (11 knots, linear beyond);
//                   1 power T = tan_ref (r / r_ref)^p;   2 panotools T = r_m (d + c q + b q^2 + a q^3) / f.

uniform int u_model;
uniform vec2 u_model_centre_px[2];
uniform float u_px_per_tan;
uniform float u_spline_k[11];
uniform int u_spline_variant;   // 0: SDK 0.4.4 (kink at r^2 = 0.9), 1: 0.5.x (C1)
uniform float u_spline_max_r2;
uniform int u_chroma_mode;      // 0: 1 + c0 + c2 r^2 (SDK, CA at the eye relief); 1: constant scales
uniform vec4 u_ca;              // R0, R2, B0, B2
uniform vec3 u_aberration;
uniform float u_power_p;
uniform float u_power_r_ref;
uniform float u_power_tan_ref;
uniform vec4 u_pano_abcd;
uniform float u_pano_m_per_unit;
uniform float u_pano_warp_scale_m;
uniform float u_pano_m_per_tan;

// s(r^2) of the SDK spline. Segment k of u = 10 r^2 / MaxR^2 is a cubic Hermite (p0, p1, m0, m1).
float sdk_scale(float r2) {
    float u = 10.0 * r2 / u_spline_max_r2;
    if (u >= 10.0) {
        // Beyond the last knot the SDK's segment is a straight line; evaluate it as one (the cubic form
        // cancels badly for large t).
        return u_spline_k[10] + (u_spline_k[10] - u_spline_k[9]) * (u - 10.0);
    }
    int k = int(floor(max(u, 0.0)));
    float t = u - float(k);
    float p0, p1, m0, m1;
    if (k == 0) {
        p0 = 1.0;  // pinned at the centre; K[0] only shapes the slope
        p1 = u_spline_k[1];
        m0 = u_spline_k[1] - u_spline_k[0];
        m1 = 0.5 * (u_spline_k[2] - u_spline_k[0]);
    } else if (k < 9) {
        p0 = u_spline_k[k];
        p1 = u_spline_k[k + 1];
        m0 = 0.5 * (u_spline_k[k + 1] - u_spline_k[k - 1]);
        m1 = 0.5 * (u_spline_k[k + 2] - u_spline_k[k]);
    } else {
        p0 = u_spline_k[9];
        p1 = u_spline_k[10];
        m0 = (u_spline_variant == 0) ? 0.5 * (u_spline_k[10] - u_spline_k[9])
                                     : 0.5 * (u_spline_k[10] - u_spline_k[8]);
        m1 = u_spline_k[10] - u_spline_k[9];
    }
    float t2 = t * t;
    float t3 = t2 * t;
    return (2.0 * t3 - 3.0 * t2 + 1.0) * p0 + (t3 - 2.0 * t2 + t) * m0
         + (-2.0 * t3 + 3.0 * t2) * p1 + (t3 - t2) * m1;
}

// T(r) / r for the active model: the factor that maps d to the green tan (finite at r = 0).
float radial_gain(float r, float r2) {
    if (u_model == 0) {
        return sdk_scale(r2);
    }
    if (u_model == 1) {
        // tan_ref (r/r_ref)^p / r = (tan_ref / r_ref) (r/r_ref)^(p-1): pow of a positive base only.
        if (r <= 0.0) {
            return (u_power_p == 1.0) ? u_power_tan_ref / u_power_r_ref : 0.0;  // p < 1: 0 at exactly r=0
        }
        float x = max(r / u_power_r_ref, 1e-30);
        return (u_power_tan_ref / u_power_r_ref) * pow(x, u_power_p - 1.0);
    }
    float q = r * u_pano_m_per_unit / u_pano_warp_scale_m;
    float poly = u_pano_abcd.w + q * (u_pano_abcd.z + q * (u_pano_abcd.y + q * u_pano_abcd.x));
    return u_pano_m_per_unit * poly / u_pano_m_per_tan;
}

vec3 chroma_factors(float r2) {
    if (u_chroma_mode == 1) {
        return u_aberration;
    }
    return vec3(1.0 + u_ca.x + u_ca.y * r2, 1.0, 1.0 + u_ca.z + u_ca.w * r2);
}

// Framebuffer point p (pixel centres at +0.5) of eye `eye` -> tan-angles of the R, G, B rays.
void lens_forward(vec2 p, int eye, out vec2 tan_r, out vec2 tan_g, out vec2 tan_b) {
    vec2 c = u_model_centre_px[eye];
    vec2 d = vec2(p.x - c.x, c.y - p.y) / u_px_per_tan;
    float r2 = dot(d, d);
    float r = sqrt(r2);
    tan_g = d * radial_gain(r, r2);
    vec3 f = chroma_factors(r2);
    tan_r = tan_g * f.x;
    tan_b = tan_g * f.z;
}

vec2 lens_forward_green(vec2 p, int eye) {
    vec2 r, g, b;
    lens_forward(p, eye, r, g, b);
    return g;
}

// Eye-frame ray direction (+X right, +Y up, -Z forward) for a tan-angle; |(t, -1)| >= 1, never 0.
vec3 tan_to_dir(vec2 t) {
    return normalize(vec3(t, -1.0));
}

// Green tan radius T(r) of the active model (r in centre-tan units).
float lens_tan_radius(float r) {
    return r * radial_gain(r, r * r);
}

// The framebuffer point whose GREEN ray has channel c's tan-angle at p (channel factor f = chroma_c):
// solves T(r') = f T(r) by Newton with a central-difference slope (T is monotonic over the panel), from
// r' = f r. Used to resample R and B from a green-ray image ("chroma resample"). p itself at the centre.
vec2 lens_source_point(vec2 p, int eye, float f) {
    vec2 c = u_model_centre_px[eye];
    vec2 d = vec2(p.x - c.x, c.y - p.y) / u_px_per_tan;
    float r = length(d);
    if (r <= 0.0) return p;
    float target = f * lens_tan_radius(r);
    float x = f * r;
    for (int i = 0; i < 6; ++i) {
        float h = max(1e-4 * x, 1e-6);
        float slope = (lens_tan_radius(x + h) - lens_tan_radius(max(x - h, 0.0))) / (x + h - max(x - h, 0.0));
        if (!(slope > 1e-6)) break;
        x = max(x - (lens_tan_radius(x) - target) / slope, 0.0);
    }
    vec2 ds = d * (x / r);
    return vec2(c.x + ds.x * u_px_per_tan, c.y - ds.y * u_px_per_tan);
}
