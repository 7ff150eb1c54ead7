#version 450
// View-direction encoding (docs/design.md §3.4) written into channels
// [coff, coff + 27) of a [Ctot, h, w] tensor: e = normalise(M (u, v, 1)) with
// M = R_c2w K_s^-1 (per keyframe and level, from a parameter buffer, rows as
// vec4), then [e, sin(2^i pi e), cos(2^i pi e) for i = 0..3].
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer M { vec4 rows[]; };
layout(std430, binding = 1) writeonly buffer Y { STORE_T y[]; };
layout(push_constant) uniform Push { uint h; uint w; uint coff; uint mat_index; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint hw = p.h * p.w;
    if (i >= hw) return;
    float u = float(i % p.w), v = float(i / p.w);
    vec3 q = vec3(u, v, 1.0);
    uint m = 3u * p.mat_index;
    vec3 d = vec3(dot(rows[m].xyz, q), dot(rows[m + 1u].xyz, q), dot(rows[m + 2u].xyz, q));
    vec3 e = d / max(length(d), 1e-12);
    uint base = p.coff * hw + i;
    y[base] = STORE_T(e.x);
    y[base + hw] = STORE_T(e.y);
    y[base + 2u * hw] = STORE_T(e.z);
    float f = 3.14159265358979;
    for (uint k = 0u; k < 4u; ++k) {
        vec3 a = f * e;
        uint o = base + (3u + 6u * k) * hw;
        y[o] = STORE_T(sin(a.x));
        y[o + hw] = STORE_T(sin(a.y));
        y[o + 2u * hw] = STORE_T(sin(a.z));
        y[o + 3u * hw] = STORE_T(cos(a.x));
        y[o + 4u * hw] = STORE_T(cos(a.y));
        y[o + 5u * hw] = STORE_T(cos(a.z));
        f *= 2.0;
    }
}
