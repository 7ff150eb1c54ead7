#version 450
// The 1x1 output layer with one output channel (no bias):
// out[j * out_stride + out_col] = f[j] . w for j < n, f32 accumulation.
// -DSEGMENTED: f may be column-blocked (shaders/seg.glsl).
#include "common.glsl"
#include "sparse_common.glsl"
#include "seg.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
SEG_BUFFER(readonly, STORE_T, f, 1)
SEG_LOADER(float, f)
layout(std430, binding = 1 + SEG_N) readonly buffer W { STORE_T w[]; };
layout(std430, binding = 2 + SEG_N) writeonly buffer O { STORE_T outv[]; };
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
    float s = 0.0;
    for (uint c = 0u; c < p.channels; ++c) {
        uint cc = p.f_col + c;
        s += f_ld(seg_block(cc, p.f_stride), seg_index(j, cc, p.f_stride)) * float(w[c]);
    }
    outv[j * p.out_stride + p.out_col] = STORE_T(s);
}
