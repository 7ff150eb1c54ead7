#version 450
// Partial sums: workgroup g writes the f32 sum of its grid-strided elements
// to out[g]. Run once over the data, then once with one workgroup over the
// partials (INPUT_F32) to get the total in out[0].
#include "common.glsl"
#include "wg.glsl"
#include "scan.glsl"
#ifdef INPUT_F32
layout(std430, binding = 0) readonly buffer X { float x[]; };
#else
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
#endif
layout(std430, binding = 1) writeonly buffer O { float o[]; };
layout(push_constant) uniform Push { uint n; } p;

WG_SCAN(float, 0.0, partial)

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint stride = gl_NumWorkGroups.x * wg;
    float acc = 0.0;
    for (uint i = gl_GlobalInvocationID.x; i < p.n; i += stride) {
        acc += float(x[i]);
    }
    float total = partial_sum(acc);
    if (lid == 0u) {
        o[gl_WorkGroupID.x] = total;
    }
}
