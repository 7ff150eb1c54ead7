#version 450
// Winograd F(4x4, 3x3) (WINO6: F(6x6, 3x3)) output transform (wino.glsl) with the fused
// epilogue y = act(A^T M A + bias + residual), into the channel slice
// [out_coff, out_coff + c) of y [C][h][w]. Invocation: (output channel, tile
// quad), flattened.
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Mq { W128 mq[]; };
layout(std430, binding = 1) readonly buffer Bias { float bias[]; };
layout(std430, binding = 2) readonly buffer Res { STORE_T res[]; };
layout(std430, binding = 3) readonly buffer ResQ { W64 resq[]; };
layout(std430, binding = 4) writeonly buffer Y { STORE_T y[]; };
layout(std430, binding = 5) writeonly buffer Yq { W64 yq[]; };
#define WINO_M
#include "wino_io.glsl"

// One quad of output row yy at column xs (a multiple of 4): epilogue, store.
void finish(uint co, uint yy, uint xs, vec4 v) {
    if (yy >= p.h || xs >= p.w) return;
    if ((p.flags & WF_BIAS) != 0u) v += bias[co];
    uint hw = p.h * p.w;
    if ((p.flags & WF_RESIDUAL) != 0u) {
        uint row = (p.res_coff + co) * hw + yy * p.w;
        if (VEC_X != 0u) {
            v += LOADQ(resq, row + xs);
        } else {
            uint lim = p.w - 1u;
            v += vec4(float(res[row + xs]), xs + 1u <= lim ? float(res[row + xs + 1u]) : 0.0,
                      xs + 2u <= lim ? float(res[row + xs + 2u]) : 0.0,
                      xs + 3u <= lim ? float(res[row + xs + 3u]) : 0.0);
        }
    }
    v = wino_act4(v, p.act, p.slope);
    uint row = (p.out_coff + co) * hw + yy * p.w;
    if (VEC_X != 0u) {
        STOREQ(yq, row + xs, v);
        return;
    }
    y[row + xs] = STORE_T(v.x);
    if (xs + 1u < p.w) y[row + xs + 1u] = STORE_T(v.y);
    if (xs + 2u < p.w) y[row + xs + 2u] = STORE_T(v.z);
    if (xs + 3u < p.w) y[row + xs + 3u] = STORE_T(v.w);
}

void main() {
    WINO_SPEC_INIT();
    uint n = p.th * p.tq;
    uint co = gl_GlobalInvocationID.x / n;   // (channel, tile quad) flattened: small levels fill the lanes
    uint i = gl_GlobalInvocationID.x - co * n;
    if (co >= p.c) return;
    uint ty = i / p.tq, q = i - ty * p.tq;
    WINO_OUT_DECL;
    WINO_OUT_CALL(co, ty, q);
#ifdef WINO6
    uint y0 = 6u * (ty + p.ty0), xb = 24u * q;
#define FROW(r) { vec4 o0, o1, o2, o3, o4, o5; \
        ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, y##r##4, y##r##5, o0, o1, o2, o3, o4, o5); \
        uint yy = y0 + uint(r); \
        finish(co, yy, xb, o0); finish(co, yy, xb + 4u, o1); finish(co, yy, xb + 8u, o2); \
        finish(co, yy, xb + 12u, o3); finish(co, yy, xb + 16u, o4); finish(co, yy, xb + 20u, o5); }
    FROW(0) FROW(1) FROW(2) FROW(3) FROW(4) FROW(5)
#else
    uint y0 = 4u * (ty + p.ty0), xb = 16u * q;
#define FROW(r) { vec4 o0, o1, o2, o3; ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, o0, o1, o2, o3); \
        uint yy = y0 + uint(r); \
        finish(co, yy, xb, o0); finish(co, yy, xb + 4u, o1); finish(co, yy, xb + 8u, o2); finish(co, yy, xb + 12u, o3); }
    FROW(0) FROW(1) FROW(2) FROW(3)
#endif
}
