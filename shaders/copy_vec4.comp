#version 450
// Memory-bound copy of n4 four-element vectors (bandwidth benchmark).
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T4 x[]; };
layout(std430, binding = 1) writeonly buffer Y { STORE_T4 y[]; };
layout(push_constant) uniform Push { uint n4; } p;
// Vectors per thread per loop trip (a tile-size knob, set at pipeline creation).
layout(constant_id = 0) const uint ITEMS = 1;

void main() {
    uint wg = wg_size();
    uint stride = gl_NumWorkGroups.x * wg * ITEMS;
    for (uint base = gl_WorkGroupID.x * wg * ITEMS + gl_LocalInvocationID.x; base < p.n4; base += stride) {
        for (uint k = 0u; k < ITEMS; ++k) {
            uint i = base + k * wg;
            if (i < p.n4) {
                y[i] = x[i];
            }
        }
    }
}
