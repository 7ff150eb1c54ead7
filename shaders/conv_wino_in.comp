#version 450
// Winograd F(4x4, 3x3) (WINO6: F(6x6, 3x3)) input transform (wino.glsl): channel slice
// [in_coff, in_coff + c) of x [C][h][w], with the optional per-channel
// prologue act(x * scale + shift) (zero padding stays zero), into the f32
// V [36 (64)][c][th][4 tq]. Invocation: (channel, tile quad), flattened.
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) readonly buffer Xq { W64 xq[]; };
layout(std430, binding = 2) readonly buffer Pro { float pro[]; };
layout(std430, binding = 3) writeonly buffer Vq { W128 vq[]; };
#define WINO_X
#define WINO_PROLOGUE
#include "wino_io.glsl"

void main() {
    WINO_SPEC_INIT();
    uint n = p.th * p.tq;
    uint ci = gl_GlobalInvocationID.x / n;   // (channel, tile quad) flattened: small levels fill the lanes
    uint i = gl_GlobalInvocationID.x - ci * n;
    if (ci >= p.c) return;
    uint ty = i / p.tq, q = i - ty * p.tq;
#ifdef WINO6
    int y0 = int(6u * (ty + p.ty0)) - 1, xb = int(24u * q);
#else
    int y0 = int(4u * (ty + p.ty0)) - 1, xb = int(16u * q);
#endif
    uint plane = (p.in_coff + ci) * p.h * p.w;
#ifdef WINO6
#define PROW(r) vec4 h##r##_0, h##r##_1, h##r##_2, h##r##_3, h##r##_4, h##r##_5, h##r##_6, h##r##_7; { \
        WINO_ROW_DECL; \
        wino_load_row(plane, y0 + r, xb, ci, WINO_ROW_ARGS); \
        ROW_BT(cm1, q0, q1, q2, q3, q4, q5, c24, h##r##_0, h##r##_1, h##r##_2, h##r##_3, h##r##_4, h##r##_5, h##r##_6, h##r##_7) }
    PROW(0) PROW(1) PROW(2) PROW(3) PROW(4) PROW(5) PROW(6) PROW(7)
#else
#define PROW(r) vec4 h##r##_0, h##r##_1, h##r##_2, h##r##_3, h##r##_4, h##r##_5; { \
        float cm1, c16; vec4 q0, q1, q2, q3; \
        wino_load_row(plane, y0 + r, xb, ci, cm1, q0, q1, q2, q3, c16); \
        ROW_BT(cm1, q0, q1, q2, q3, c16, h##r##_0, h##r##_1, h##r##_2, h##r##_3, h##r##_4, h##r##_5) }
    PROW(0) PROW(1) PROW(2) PROW(3) PROW(4) PROW(5)
#endif
    uint T = p.th * 4u * p.tq;
    uint e = ci * T + i * 4u;   // tile (ty, 4q) at row stride 4 tq
    uint ps = p.c * T;
#ifdef WINO6
#define PCOL(b) { vec4 v0, v1, v2, v3, v4, v5, v6, v7; \
        BT8(h0_##b, h1_##b, h2_##b, h3_##b, h4_##b, h5_##b, h6_##b, h7_##b, v0, v1, v2, v3, v4, v5, v6, v7); \
        STOREF2(vq, e + (0u + uint(b)) * ps, v0); STOREF2(vq, e + (8u + uint(b)) * ps, v1); \
        STOREF2(vq, e + (16u + uint(b)) * ps, v2); STOREF2(vq, e + (24u + uint(b)) * ps, v3); \
        STOREF2(vq, e + (32u + uint(b)) * ps, v4); STOREF2(vq, e + (40u + uint(b)) * ps, v5); \
        STOREF2(vq, e + (48u + uint(b)) * ps, v6); STOREF2(vq, e + (56u + uint(b)) * ps, v7); }
    PCOL(0) PCOL(1) PCOL(2) PCOL(3) PCOL(4) PCOL(5) PCOL(6) PCOL(7)
#else
#define PCOL(b) { vec4 v0, v1, v2, v3, v4, v5; \
        BT6(h0_##b, h1_##b, h2_##b, h3_##b, h4_##b, h5_##b, v0, v1, v2, v3, v4, v5); \
        STOREF2(vq, e + (0u + uint(b)) * ps, v0); STOREF2(vq, e + (6u + uint(b)) * ps, v1); \
        STOREF2(vq, e + (12u + uint(b)) * ps, v2); STOREF2(vq, e + (18u + uint(b)) * ps, v3); \
        STOREF2(vq, e + (24u + uint(b)) * ps, v4); STOREF2(vq, e + (30u + uint(b)) * ps, v5); }
    PCOL(0) PCOL(1) PCOL(2) PCOL(3) PCOL(4) PCOL(5)
#endif
}
