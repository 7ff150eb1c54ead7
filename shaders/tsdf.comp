#version 450
// Fine TSDF = 1.05 * tanh(logit) (docs/design.md §7.8) for the first count[0] voxels.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer L { STORE_T logit[]; };
layout(std430, binding = 2) writeonly buffer T { STORE_T tsdf[]; };
layout(push_constant) uniform Push { uint cap; uint _p0; uint _p1; uint _p2; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.cap || i >= count[0]) return;
    tsdf[i] = STORE_T(1.05 * tanh(float(logit[i])));
}
