#version 450
// z = a * x + y, elementwise.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) readonly buffer Y { STORE_T y[]; };
layout(std430, binding = 2) writeonly buffer Z { STORE_T z[]; };
layout(push_constant) uniform Push { uint n; float a; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i < p.n) {
        z[i] = STORE_T(p.a * float(x[i]) + float(y[i]));
    }
}
