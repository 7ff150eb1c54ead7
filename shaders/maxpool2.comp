#version 450
// MaxPool2d(kernel 2, stride 1, no padding): [C, H, W] -> [C, H-1, W-1].
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) writeonly buffer Y { STORE_T y[]; };
layout(push_constant) uniform Push { uint c; uint h; uint w; uint _pad; } p;

void main() {
    uint oh = p.h - 1u, ow = p.w - 1u;
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.c * oh * ow) return;
    uint c = i / (oh * ow);
    uint r = i - c * oh * ow;
    uint oy = r / ow, ox = r - oy * ow;
    uint b = (c * p.h + oy) * p.w + ox;
    float v = max(max(float(x[b]), float(x[b + 1u])), max(float(x[b + p.w]), float(x[b + p.w + 1u])));
    y[i] = STORE_T(v);
}
