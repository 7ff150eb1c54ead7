#version 450
// Unordered stream compaction: indices of elements > 0, and their count.
// count[0] must be zeroed by an earlier node.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) buffer C { uint count[]; };
layout(std430, binding = 2) writeonly buffer I { uint idx[]; };
layout(push_constant) uniform Push { uint n; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i < p.n && float(x[i]) > 0.0) {
        uint slot = atomicAdd(count[0], 1u);
        idx[slot] = i;
    }
}
