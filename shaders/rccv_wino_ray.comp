#version 450
// RCCV ray-compensation epilogue of the Winograd global encoder (wino.glsl;
// docs/design.md §4.2; the compact layout of engine/model/src/layout.rs), keyframe
// slot v = slot[0]. Invocation: (output channel, tile quad), flattened;
// 4 x 16 output pixels (WINO6: 6 x 24). co < D + cha: G = LeakyReLU(A^T M A + bias);
//   co < D:  ray[v][y][x][co] = G (F_cr), co >= D: genc[co][y][x] = G (F'_l).
// (The contextual epilogue is rccv_wino_ctx.comp.)
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Mq { W128 mq[]; };
layout(std430, binding = 1) readonly buffer Bias { float bias[]; };
layout(std430, binding = 2) readonly buffer Slot { uint slot[]; };
layout(std430, binding = 3) writeonly buffer Ray { STORE_T ray[]; };
layout(std430, binding = 4) writeonly buffer Genc { STORE_T genc[]; };
layout(std430, binding = 5) writeonly buffer GencQ { W64 gencq[]; };
#define WINO_M
#include "wino_io.glsl"

// One quad of the encoder output at row yy, column xs.
void store_g(uint v, uint co, uint yy, uint xs, vec4 val) {
    if (yy >= p.h || xs >= p.w) return;
    val = wino_act4(val + bias[co], p.act, p.slope);
    uint hw = p.h * p.w;
    if (co < p.d) {
        uint base = (v * hw + yy * p.w + xs) * p.d + co;
        ray[base] = STORE_T(val.x);
        if (xs + 1u < p.w) ray[base + p.d] = STORE_T(val.y);
        if (xs + 2u < p.w) ray[base + 2u * p.d] = STORE_T(val.z);
        if (xs + 3u < p.w) ray[base + 3u * p.d] = STORE_T(val.w);
        return;
    }
    uint row = co * hw + yy * p.w + xs;
    if (VEC_X != 0u) {
        STOREQ(gencq, row, val);
        return;
    }
    genc[row] = STORE_T(val.x);
    if (xs + 1u < p.w) genc[row + 1u] = STORE_T(val.y);
    if (xs + 2u < p.w) genc[row + 2u] = STORE_T(val.z);
    if (xs + 3u < p.w) genc[row + 3u] = STORE_T(val.w);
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
    uint v = slot[0];
#ifdef WINO6
    uint y0 = 6u * (ty + p.ty0), xb = 24u * q;
#define SROW(r) { vec4 o0, o1, o2, o3, o4, o5; \
        ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, y##r##4, y##r##5, o0, o1, o2, o3, o4, o5); \
        uint yy = y0 + uint(r); \
        store_g(v, co, yy, xb, o0); store_g(v, co, yy, xb + 4u, o1); store_g(v, co, yy, xb + 8u, o2); \
        store_g(v, co, yy, xb + 12u, o3); store_g(v, co, yy, xb + 16u, o4); store_g(v, co, yy, xb + 20u, o5); }
    SROW(0) SROW(1) SROW(2) SROW(3) SROW(4) SROW(5)
#else
    uint y0 = 4u * (ty + p.ty0), xb = 16u * q;
#define QUADS(r) vec4 a##r##_0, a##r##_1, a##r##_2, a##r##_3; ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, a##r##_0, a##r##_1, a##r##_2, a##r##_3)
    QUADS(0) QUADS(1) QUADS(2) QUADS(3)
#define SROW(r) { uint yy = y0 + uint(r); store_g(v, co, yy, xb, a##r##_0); store_g(v, co, yy, xb + 4u, a##r##_1); \
        store_g(v, co, yy, xb + 8u, a##r##_2); store_g(v, co, yy, xb + 12u, a##r##_3); }
    SROW(0) SROW(1) SROW(2) SROW(3)
#endif
}
