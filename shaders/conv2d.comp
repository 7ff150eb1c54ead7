#version 450
// Dense / grouped 2D convolution as an implicit GEMM: M = output pixels,
// N = output channels of a group, K = cin_g*kh*kw. A workgroup computes 64
// pixels (one per invocation, lanes along x) x TC output channels (registers);
// the weight tile of KC K-rows x TC channels is staged in shared memory and
// shared by all 64 invocations. Weights are [K][cout] (the converter's layout),
// K in PyTorch (ci, ky, kx) order. f32 accumulation, fused prologue/epilogue.
#include "common.glsl"
#include "conv_common.glsl"

#define TC_MAX 16u
#define KC_MAX 64u
layout(local_size_x = 64) in;
layout(constant_id = 0) const uint TC = 16u;  // output channels per workgroup (<= TC_MAX)
layout(constant_id = 1) const uint KC = 64u;  // K rows per shared tile (<= KC_MAX)

shared float ws[KC_MAX * TC_MAX];

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint P = p.hout * p.wout;
    uint pix = gl_WorkGroupID.x * 64u + lid;
    uint g = gl_WorkGroupID.z;
    uint co0 = gl_WorkGroupID.y * TC;
    bool valid = pix < P;
    uint pp = valid ? pix : 0u;
    uint oy = pp / p.wout;
    uint ox = pp - oy * p.wout;
    int iy0 = int(oy * p.stride) - int(p.pad_t);
    int ix0 = int(ox * p.stride) - int(p.pad_l);
    uint K = p.cin_g * p.kh * p.kw;
    uint cbase = g * p.cin_g;

    // Runtime copy of KC*TC: naga (host reflection) rejects OpSpecConstantOp,
    // which a product of two specialization constants would become.
    uint tile_elems = KC;
    tile_elems *= TC;

    float acc[TC_MAX];
    for (uint c = 0u; c < TC; ++c) acc[c] = 0.0;

    // (ci, ky, kx) of the current K row, advanced incrementally.
    uint ci = 0u, ky = 0u, kx = 0u;
    for (uint k0 = 0u; k0 < K; k0 += KC) {
        for (uint i = lid; i < tile_elems; i += 64u) {
            uint kk = k0 + i / TC;
            uint cc = co0 + (i % TC);
            ws[i] = (kk < K && cc < p.cout_g) ? float(w[kk * p.cout_total_w + g * p.cout_g + cc]) : 0.0;
        }
        barrier();
        uint kn = min(KC, K - k0);
        for (uint kk = 0u; kk < kn; ++kk) {
            float a = load_in(cbase + ci, iy0 + int(ky), ix0 + int(kx));
            for (uint c = 0u; c < TC; ++c) {
                acc[c] = fma(a, ws[kk * TC + c], acc[c]);
            }
            if (++kx == p.kw) {
                kx = 0u;
                if (++ky == p.kh) {
                    ky = 0u;
                    ++ci;
                }
            }
        }
        barrier();
    }
    if (!valid) return;
    for (uint c = 0u; c < TC; ++c) {
        uint co = co0 + c;
        if (co < p.cout_g) store_out(g * p.cout_g + co, pix, acc[c]);
    }
}
