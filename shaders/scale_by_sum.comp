#version 450
// y = x * (s / total[0]): normalisation by a GPU-computed sum.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) readonly buffer T { float total[]; };
layout(std430, binding = 2) writeonly buffer Y { STORE_T y[]; };
layout(push_constant) uniform Push { uint n; float s; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i < p.n) {
        float t = total[0];
        float k = t != 0.0 ? p.s / t : 0.0;
        y[i] = STORE_T(float(x[i]) * k);
    }
}
