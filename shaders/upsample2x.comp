#version 450
// Bilinear x2 upsampling, align_corners = False: [C, H, W] -> [C, 2H, 2W].
// src = max(0, (o + 0.5) / 2 - 0.5), i1 = min(i0 + 1, n - 1), separable.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) writeonly buffer Y { STORE_T y[]; };
layout(push_constant) uniform Push { uint c; uint h; uint w; uint _pad; } p;

void main() {
    uint oh = 2u * p.h, ow = 2u * p.w;
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.c * oh * ow) return;
    uint c = i / (oh * ow);
    uint r = i - c * oh * ow;
    uint oy = r / ow, ox = r - oy * ow;
    float sy = max(0.0, (float(oy) + 0.5) * 0.5 - 0.5);
    float sx = max(0.0, (float(ox) + 0.5) * 0.5 - 0.5);
    uint y0 = uint(sy), x0 = uint(sx);
    uint y1 = min(y0 + 1u, p.h - 1u), x1 = min(x0 + 1u, p.w - 1u);
    float ly = sy - float(y0), lx = sx - float(x0);
    uint b = c * p.h * p.w;
    float v00 = float(x[b + y0 * p.w + x0]), v01 = float(x[b + y0 * p.w + x1]);
    float v10 = float(x[b + y1 * p.w + x0]), v11 = float(x[b + y1 * p.w + x1]);
    float v = (1.0 - ly) * ((1.0 - lx) * v00 + lx * v01) + ly * ((1.0 - lx) * v10 + lx * v11);
    y[i] = STORE_T(v);
}
