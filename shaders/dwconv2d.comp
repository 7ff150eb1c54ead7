#version 450
// Depthwise 2D convolution (groups = channels, one input and one output
// channel per group). A workgroup computes 64 pixels x TC channels; each
// channel's kh*kw taps are staged in shared memory. Weights are [kh*kw][C]
// (the converter's [cin/g*kh*kw, cout] layout with cin/g = 1).
#include "common.glsl"
#include "conv_common.glsl"

#define TC_MAX 16u
#define TAPS_MAX 49u
layout(local_size_x = 64) in;
layout(constant_id = 0) const uint TC = 8u;

shared float ws[TAPS_MAX * TC_MAX];

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint P = p.hout * p.wout;
    uint pix = gl_WorkGroupID.x * 64u + lid;
    uint c0 = gl_WorkGroupID.y * TC;
    uint C = p.groups;
    uint taps = p.kh * p.kw;
    for (uint i = lid; i < taps * TC; i += 64u) {
        uint t = i / TC;
        uint cc = c0 + (i % TC);
        ws[i] = cc < C ? float(w[t * C + cc]) : 0.0;
    }
    barrier();
    if (pix >= P) return;
    uint oy = pix / p.wout;
    uint ox = pix - oy * p.wout;
    int iy0 = int(oy * p.stride) - int(p.pad_t);
    int ix0 = int(ox * p.stride) - int(p.pad_l);
    for (uint c = 0u; c < TC; ++c) {
        uint ch = c0 + c;
        if (ch >= C) break;
        float acc = 0.0;
        uint t = 0u;
        for (uint ky = 0u; ky < p.kh; ++ky) {
            for (uint kx = 0u; kx < p.kw; ++kx) {
                acc = fma(load_in(ch, iy0 + int(ky), ix0 + int(kx)), ws[t * TC + c], acc);
                ++t;
            }
        }
        store_out(ch, pix, acc);
    }
}
