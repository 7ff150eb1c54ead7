#version 450
// Dense / grouped 2D convolution as an implicit GEMM: M = output pixels,
// N = output channels of a group, K = cin_g*kh*kw. A workgroup computes 64
// pixels (one per invocation: lanes run along x, so loads are contiguous) x TC
// output channels held in registers. The weights of CB input channels x all
// taps x TC output channels are staged in shared memory and shared by the 64
// invocations; per tap the padding is resolved once and the input channels
// are walked with a fixed stride. f32 accumulation, fused prologue/epilogue.
// Weights are [K][cout] (the converter's layout), K in PyTorch (ci, ky, kx) order.
#include "common.glsl"
#include "conv_common.glsl"

#define TC_MAX 16u
#define WS_MAX 6144u
layout(local_size_x = 64) in;
layout(constant_id = 0) const uint TC = 16u;  // output channels per workgroup (<= TC_MAX)

shared float ws[WS_MAX];

void main() {
    CONV_SPEC_INIT();
    uint lid = gl_LocalInvocationID.x;
    uint P = p.hout * p.wout;
    uint HW = p.hin * p.win;
    uint pix = gl_WorkGroupID.x * 128u + lid;
    uint pix1 = pix + 64u;
    uint g = gl_WorkGroupID.z;
    uint co0 = gl_WorkGroupID.y * TC;
    bool valid_pix = pix < P;
    bool valid_pix1 = pix1 < P;
    uint pp = valid_pix ? pix : 0u;
    uint pp1 = valid_pix1 ? pix1 : 0u;
    uint oy = pp / p.wout;
    uint ox = pp - oy * p.wout;
    uint oy1 = pp1 / p.wout;
    uint ox1 = pp1 - oy1 * p.wout;
    int iy0 = int(oy * p.stride) - int(p.pad_t);
    int ix0 = int(ox * p.stride) - int(p.pad_l);
    int iy1 = int(oy1 * p.stride) - int(p.pad_t);
    int ix1 = int(ox1 * p.stride) - int(p.pad_l);
    uint taps = p.kh * p.kw;
    uint cbase = g * p.cin_g;
    // Input channels per shared-memory stage (the host sizes it to fit WS_MAX).
    uint CB = max(p.cb, 1u);

    float acc[TC_MAX];
    float acc1[TC_MAX];
    for (uint c = 0u; c < TC; ++c) { acc[c] = 0.0; acc1[c] = 0.0; }

    for (uint ci0 = 0u; ci0 < p.cin_g; ci0 += CB) {
        uint cb = min(CB, p.cin_g - ci0);
        uint rows = cb * taps;
        uint n = rows * TC;
        for (uint i = lid; i < n; i += 64u) {
            uint r = i / TC;
            uint cc = co0 + (i - r * TC);
            uint k = ci0 * taps + r;
            ws[i] = cc < p.cout_g ? float(w[k * p.cout_total_w + g * p.cout_g + cc]) : 0.0;
        }
        barrier();
        for (uint t = 0u; t < taps; ++t) {
            uint ky = t / p.kw;
            uint kx = t - ky * p.kw;
            float valid, valid1;
            uint off = tap_offset(iy0 + int(ky), ix0 + int(kx), valid);
            uint off1 = tap_offset(iy1 + int(ky), ix1 + int(kx), valid1);
            uint src = (p.in_coff + cbase + ci0) * HW + off;
            uint src1 = (p.in_coff + cbase + ci0) * HW + off1;
            uint wrow = t * TC;
            for (uint ci = 0u; ci < cb; ++ci) {
                float a = prologue(float(x[src]), cbase + ci0 + ci) * valid;
                float a1 = prologue(float(x[src1]), cbase + ci0 + ci) * valid1;
                for (uint c = 0u; c < TC; ++c) {
                    float wv = ws[wrow + c];
                    acc[c] = fma(a, wv, acc[c]);
                    acc1[c] = fma(a1, wv, acc1[c]);
                }
                src += HW;
                src1 += HW;
                wrow += taps * TC;
            }
        }
        barrier();
    }
    for (uint c = 0u; c < TC; ++c) {
        uint co = co0 + c;
        if (co < p.cout_g) {
            if (valid_pix) store_out(g * p.cout_g + co, pix, acc[c]);
            if (valid_pix1) store_out(g * p.cout_g + co, pix1, acc1[c]);
        }
    }
}
