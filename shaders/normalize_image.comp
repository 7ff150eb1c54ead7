#version 450
// RGB8 (one packed RGBA8 u32 per pixel, R in the low byte) -> normalised
// [3, H, W]: (v - mean[c]) / std[c] in 0..255 units (docs/design.md §0.3).
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { uint rgba[]; };
layout(std430, binding = 1) writeonly buffer Y { STORE_T y[]; };
layout(push_constant) uniform Push { uint hw; float m0; float m1; float m2; float s0; float s1; float s2; uint _pad; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.hw) return;
    uint v = rgba[i];
    y[i] = STORE_T((float(v & 255u) - p.m0) / p.s0);
    y[p.hw + i] = STORE_T((float((v >> 8) & 255u) - p.m1) / p.s1);
    y[2u * p.hw + i] = STORE_T((float((v >> 16) & 255u) - p.m2) / p.s2);
}
