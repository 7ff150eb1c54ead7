#version 450
// y = act(x * scale[c] + shift[c]) over [C, H*W], written at element offset
// slot[slot_index] * slot_stride of the output (a per-submit slot from a
// parameter buffer, so one recording serves every frame of a scene).
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) readonly buffer A { float aff[]; };
layout(std430, binding = 2) readonly buffer S { uint slot[]; };
layout(std430, binding = 3) writeonly buffer Y { STORE_T y[]; };
layout(push_constant) uniform Push { uint c; uint hw; uint act; float slope; uint slot_index; uint slot_stride; uint _p0; uint _p1; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.c * p.hw) return;
    uint c = i / p.hw;
    float v = float(x[i]) * aff[c] + aff[p.c + c];
    if (p.act == 1u) v = max(v, 0.0);
    if (p.act == 2u) v = v >= 0.0 ? v : v * p.slope;
    y[slot[p.slot_index] * p.slot_stride + i] = STORE_T(v);
}
