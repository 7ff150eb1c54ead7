#version 450
// Depth preview (engine/src/preview.rs): per pixel, the plane of the largest
// score along the depth planes of one cost-volume channel,
// idx[px] = argmax_i cv[base + i * pixels + px]; the first plane on ties, NaN
// never wins (0 when every plane is NaN), as preview::argmax_planes.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer V { STORE_T cv[]; };
layout(std430, binding = 1) writeonly buffer A { uint idx[]; };
layout(push_constant) uniform Push { uint planes; uint pixels; uint base; uint _p0; } p;

void main() {
    uint px = gl_GlobalInvocationID.x;
    if (px >= p.pixels) return;
    uint best = 0u;
    float bv = uintBitsToFloat(0xff800000u); // -inf
    for (uint i = 0u; i < p.planes; ++i) {
        float v = float(cv[p.base + i * p.pixels + px]);
        if (v > bv) {
            best = i;
            bv = v;
        }
    }
    idx[px] = best;
}
