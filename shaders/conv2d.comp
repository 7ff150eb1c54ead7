#version 450
// Dense / grouped 2D convolution as an implicit GEMM: M = output pixels,
// N = output channels of a group, K = cin_g*kh*kw.
//
// Register blocking for llvmpipe, where every buffer or shared-memory load
// with a non-constant offset costs a per-lane scalar loop (about as much as
// tens of FMAs): an invocation computes 4 pixels (pix + 64 j, so lanes stay
// contiguous along x) x 8 output channels held in 8 vec4 accumulators; per
// input channel and tap it issues 4 input loads and 2 vec4 weight loads for
// 32 multiply-adds. The weights of CB input channels x all taps x 8 output
// channels are staged in shared memory (vec4) and shared by the 64
// invocations; per tap the padding is resolved once. f32 accumulation, fused
// prologue/epilogue. Weights are [K][cout] (the converter's layout), K in
// PyTorch (ci, ky, kx) order.
#include "common.glsl"
#include "conv_common.glsl"

#define PX 4u
#define WS4_MAX 1536u
layout(local_size_x = 64) in;

shared vec4 ws4[WS4_MAX];

void main() {
    CONV_SPEC_INIT();
    uint lid = gl_LocalInvocationID.x;
    uint P = p.hout * p.wout;
    uint HW = p.hin * p.win;
    uint base_pix = gl_WorkGroupID.x * (64u * PX) + lid;
    uint g = gl_WorkGroupID.z;
    uint co0 = p.co_base + gl_WorkGroupID.y * 8u;
    uint taps = p.kh * p.kw;
    uint cbase = g * p.cin_g;
    uint CB = max(p.cb, 1u);

    uint pix[4];
    bool ok[4];
    int iy0[4];
    int ix0[4];
    for (uint j = 0u; j < PX; ++j) {
        pix[j] = base_pix + 64u * j;
        ok[j] = pix[j] < P;
        uint pp = ok[j] ? pix[j] : 0u;
        uint oy = pp / p.wout;
        uint ox = pp - oy * p.wout;
        iy0[j] = int(oy * p.stride) - int(p.pad_t);
        ix0[j] = int(ox * p.stride) - int(p.pad_l);
    }

    vec4 acc0[4];
    vec4 acc1[4];
    for (uint j = 0u; j < PX; ++j) { acc0[j] = vec4(0.0); acc1[j] = vec4(0.0); }

    for (uint ci0 = 0u; ci0 < p.cin_g; ci0 += CB) {
        uint cb = min(CB, p.cin_g - ci0);
        uint rows = cb * taps;
        for (uint i = lid; i < rows * 2u; i += 64u) {
            uint r = i >> 1;
            uint c4 = co0 + (i & 1u) * 4u;
            uint k = ci0 * taps + r;
            uint row = k * p.cout_total_w + g * p.cout_g;
            vec4 v = vec4(0.0);
            if (c4 + 0u < p.cout_g) v.x = float(w[row + c4 + 0u]);
            if (c4 + 1u < p.cout_g) v.y = float(w[row + c4 + 1u]);
            if (c4 + 2u < p.cout_g) v.z = float(w[row + c4 + 2u]);
            if (c4 + 3u < p.cout_g) v.w = float(w[row + c4 + 3u]);
            ws4[i] = v;
        }
        barrier();
        for (uint t = 0u; t < taps; ++t) {
            uint ky = t / p.kw;
            uint kx = t - ky * p.kw;
            uint src[4];
            float valid[4];
            for (uint j = 0u; j < PX; ++j) {
                src[j] = (p.in_coff + cbase + ci0) * HW + tap_offset(iy0[j] + int(ky), ix0[j] + int(kx), valid[j]);
            }
            uint wr = t * 2u;
            for (uint ci = 0u; ci < cb; ++ci) {
                vec4 w0 = ws4[wr];
                vec4 w1 = ws4[wr + 1u];
                uint c = cbase + ci0 + ci;
                for (uint j = 0u; j < PX; ++j) {
                    float a = prologue(float(x[src[j]]), c) * valid[j];
                    acc0[j] += a * w0;
                    acc1[j] += a * w1;
                    src[j] += HW;
                }
                wr += taps * 2u;
            }
        }
        barrier();
    }
    for (uint j = 0u; j < PX; ++j) {
        if (!ok[j]) continue;
        for (uint c = 0u; c < 4u; ++c) {
            if (co0 + c < p.cout_g) store_out(g * p.cout_g + co0 + c, pix[j], acc0[j][c]);
            if (co0 + 4u + c < p.cout_g) store_out(g * p.cout_g + co0 + 4u + c, pix[j], acc1[j][c]);
        }
    }
}
