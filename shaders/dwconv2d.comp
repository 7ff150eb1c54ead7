#version 450
// Depthwise 2D convolution (groups = channels, one input and one output
// channel per group). A workgroup computes 64 pixels x TC channels; each
// channel's kh*kw taps are staged in shared memory; per tap the padding is
// resolved once for all TC channels. Weights are [kh*kw][C] (the converter's
// [cin/g*kh*kw, cout] layout with cin/g = 1).
#include "common.glsl"
#include "conv_common.glsl"

#define TC_MAX 16u
#define TAPS_MAX 49u
layout(local_size_x = 64) in;
layout(constant_id = 0) const uint TC = 8u;

shared float ws[TAPS_MAX * TC_MAX];

void main() {
    CONV_SPEC_INIT();
    uint lid = gl_LocalInvocationID.x;
    uint P = p.hout * p.wout;
    uint HW = p.hin * p.win;
    uint pix = gl_WorkGroupID.x * 64u + lid;
    uint c0 = gl_WorkGroupID.y * TC;
    uint C = p.groups;
    uint taps = p.kh * p.kw;
    for (uint i = lid; i < taps * TC; i += 64u) {
        uint t = i / TC;
        uint cc = c0 + (i - t * TC);
        ws[i] = cc < C ? float(w[t * C + cc]) : 0.0;
    }
    barrier();
    if (pix >= P) return;
    uint oy = pix / p.wout;
    uint ox = pix - oy * p.wout;
    int iy0 = int(oy * p.stride) - int(p.pad_t);
    int ix0 = int(ox * p.stride) - int(p.pad_l);
    float acc[TC_MAX];
    for (uint c = 0u; c < TC; ++c) acc[c] = 0.0;
    uint nc = min(TC, C - c0);
    for (uint t = 0u; t < taps; ++t) {
        uint ky = t / p.kw;
        uint kx = t - ky * p.kw;
        float valid;
        uint off = tap_offset(iy0 + int(ky), ix0 + int(kx), valid);
        uint src = (p.in_coff + c0) * HW + off;
        for (uint c = 0u; c < TC; ++c) {
            // channels past C read channel c0 (in range) and are discarded
            uint s = c < nc ? src + c * HW : src;
            float a = prologue(float(x[s]), c0 + min(c, nc - 1u)) * valid;
            acc[c] = fma(a, ws[t * TC + c], acc[c]);
        }
    }
    for (uint c = 0u; c < nc; ++c) store_out(c0 + c, pix, acc[c]);
}
