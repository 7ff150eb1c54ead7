#version 450
// RCCV epilogues of the Winograd convs (wino.glsl; MODEL.md §4.2-4.4; the
// compact layout of engine/src/layout.rs), keyframe slot v = slot[0].
// Invocation (x: tile quad, y: output channel).
//
// RAY (global encoder, co < D + cha): G = LeakyReLU(A^T M A + bias);
//   co < D:  ray[v][y][x][co] = G (F_cr), co >= D: genc[co][y][x] = G (F'_l).
// CTX (contextual compensation, co = g*C + c < D*C):
//   ctx[v][g][y][x][c] = A^T M A + bias + sum_{q < C, 3x3} Wcv * CV_l[q][g]
//   where M is the F'_l part of the grouped conv (a dense conv shared by all
//   groups) and CV_l (the level-resized cost volume, planes q*D + g of
//   `cvr`) its per-group part, done directly here from the same 4 x 10 patch
//   the input transform reads.
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer M { STORE_T m[]; };
layout(std430, binding = 1) readonly buffer Mq { uint64_t mq[]; };
layout(std430, binding = 2) readonly buffer Bias { float bias[]; };
layout(std430, binding = 3) readonly buffer Slot { uint slot[]; };
#ifdef CTX
layout(std430, binding = 4) writeonly buffer Ctx { STORE_T ctxo[]; };
layout(std430, binding = 5) writeonly buffer CtxQ { uint64_t ctxq[]; };
layout(std430, binding = 6) readonly buffer Cvr { STORE_T x[]; };
layout(std430, binding = 7) readonly buffer CvrQ { uint64_t xq[]; };
layout(std430, binding = 8) readonly buffer Wcv { float wcv[]; };
#define WINO_X
#else
layout(std430, binding = 4) writeonly buffer Ray { STORE_T ray[]; };
layout(std430, binding = 5) writeonly buffer Genc { STORE_T genc[]; };
layout(std430, binding = 6) writeonly buffer GencQ { uint64_t gencq[]; };
#endif
#define WINO_M
#include "wino_io.glsl"

#ifdef CTX
// Adds the 3x3 taps of one patch row (cm1, q0, q1, c8) with weights w0..w2
// (kx = 0, 1, 2) to an output row (lo = columns 8q..8q+3, hi = 8q+4..8q+7).
#define TAPS(lo, hi, w0, w1, w2) { \
    lo += w0 * vec4(cm1, q0.x, q0.y, q0.z) + w1 * q0 + w2 * vec4(q0.y, q0.z, q0.w, q1.x); \
    hi += w0 * vec4(q0.w, q1.x, q1.y, q1.z) + w1 * q1 + w2 * vec4(q1.y, q1.z, q1.w, c8); }
#endif

void main() {
    WINO_SPEC_INIT();
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.th * p.tq) return;
    uint co = gl_GlobalInvocationID.y;
    uint ty = i / p.tq, q = i - ty * p.tq;
    vec4 lo0, hi0, lo1, hi1;
    wino_out_tiles(co, ty, q, lo0, hi0, lo1, hi1);
    float b = bias[co];
    lo0 += b; hi0 += b; lo1 += b; hi1 += b;
    uint v = slot[0];
    uint y0 = 2u * ty, xb = 8u * q;
    uint hw = p.h * p.w;
#ifdef CTX
    uint C = p.cvc, cols = p.d * p.cvc;
    uint g = co / C, c = co - g * C;
    for (uint qq = 0u; qq < C; ++qq) {
        uint plane = (qq * p.d + g) * hw;
        uint kb = qq * 9u * cols + co;   // named taps: llvmpipe keeps local arrays in memory
        float k0 = wcv[kb], k1 = wcv[kb + cols], k2 = wcv[kb + 2u * cols];
        float k3 = wcv[kb + 3u * cols], k4 = wcv[kb + 4u * cols], k5 = wcv[kb + 5u * cols];
        float k6 = wcv[kb + 6u * cols], k7 = wcv[kb + 7u * cols], k8 = wcv[kb + 8u * cols];
        float cm1, c8;
        vec4 q0, q1;
        wino_load_row(plane, int(y0) - 1, int(xb), 0u, cm1, q0, q1, c8);
        TAPS(lo0, hi0, k0, k1, k2)
        wino_load_row(plane, int(y0), int(xb), 0u, cm1, q0, q1, c8);
        TAPS(lo0, hi0, k3, k4, k5)
        TAPS(lo1, hi1, k0, k1, k2)
        wino_load_row(plane, int(y0) + 1, int(xb), 0u, cm1, q0, q1, c8);
        TAPS(lo0, hi0, k6, k7, k8)
        TAPS(lo1, hi1, k3, k4, k5)
        wino_load_row(plane, int(y0) + 2, int(xb), 0u, cm1, q0, q1, c8);
        TAPS(lo1, hi1, k6, k7, k8)
    }
    for (uint r = 0u; r < 2u; ++r) {
        uint yy = y0 + r;
        if (yy >= p.h) break;
        vec4 lo = r == 0u ? lo0 : lo1, hi = r == 0u ? hi0 : hi1;
        uint base = ((v * p.d + g) * p.h + yy) * p.w;   // pixel index of (yy, 0) in plane g
        if (C == 1u && VEC_X != 0u) {
            if (xb < p.w) STOREQ(ctxq, base + xb, lo);
            if (xb + 4u < p.w) STOREQ(ctxq, base + xb + 4u, hi);
        } else {
#define CST(k, val) if (xb + k < p.w) ctxo[(base + xb + k) * C + c] = STORE_T(val);
            CST(0u, lo.x) CST(1u, lo.y) CST(2u, lo.z) CST(3u, lo.w)
            CST(4u, hi.x) CST(5u, hi.y) CST(6u, hi.z) CST(7u, hi.w)
#undef CST
        }
    }
#else
    lo0 = wino_act4(lo0, p.act, p.slope); hi0 = wino_act4(hi0, p.act, p.slope);
    lo1 = wino_act4(lo1, p.act, p.slope); hi1 = wino_act4(hi1, p.act, p.slope);
    for (uint r = 0u; r < 2u; ++r) {
        uint yy = y0 + r;
        if (yy >= p.h) break;
        vec4 lo = r == 0u ? lo0 : lo1, hi = r == 0u ? hi0 : hi1;
        if (co < p.d) {
            uint base = (v * hw + yy * p.w) * p.d + co;
#define RST(k, val) if (xb + k < p.w) ray[base + (xb + k) * p.d] = STORE_T(val);
            RST(0u, lo.x) RST(1u, lo.y) RST(2u, lo.z) RST(3u, lo.w)
            RST(4u, hi.x) RST(5u, hi.y) RST(6u, hi.z) RST(7u, hi.w)
#undef RST
        } else {
            uint row = co * hw + yy * p.w;
            if (VEC_X != 0u) {
                if (xb < p.w) STOREQ(gencq, row + xb, lo);
                if (xb + 4u < p.w) STOREQ(gencq, row + xb + 4u, hi);
            } else {
#define GST(k, val) if (xb + k < p.w) genc[row + xb + k] = STORE_T(val);
                GST(0u, lo.x) GST(1u, lo.y) GST(2u, lo.z) GST(3u, lo.w)
                GST(4u, hi.x) GST(5u, hi.y) GST(6u, hi.z) GST(7u, hi.w)
#undef GST
            }
        }
    }
#endif
}
