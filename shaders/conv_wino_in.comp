#version 450
// Winograd F(2x2, 3x3) input transform (wino.glsl): channel slice
// [in_coff, in_coff + c) of x [C][h][w], with the optional per-channel
// prologue act(x * scale + shift) (zero padding stays zero), into
// V [16][c][th][tw]. Invocation (x: tile quad, y: channel).
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) readonly buffer Xq { uint64_t xq[]; };
layout(std430, binding = 2) readonly buffer Pro { float pro[]; };
layout(std430, binding = 3) writeonly buffer V { STORE_T v[]; };
layout(std430, binding = 4) writeonly buffer Vq { uint64_t vq[]; };
#define WINO_X
#define WINO_PROLOGUE
#include "wino_io.glsl"

void store_v(uint e, uint q, vec4 val) {
    if (VEC_T != 0u) {
        STOREQ(vq, e, val);
        return;
    }
    uint last = p.tw - 1u - 4u * q;
    v[e] = STORE_T(val.x);
    if (last >= 1u) v[e + 1u] = STORE_T(val.y);
    if (last >= 2u) v[e + 2u] = STORE_T(val.z);
    if (last >= 3u) v[e + 3u] = STORE_T(val.w);
}

void main() {
    WINO_SPEC_INIT();
    uint i = gl_GlobalInvocationID.x;
    if (i >= p.th * p.tq) return;
    uint ci = gl_GlobalInvocationID.y;
    uint ty = i / p.tq, q = i - ty * p.tq;
    int y0 = int(2u * ty) - 1, xb = int(8u * q);
    uint plane = (p.in_coff + ci) * p.h * p.w;
#define PROW(r) vec4 h##r##_0, h##r##_1, h##r##_2, h##r##_3; { float cm1, c8; vec4 q0, q1; \
        wino_load_row(plane, y0 + r, xb, ci, cm1, q0, q1, c8); \
        ROW_BT(cm1, q0, q1, c8, h##r##_0, h##r##_1, h##r##_2, h##r##_3) }
    PROW(0) PROW(1) PROW(2) PROW(3)
    uint T = p.th * p.tw;
    uint e = ci * T + ty * p.tw + 4u * q;
    uint ps = p.c * T;
#define PCOL(b) { vec4 v0, v1, v2, v3; BT4(h0_##b, h1_##b, h2_##b, h3_##b, v0, v1, v2, v3); \
        store_v(e + (0u + uint(b)) * ps, q, v0); store_v(e + (4u + uint(b)) * ps, q, v1); \
        store_v(e + (8u + uint(b)) * ps, q, v2); store_v(e + (12u + uint(b)) * ps, q, v3); }
    PCOL(0) PCOL(1) PCOL(2) PCOL(3)
}
