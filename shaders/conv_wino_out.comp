#version 450
// Winograd F(2x2, 3x3) output transform (wino.glsl) with the fused
// epilogue y = act(A^T M A + bias + residual), into the channel slice
// [out_coff, out_coff + c) of y [C][h][w]. Invocation (x: tile quad, y:
// output channel).
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer M { STORE_T m[]; };
layout(std430, binding = 1) readonly buffer Mq { uint64_t mq[]; };
layout(std430, binding = 2) readonly buffer Bias { float bias[]; };
layout(std430, binding = 3) readonly buffer Res { STORE_T res[]; };
layout(std430, binding = 4) readonly buffer ResQ { uint64_t resq[]; };
layout(std430, binding = 5) writeonly buffer Y { STORE_T y[]; };
layout(std430, binding = 6) writeonly buffer Yq { uint64_t yq[]; };
#define WINO_M
#include "wino_io.glsl"

float res1(uint row, uint xx) { return xx < p.w ? float(res[row + min(xx, p.w - 1u)]) : 0.0; }

// Output row (image row yy) of 8 pixels from column xb: epilogue and store.
void finish_row(uint co, uint yy, uint xb, vec4 lo, vec4 hi) {
    if (yy >= p.h) return;
    if ((p.flags & WF_BIAS) != 0u) {
        float b = bias[co];
        lo += b;
        hi += b;
    }
    if ((p.flags & WF_RESIDUAL) != 0u) {
        uint row = (p.res_coff + co) * p.h * p.w + yy * p.w;
        if (VEC_X != 0u) {
            uint W4 = p.w - 4u;
            lo += xb < p.w ? LOADQ(resq, row + min(xb, W4)) : vec4(0.0);
            hi += xb + 4u < p.w ? LOADQ(resq, row + min(xb + 4u, W4)) : vec4(0.0);
        } else {
            lo += vec4(res1(row, xb), res1(row, xb + 1u), res1(row, xb + 2u), res1(row, xb + 3u));
            hi += vec4(res1(row, xb + 4u), res1(row, xb + 5u), res1(row, xb + 6u), res1(row, xb + 7u));
        }
    }
    lo = wino_act4(lo, p.act, p.slope);
    hi = wino_act4(hi, p.act, p.slope);
    uint row = (p.out_coff + co) * p.h * p.w + yy * p.w;
    if (VEC_X != 0u) {
        if (xb < p.w) STOREQ(yq, row + xb, lo);
        if (xb + 4u < p.w) STOREQ(yq, row + xb + 4u, hi);
        return;
    }
#define ST1(k, val) if (xb + k < p.w) y[row + xb + k] = STORE_T(val);
    ST1(0u, lo.x) ST1(1u, lo.y) ST1(2u, lo.z) ST1(3u, lo.w)
    ST1(4u, hi.x) ST1(5u, hi.y) ST1(6u, hi.z) ST1(7u, hi.w)
#undef ST1
}

void main() {
    WINO_SPEC_INIT();
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.th * p.tq) return;
    uint co = gl_GlobalInvocationID.y;
    uint ty = i / p.tq, q = i - ty * p.tq;
    vec4 lo0, hi0, lo1, hi1;
    wino_out_tiles(co, ty, q, lo0, hi0, lo1, hi1);
    finish_row(co, 2u * ty, 8u * q, lo0, hi0);
    finish_row(co, 2u * ty + 1u, 8u * q, lo1, hi1);
}
