#version 450
// The 1x1 output layer with one output channel (no bias):
// out[j * out_stride + out_col] = f[j] . w for j < n, f32 accumulation.
#include "common.glsl"
#include "sparse_common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer F { STORE_T f[]; };
layout(std430, binding = 2) readonly buffer W { STORE_T w[]; };
layout(std430, binding = 3) writeonly buffer O { STORE_T outv[]; };
layout(push_constant) uniform Push {
    uint count_index;
    uint channels;
    uint f_stride;
    uint f_col;
    uint out_stride;
    uint out_col;
} p;

void main() {
    uint j = SP_WG * 64u + gl_LocalInvocationID.x;
    if (j >= count[p.count_index]) {
        return;
    }
    uint b = j * p.f_stride + p.f_col;
    float s = 0.0;
    for (uint c = 0u; c < p.channels; ++c) {
        s += float(f[b + c]) * float(w[c]);
    }
    outv[j * p.out_stride + p.out_col] = STORE_T(s);
}
