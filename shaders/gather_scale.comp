#version 450
// y[i] = s * x[idx[i]] for i < count[0]; dispatched indirectly. Thread 0 also
// records the workgroup count it ran with, so tests can check the indirect size.
#include "common.glsl"
#include "dispatch.glsl"
#define LOCAL_X 64
layout(local_size_x = LOCAL_X) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer I { uint idx[]; };
layout(std430, binding = 2) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 3) writeonly buffer Y { STORE_T y[]; };
layout(std430, binding = 4) writeonly buffer G { uint groups[]; };
layout(push_constant) uniform Push { float s; } p;

void main() {
    uint i = WG_LINEAR * uint(LOCAL_X) + gl_LocalInvocationID.x;
    if (i == 0u) {
        groups[0] = gl_NumWorkGroups.x * gl_NumWorkGroups.y;
    }
    if (i < count[0]) {
        y[i] = STORE_T(p.s * float(x[idx[i]]));
    }
}
